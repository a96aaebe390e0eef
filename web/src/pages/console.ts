/**
 * The operator console: devices and their faults, subject sessions (new, open, list), the layer
 * plan of the open session, "scan next layer", live capture progress, the job queue, errors with
 * what to do next, and the finished layers in 3D.
 */

import { ApiError, ROUTES, type Devices, type Job, type Session, type StationEvent } from "../api";
import { adviceFor } from "../advice";
import { GARMENTS, garmentName, layerName } from "../garments";
import { LayerView } from "../layerview";
import { type App, type Cleanup, navigate } from "../main";
import { button, clear, confirmDialog, errorBox, field, fmtAge, h, missingNotice, svg, toast } from "../ui";
import { plyMesh } from "../viewer";
import { type Layer, planRefusal, rescanWarning } from "../boothplan";
import { type CaptureProgress, type ProgressReport, completeProgress, fmtLeft, jobProgressText, jobSecondsLeft, mergeProgress, phaseText, secondsLeft } from "../progress";

/** Whether the session's newest DressedCharacter is made of its layers as they are. */
interface CharacterStatus {
  state: "none" | "current" | "stale" | "building";
  artifact: { id: number; version: number } | null;
  reason: string | null;
  job: { id: number; state: string } | null;
}

export async function consolePage(app: App, root: HTMLElement, params: string[]): Promise<Cleanup> {
  const api = app.api;
  const caps = app.caps;
  const sessionId = params[0] ? Number(params[0]) : null;
  let session: Session | null = null;
  let devices: Devices | null = null;
  let jobs: Job[] = [];
  /** Browser clock (ms) when each job's figures last arrived: its `seconds_left` counts down from there. */
  const jobSeen = new Map<number, number>();
  /** The time-left lines of the running jobs on screen, recounted every second between the station's reports. */
  let etaLines: { el: HTMLElement; text: () => string }[] = [];
  /** The running (or last) capture's progress: the one record the dial, the bar, the busy line and the job row show. */
  let progress: CaptureProgress | null = null;
  let captureJobId: number | null = null;
  let disposed = false;
  const timers: number[] = [];
  const shownErrors = new Set<string>();

  // --- layout -------------------------------------------------------------------------------------
  const devicesBody = h("div", { "data-testid": "devices" });
  const sessionsBody = h("div");
  const sessionBody = h("div", { "data-testid": "session" });
  const captureBody = h("div", { "data-testid": "capture" });
  const errorsBody = h("div", { "aria-live": "assertive", "data-testid": "errors" });
  const jobsBody = h("div", { "data-testid": "jobs" });
  const viewerBody = h("div", { class: "layers-3d" });

  root.append(
    h("h1", { class: "visually-hidden" }, "Operator console"),
    h("div", { class: sessionId ? "console-grid" : "console-grid no-session" },
      h("div", { class: "col-left" },
        h("section", { class: "panel", "aria-labelledby": "devices-h" }, h("h2", { id: "devices-h" }, "Devices"), devicesBody),
        h("section", { class: "panel", "aria-labelledby": "sessions-h" }, h("h2", { id: "sessions-h" }, "Sessions"), sessionsBody),
      ),
      h("div", { class: "col-main" },
        h("section", { class: "panel", "aria-labelledby": "session-h" }, sessionBody),
        h("section", { class: "panel grow", "aria-label": "Finished layers in 3D" }, viewerBody),
      ),
      h("div", { class: "col-right" },
        h("section", { class: "panel", "aria-labelledby": "capture-h" }, h("h2", { id: "capture-h" }, "Capture"), captureBody),
        errorsBody,
        h("section", { class: "panel", "aria-labelledby": "jobs-h" }, h("h2", { id: "jobs-h" }, "Job queue"), jobsBody),
      ),
    ),
  );
  const layerView = sessionId ? new LayerView(api, viewerBody, "Finished layers") : null;
  if (!sessionId) viewerBody.append(h("p", { class: "muted" }, "Open or create a session to see its layers in 3D."));
  if (layerView?.viewer) app.hooks.benchOrbit = (s?: number) => layerView.viewer!.benchOrbit(s);

  // --- errors ------------------------------------------------------------------------------------
  function showError(key: string, err: unknown, context: "job" | "capture" | "request", extra: { layer?: number; jobId?: number } = {}) {
    if (shownErrors.has(key)) return;
    shownErrors.add(key);
    errorsBody.prepend(
      errorBox(err, {
        context,
        actions: {
          rescan: extra.layer !== undefined && session ? () => void startCapture(extra.layer!) : undefined,
          "retry-job": extra.jobId ? () => void api.retryJob(extra.jobId!).then(() => refreshJobs(), (e) => showError(`retry-${Date.now()}`, e, "request")) : undefined,
          abort: () => void abort(),
          calibrate: () => navigate("/calibration"),
          "sign-in": () => app.signOut(),
        },
        onDismiss: () => undefined,
      }),
    );
  }

  // --- devices -----------------------------------------------------------------------------------
  function renderDevices() {
    clear(devicesBody);
    if (!devices) return;
    const d = devices;
    const cam = d.camera, tt = d.turntable;
    const camOk = cam.virtual ? cam.subject_ready : true;
    const rows: [string, string, boolean, string?][] = [
      ["Camera", `${cam.virtual ? "virtual camera" : cam.spec}${cam.virtual ? (cam.subject_ready ? ", subject ready" : cam.subject_error ? "" : ", building the subject…") : ""}`, camOk && !cam.subject_error, cam.subject_error ?? undefined],
      ["Turntable", `${tt.spec === "simulated" ? "simulated GRBL" : tt.spec}: ${tt.connected ? `${tt.state ?? "connected"}${tt.angle_deg != null ? `, at ${(((tt.angle_deg % 360) + 360) % 360).toFixed(1)}°` : ""}` : "not connected yet (connects at the first capture)"}${tt.firmware ? `, firmware ${tt.firmware}` : ""}`,
        (tt.connected || !d.last_error) && !/alarm/i.test(tt.state ?? ""),
        /alarm/i.test(tt.state ?? "") ? "The controller is in alarm (after a stop or a fault)." : undefined],
    ];
    const dl = h("dl", { class: "devices" });
    for (const [name, text, ok, fault] of rows) {
      const next = fault && /alarm/i.test(fault) ? "The station unlocks and homes it before the next capture; check nothing blocks the platter." : fault ? adviceFor(fault).next : "";
      dl.append(h("dt", {}, h("span", { class: `dot ${ok ? "ok" : "bad"}`, "aria-hidden": "true" }), name, h("span", { class: "visually-hidden" }, ok ? " (ok)" : " (fault)")), h("dd", {}, text, fault ? h("div", { class: "fault" }, fault, " ", next) : null));
    }
    devicesBody.append(dl);
    if (!d.owns_devices) devicesBody.append(h("p", { class: "fault" }, "This station process does not own the booth devices: captures run on the booth's station."));
    if (d.busy && d.current) {
      const f = progress && progress.job_id === d.current.job_id ? progress.fraction : (d.current.fraction ?? 0);
      devicesBody.append(h("p", { class: "busy", role: "status", "data-testid": "busy" }, `Busy: ${d.current.kind} (job ${d.current.job_id}, ${Math.floor(100 * f)}%)`));
    }
    for (const f of d.faults ?? []) devicesBody.append(h("div", { class: "fault" }, h("strong", {}, `${f.device}: `), f.message, h("div", {}, "Fix: ", f.fix)));
    if (d.last_error) {
      const a = adviceFor(d.last_error);
      devicesBody.append(h("div", { class: "fault", "data-testid": "last-device-error" }, h("strong", {}, `Last fault (${a.title}): `), d.last_error, h("div", {}, "What to do: ", a.next)));
    }
    devicesBody.append(h("p", { class: "muted small" }, `${d.fps} frames/s, ${d.capture_seconds} s per revolution${d.time_scale !== 1 ? `, simulated ${d.time_scale}× faster` : ""}.`));
  }

  async function refreshDevices() {
    try {
      devices = await api.devices();
      renderCapture(); // first: it takes the booth's progress report, which the busy line shows
      renderDevices();
      renderScanForm();
    } catch (e) {
      if (e instanceof ApiError && e.status === 401) app.signOut();
    }
  }

  // --- sessions -----------------------------------------------------------------------------------
  const nameIn = h("input", { type: "text", id: "new-name", required: true, maxlength: 200, autocomplete: "off", "data-testid": "new-session-name" });
  const refIn = h("input", { type: "text", id: "new-ref", maxlength: 200, autocomplete: "off" });
  const garmentBoxes = GARMENTS.map((g) => h("input", { type: "checkbox", value: g, "data-testid": `plan-${g}` }));
  const newForm = h("form", { class: "new-session", "aria-label": "New session" },
    field("Name", nameIn, "Who is scanned (a label; no personal data needed)"),
    field("Subject id (optional)", refIn),
    h("fieldset", {}, h("legend", {}, "Garments planned, innermost first"),
      h("div", { class: "garment-boxes" }, ...garmentBoxes.map((b) => h("label", { class: "check" }, b, " ", garmentName(b.value))))),
    h("div", { class: "row" }, button("Create session", () => undefined, { type: "submit", cls: "primary", keys: "Control+Enter", testid: "create-session" })),
  );
  newForm.addEventListener("submit", (e) => {
    e.preventDefault();
    void createSession();
  });
  const list = h("ul", { class: "session-list", "data-testid": "session-list" });
  sessionsBody.append(
    h("details", { class: "new", open: !sessionId }, h("summary", {}, "New session ", h("kbd", { "aria-hidden": "true" }, "N")), newForm),
    list,
    h("p", {}, h("a", { href: "#/browse/sessions" }, "All sessions…")),
  );

  async function createSession() {
    const name = nameIn.value.trim();
    if (!name) {
      nameIn.focus();
      return;
    }
    const garments = garmentBoxes.filter((b) => b.checked).map((b) => b.value);
    const why = planRefusal(subjectGarments(), garments);
    if (why) {
      showError(`plan-${Date.now()}`, new Error(`This booth cannot scan that plan: ${why}.`), "request");
      return;
    }
    try {
      const s = await api.createSession({ name, subject_ref: refIn.value.trim() || null, garments });
      toast(`Session ${s.id} created`, "ok");
      navigate(`/session/${s.id}`);
    } catch (e) {
      showError(`create-${Date.now()}`, e, "request");
    }
  }

  async function refreshSessions() {
    try {
      const page = await api.sessions({ limit: 12 });
      clear(list);
      for (const s of page.items) {
        list.append(h("li", { class: s.id === sessionId ? "current" : "" },
          h("a", { href: `#/session/${s.id}`, "aria-current": s.id === sessionId ? "true" : null }, `#${s.id} ${s.name}`),
          h("span", { class: "muted small" }, ` ${s.state}, ${s.garments.length} garment${s.garments.length === 1 ? "" : "s"}, ${fmtAge(s.created_at)}`)));
      }
      if (!page.items.length) list.append(h("li", { class: "muted" }, "No sessions yet."));
    } catch (e) {
      showError("sessions", e, "request");
    }
  }

  // --- the open session ---------------------------------------------------------------------------
  const garmentSel = h("select", { id: "scan-garment", "data-testid": "scan-garment" }, ...GARMENTS.map((g) => h("option", { value: g }, garmentName(g))));
  const secondsIn = h("input", { type: "number", id: "scan-seconds", min: 1, max: 600, step: 1, placeholder: "default", "data-testid": "scan-seconds" });
  const scanBtn = button("Scan next layer", () => void startCapture(nextLayer()), { cls: "primary big", keys: "s", testid: "scan-next" });
  const scanNote = h("p", { class: "muted small", role: "status" });
  const scanForm = h("div", { class: "scan-form", role: "group", "aria-label": "Scan the next layer" },
    field("Garment put on", garmentSel),
    field("Revolution, seconds", secondsIn, "empty = the station's default"),
    scanBtn, scanNote);

  function layers(): Layer[] {
    return (session?.layers ?? []) as Layer[];
  }

  /** Capture a layer again, after a confirmation when that undoes an approval. */
  async function rescan(layer: number, garment: string | null) {
    const warn = rescanWarning(layers(), layer, !!characterStatus()?.artifact);
    if (warn && !(await confirmDialog(`Re-scan layer ${layer}?`, warn, { confirm: `Re-scan layer ${layer}` }))) return;
    await startCapture(layer, garment);
  }

  function characterStatus(): CharacterStatus | null {
    return ((session as unknown as { character_status?: CharacterStatus })?.character_status) ?? null;
  }

  /** The next layer to capture: one above the highest layer that has not failed. */
  function nextLayer(): number {
    const done = layers().filter((l) => l.state !== "failed").map((l) => l.layer);
    return done.length ? Math.max(...done) + 1 : 0;
  }

  function renderScanForm() {
    if (!session) return;
    const n = nextLayer();
    const planned = session.garments[n - 1];
    if (n === 0) {
      garmentSel.disabled = true;
      garmentSel.value = "";
    } else {
      garmentSel.disabled = false;
      if (planned && document.activeElement !== garmentSel && !garmentSel.dataset.touched) garmentSel.value = planned;
    }
    const busy = !!devices?.busy;
    const avail = devices?.camera.layers_available;
    scanBtn.disabled = busy || session.state !== "open" || !devices?.owns_devices || (avail != null && n > avail);
    scanBtn.firstChild!.textContent = n === 0 ? "Scan layer 0 (naked)" : `Scan layer ${n} (${garmentName(garmentSel.value)})`;
    scanNote.textContent = session.state !== "open" ? "The session is closed: reopen it to scan." : busy ? "The booth is busy." : avail != null && n > avail ? `The virtual subject wears ${avail} garment(s): layers 0 to ${avail} can be scanned.` : n === 0 ? "The subject stands on the platter in tight underwear." : `The subject has put on the ${garmentName(garmentSel.value).toLowerCase()}.`;
  }
  garmentSel.addEventListener("change", () => {
    garmentSel.dataset.touched = "1";
    renderScanForm();
  });

  function stateBadge(state: string) {
    return h("span", { class: `badge ${state}`, "data-state": state }, state);
  }

  function renderSession() {
    clear(sessionBody);
    if (!session) {
      sessionBody.append(h("h2", { id: "session-h" }, "No session open"), h("p", { class: "muted" }, "Create a session (N) or open one from the list."));
      return;
    }
    const s = session;
    const toggle = button(s.state === "open" ? "Close session" : "Reopen session", async () => {
      try {
        session = { ...(await api.updateSession(s.id, { state: s.state === "open" ? "closed" : "open" })), layers: s.layers };
        renderSession();
      } catch (e) {
        showError(`close-${Date.now()}`, e, "request");
      }
    });
    sessionBody.append(
      h("div", { class: "session-head" },
        h("h2", { id: "session-h" }, `Session #${s.id}: ${s.name}`),
        stateBadge(s.state),
        s.subject_ref ? h("span", { class: "muted" }, `subject ${s.subject_ref}`) : null,
        h("span", { class: "spacer" }),
        h("a", { href: `#/plots/${s.id}`, class: "button-link" }, "Plots"),
        h("a", { href: `#/animation/${s.id}`, class: "button-link", "data-testid": "animation-link", title: s.character ? "Animate the dressed character" : "The dressed character is made once every layer is approved" }, "Animation"),
        toggle),
    );
    // The layer plan: 0 naked, then each planned garment, then any layer scanned beyond the plan.
    const byLayer = new Map(layers().map((l) => [l.layer, l]));
    const count = Math.max(s.garments.length, ...layers().map((l) => l.layer)) + 1;
    const table = h("table", { class: "plan", "data-testid": "layer-plan" },
      h("caption", {}, "Layer plan"),
      h("thead", {}, h("tr", {}, ...["Layer", "Wearing", "State", "Scan", ""].map((t) => h("th", { scope: "col" }, t)))));
    const tbody = h("tbody");
    for (let k = 0; k < count; k++) {
      const l = byLayer.get(k);
      const garment = k === 0 ? null : (l?.garment ?? s.garments[k - 1] ?? null);
      const scanArt = l?.artifacts?.scan;
      const actions = h("div", { class: "actions" });
      if (l && l.state !== "capturing") actions.append(button("Re-scan", () => void rescan(k, garment), { title: `Capture layer ${k} again (a new version)`, testid: `rescan-${k}`, disabled: !!devices?.busy || s.state !== "open" }));
      if (l && k >= 1 && (l.state === "ready" || l.artifacts?.segmentation)) actions.append(h("a", { href: `#/review/${s.id}/${k}`, class: "button-link", "data-testid": `review-${k}` }, "Review"));
      if (l?.state === "failed" && l.artifacts?.rotation) actions.append(button("Reprocess", () => void api.reprocess(l.scan.id).then(refreshSession, (e) => showError(`re-${Date.now()}`, e, "request"))));
      if (!l && k >= 1 && k === count - 1 && k - 1 < s.garments.length) actions.append(button("Remove from plan", () => void setPlan(s.garments.slice(0, -1))));
      tbody.append(h("tr", { "data-layer": k, "data-state": l?.state ?? "planned" },
        h("th", { scope: "row" }, String(k)),
        h("td", {}, garmentName(garment)),
        h("td", {}, l ? stateBadge(l.state) : h("span", { class: "muted" }, "not scanned"),
          l?.state === "processing" && l.scan.step ? h("span", { class: "muted small", "data-testid": `step-${k}` }, ` ${l.scan.step}`) : null,
          l?.scan.failure_reason ? h("div", { class: "fault small" }, l.scan.failure_reason) : null,
          l?.reopened ? h("div", { class: "notice small", role: "note", "data-testid": `reopened-${k}` }, h("strong", {}, "Back to review: "), l.reopened) : null),
        h("td", { class: "small" }, l ? `v${l.scan.version}${l.versions.length > 1 ? ` of ${l.versions.length}` : ""}${scanArt ? `, ${scanArt.meta?.vertices ?? "?"} vertices` : ""}` : ""),
        h("td", {}, actions)));
    }
    table.append(tbody);
    const addSel = h("select", { id: "plan-add", "aria-label": "Garment to add to the plan" }, ...GARMENTS.map((g) => h("option", { value: g }, garmentName(g))));
    sessionBody.append(table, characterNote(s.id) ?? "",
      h("div", { class: "row small" }, addSel, button("Add to plan", () => void setPlan([...s.garments, addSel.value]), { disabled: s.state !== "open" })),
      scanForm);
    renderScanForm();
  }

  /** The dressed character under the plan: current, out of date (why, and what makes it current), being made. */
  function characterNote(sid: number): HTMLElement | null {
    const c = characterStatus();
    if (!c || c.state === "none" || !c.artifact) return null;
    const v = `Dressed character v${c.artifact.version}`;
    if (c.state === "current") return h("p", { class: "small", "data-testid": "character-status", "data-state": c.state }, `${v}: made from the approved layers as they are. `, h("a", { href: `#/animation/${sid}` }, "Animate it"));
    return h("div", { class: c.state === "building" ? "notice small" : "notice small stale", role: "status", "data-testid": "character-status", "data-state": c.state },
      h("strong", {}, `${v} is out of date: `), c.reason ?? "");
  }

  /** The garments the booth's virtual subject wears (null: a real camera, or not built yet). */
  function subjectGarments(): string[] | null {
    return (devices?.camera as { subject_garments?: string[] | null } | undefined)?.subject_garments ?? null;
  }

  async function setPlan(garments: string[]) {
    if (!session) return;
    const why = planRefusal(subjectGarments(), garments);
    if (why) {
      showError(`plan-${Date.now()}`, new Error(`This booth cannot scan that plan: ${why}.`), "request");
      return;
    }
    try {
      const s = await api.updateSession(session.id, { garments });
      session = { ...s, layers: session.layers };
      renderSession();
    } catch (e) {
      showError(`plan-${Date.now()}`, e, "request");
    }
  }

  let sessionTimer = 0;
  function refreshSessionSoon() {
    window.clearTimeout(sessionTimer);
    sessionTimer = window.setTimeout(() => void refreshSession(), 400);
  }

  async function refreshSession() {
    if (!sessionId || disposed) return;
    try {
      session = await api.session(sessionId);
    } catch (e) {
      if (e instanceof ApiError && e.status === 404) {
        clear(sessionBody);
        sessionBody.append(h("h2", { id: "session-h" }, `Session #${sessionId}`), errorBox(e));
        session = null;
        return;
      }
      showError(`session-${(e as Error).message}`, e, "request");
      return;
    }
    renderSession();
    void layerView?.update(layers());
    root.dataset.layersReady = layers().filter((l) => l.state === "ready").map((l) => l.layer).join(" ");
  }

  // --- capture ------------------------------------------------------------------------------------
  async function startCapture(layer: number, garment?: string | null) {
    if (!session) return;
    const g = layer === 0 ? null : (garment ?? (layer === nextLayer() ? garmentSel.value : session.garments[layer - 1])) || null;
    const seconds = secondsIn.value ? Number(secondsIn.value) : null;
    try {
      const r = await api.startCapture(session.id, { layer, garment: g, seconds });
      captureJobId = r.job.id;
      progress = mergeProgress(null, { job_id: r.job.id, scan_id: r.scan.id, phase: "starting", message: r.job.message ?? "starting the turntable" }, Date.now());
      captureState = "running";
      captureBody.dataset.job = String(r.job.id);
      renderCapture();
      toast(`Capturing ${layerName(layer, g)}`, "info");
      await refreshDevices();
      refreshSessionSoon();
    } catch (e) {
      showError(`capture-${Date.now()}`, e, "capture", { layer });
    }
  }

  async function abort() {
    try {
      await api.abort();
      toast("Abort sent: the platter stops", "info");
    } catch (e) {
      showError(`abort-${Date.now()}`, e, "request");
    }
    void refreshDevices();
  }

  let captureState: "idle" | "running" | "succeeded" | "failed" = "idle";
  const dialNeedle = svg("line", { x1: 60, y1: 60, x2: 60, y2: 12, class: "needle" });
  const dialArc = svg("path", { class: "arc", d: "" });
  const dial = svg("svg", { viewBox: "0 0 120 120", class: "dial", role: "img", "aria-label": "Turntable angle" },
    svg("circle", { cx: 60, cy: 60, r: 50, class: "platter" }), dialArc, dialNeedle, svg("circle", { cx: 60, cy: 60, r: 4, class: "hub" }));
  const angleOut = h("output", { "data-testid": "capture-angle", "aria-label": "Turntable angle, degrees" }, "—");
  const framesOut = h("output", { "data-testid": "capture-frames", "aria-label": "Frames captured" }, "—");
  const bar = h("progress", { max: 1, value: 0, "aria-label": "Capture progress", "data-testid": "capture-progress" });
  const phaseOut = h("p", { class: "muted small", role: "status", "data-testid": "capture-phase" });
  const abortBtn = button("Abort capture", () => void abort(), { cls: "danger big", keys: "Escape", testid: "abort" });
  const depthImg = h("img", { alt: "Live depth preview", class: "depth-preview", hidden: true, "data-testid": "depth-preview" });
  const depthBox = h("div", { class: "depth-box" });
  const liveNote = h("div");
  captureBody.append(
    h("div", { class: "capture-top" }, dial, h("dl", { class: "readout" }, h("dt", {}, "Angle"), h("dd", {}, angleOut, "°"), h("dt", {}, "Frames"), h("dd", {}, framesOut))),
    bar, phaseOut, abortBtn, depthBox, liveNote,
  );
  const missingPreview = caps ? caps.missing(ROUTES.depthPreview, ROUTES.meshPreview) : [ROUTES.depthPreview, ROUTES.meshPreview];
  depthBox.append(depthImg);
  if (missingPreview.length) liveNote.append(missingNotice("Live depth preview and growing fused mesh", missingPreview));

  function renderCapture() {
    const cur = devices?.current;
    const running = !!cur && cur.kind === "capture";
    if (running && cur) {
      if (!progress || progress.job_id !== cur.job_id) captureState = "running";
      const was = progress;
      progress = mergeProgress(progress, cur as ProgressReport, Date.now());
      if (progress !== was) renderJobs(); // the job row shows the same record
    }
    if (progress) {
      // Degrees of this turn the frames read cover (0 to 360, not the controller's position):
      // the dial and the bar are the same figure, so they move and end together.
      const a = Math.min(progress.degrees, Math.max(0, progress.angle_deg));
      angleOut.textContent = a.toFixed(1);
      framesOut.textContent = String(progress.frames);
      bar.value = Math.min(1, progress.fraction);
      dialNeedle.setAttribute("transform", `rotate(${a % 360} 60 60)`);
      const t = (Math.min(359.9, a) * Math.PI) / 180;
      dialArc.setAttribute("d", a > 0 ? `M60 10 A50 50 0 ${t > Math.PI ? 1 : 0} 1 ${60 + 50 * Math.sin(t)} ${60 - 50 * Math.cos(t)}` : "");
      dial.dataset.angle = a.toFixed(2);
    }
    const left = progress && captureState === "running" ? fmtLeft(secondsLeft(progress, Date.now())) : "";
    phaseOut.textContent = (running || captureState === "running") && progress ? `${phaseText(progress)}${left ? ` ${left[0].toUpperCase()}${left.slice(1)}.` : ""}`
      : { idle: "No capture running.", running: "Starting…", succeeded: "Rotation captured; fusion follows in the job queue.", failed: "The capture failed (see the message)." }[captureState];
    captureBody.dataset.state = running ? "running" : captureState;
    if (progress) captureBody.dataset.job = String(progress.job_id);
    abortBtn.disabled = !devices?.busy;
  }

  let previewBusy = false;
  let lastMeshTag: string | null = null;
  async function pollPreview() {
    if (!previewBusy && lastMeshTag !== null && devices?.current?.kind !== "capture") {
      // The capture is over; the growing mesh gives way to the fused scan when its job is done.
      layerView?.removeExtra("live");
      lastMeshTag = null;
      depthImg.hidden = true;
    }
    if (previewBusy || !devices?.busy || devices.current?.kind !== "capture" || missingPreview.length) return;
    previewBusy = true;
    try {
      const blob = await api.depthPreview();
      if (blob) {
        const old = depthImg.src;
        depthImg.src = URL.createObjectURL(blob);
        depthImg.hidden = false;
        if (old.startsWith("blob:")) URL.revokeObjectURL(old);
      }
      const m = await api.meshPreview();
      if (m && m.etag !== lastMeshTag && m.data.byteLength) {
        lastMeshTag = m.etag;
        layerView?.setExtra("live", "Growing fused mesh (live)", plyMesh(m.data, { color: 0x7fd1b9 }));
      }
    } catch {
      /* between frames the preview may not exist yet */
    } finally {
      previewBusy = false;
    }
  }

  // --- jobs ---------------------------------------------------------------------------------------
  function renderJobs() {
    clear(jobsBody);
    etaLines = [];
    if (!jobs.length) {
      jobsBody.append(h("p", { class: "muted" }, "No jobs yet."));
      return;
    }
    const ul = h("ul", { class: "jobs" });
    for (const j of jobs) {
      // The running capture's row shows the capture's own progress record (the dial's and the bar's).
      const live = j.kind === "capture" && j.state === "running" && progress?.job_id === j.id ? progress : null;
      const value = live ? live.fraction : j.progress;
      const message = live ? live.message : j.message;
      // Percent done and the time left: the capture's from its own record (the dial's), every
      // other job's from the station's estimate of its pace.
      const left = () => (live ? secondsLeft(live, Date.now()) : jobSecondsLeft(j, jobSeen.get(j.id) ?? Date.now(), Date.now()));
      const eta = j.state === "running" ? h("div", { class: "small job-eta", "data-testid": `job-eta-${j.id}` }, jobProgressText(value, left())) : null;
      if (eta) etaLines.push({ el: eta, text: () => jobProgressText(value, left()) });
      const li = h("li", { "data-state": j.state, "data-kind": j.kind, "data-testid": `job-${j.id}` },
        h("div", { class: "job-head" }, h("strong", {}, `#${j.id} ${j.kind}`), j.layer != null && j.session_id ? h("span", { class: "muted" }, ` layer ${j.layer}`) : null, " ", stateBadge(j.state)),
        j.state === "running" || j.state === "queued" ? h("progress", { max: 1, value, "aria-label": `Job ${j.id} progress` }) : null,
        eta,
        message ? h("div", { class: "small muted job-message" }, message) : null);
      if (j.error) {
        const a = adviceFor(j.error, undefined, j.kind === "capture" ? "capture" : "job");
        li.append(h("div", { class: "fault small" }, j.error, h("div", {}, "What to do: ", a.next)));
      }
      const acts = h("div", { class: "row small" });
      if ((j.state === "queued" || j.state === "running") && j.kind !== "capture" && j.kind !== "calibrate") acts.append(button("Cancel", () => void api.cancelJob(j.id).then(refreshJobs, (e) => showError(`cancel-${Date.now()}`, e, "request"))));
      if ((j.state === "failed" || j.state === "cancelled") && j.kind !== "capture" && j.kind !== "calibrate") acts.append(button("Retry", () => void api.retryJob(j.id).then(refreshJobs, (e) => showError(`retry-${Date.now()}`, e, "request")), { testid: `retry-${j.id}` }));
      if (acts.childNodes.length) li.append(acts);
      ul.append(li);
    }
    jobsBody.append(ul);
  }

  let jobsTimer = 0;
  function refreshJobsSoon() {
    window.clearTimeout(jobsTimer);
    jobsTimer = window.setTimeout(() => void refreshJobs(), 200);
  }

  async function refreshJobs() {
    try {
      const [mine, running, queued] = await Promise.all([
        sessionId ? api.jobs({ session_id: sessionId, limit: 20 }) : api.jobs({ limit: 15 }),
        api.jobs({ state: "running", limit: 10 }),
        api.jobs({ state: "queued", limit: 10 }),
      ]);
      const seen = new Map<number, Job>();
      const now = Date.now();
      for (const j of [...running.items, ...queued.items, ...mine.items]) {
        seen.set(j.id, j);
        jobSeen.set(j.id, now);
      }
      jobs = [...seen.values()].sort((a, b) => b.id - a.id);
      renderJobs();
    } catch (e) {
      showError("jobs", e, "request");
    }
  }

  // --- live events --------------------------------------------------------------------------------
  function onEvent(e: StationEvent) {
    if (disposed) return;
    const d = e.data ?? {};
    switch (true) {
      case e.type === "capture.progress":
        if (progress?.job_id !== d.job_id || captureState === "idle") captureState = "running";
        if (progress !== null && progress.job_id === d.job_id && progress.phase === "written") return; // the capture is over
        progress = mergeProgress(progress, d as ProgressReport, Date.now());
        if (devices && !devices.busy) devices.busy = true;
        renderCapture();
        renderJobs();
        renderDevices();
        void pollPreview();
        return;
      case e.type === "job.progress": {
        // {job_id, kind, progress, message}: a running job's figures, not a whole job.
        const j = jobs.find((x) => x.id === d.job_id);
        if (j) {
          j.progress = Number(d.progress) || j.progress;
          j.message = d.message ?? j.message;
          j.seconds_left = d.seconds_left ?? null;
          jobSeen.set(j.id, Date.now());
          renderJobs();
        }
        return;
      }
      case e.type.startsWith("job."): {
        const j = d as Job;
        jobSeen.set(j.id, Date.now());
        const i = jobs.findIndex((x) => x.id === j.id);
        if (i >= 0) jobs[i] = j;
        else if (!sessionId || j.session_id === sessionId || j.session_id === null) jobs.unshift(j);
        renderJobs();
        refreshJobsSoon();
        if (j.kind === "capture" && (j.state === "succeeded" || j.state === "failed")) {
          if (j.id === captureJobId || j.session_id === sessionId) {
            captureState = j.state === "succeeded" ? "succeeded" : "failed";
            if (j.state === "succeeded" && progress?.job_id === j.id) progress = completeProgress(progress, Date.now());
          }
          if (j.state === "failed" && j.session_id === sessionId) showError(`job-${j.id}`, new Error(j.error ?? "the capture failed"), "capture", { layer: j.layer });
          void refreshDevices();
        } else if (j.state === "failed" && j.session_id === sessionId) {
          showError(`job-${j.id}`, new Error(`${j.kind} job ${j.id} failed: ${j.error ?? "no reason given"}`), "job", { jobId: j.id, layer: j.layer });
        }
        // The layer states change when a job ends (each read of a session is audited: keep them few).
        if (j.session_id === sessionId && ["succeeded", "failed", "cancelled"].includes(j.state)) refreshSessionSoon();
        return;
      }
      case e.type === "device.error":
        void refreshDevices();
        if (e.session_id !== sessionId) showError(`dev-${e.id}`, new Error(String(d.message ?? "device error")), "capture");
        return;
      case e.type.startsWith("scan.") || e.type === "artifact.created" || e.type.startsWith("session.") || e.type === "character.ready":
        if (e.session_id === sessionId) refreshSessionSoon();
        // An approved layer sent back to review by a change below it: say so now (the plan keeps the reason).
        if (e.type === "scan.processing" && d.reason && e.session_id === sessionId) toast(`Layer ${d.layer} back to review: ${d.reason}`, "info");
        if (e.type.startsWith("session.")) void refreshSessions();
        return;
    }
  }
  const off = app.on(onEvent);

  // --- shortcuts ----------------------------------------------------------------------------------
  app.shortcuts.add({ keys: "n", description: "New session", run: () => {
    (newForm.closest("details") as HTMLDetailsElement).open = true;
    nameIn.focus();
  } });
  app.shortcuts.add({ keys: "Control+Enter", description: "Create the session (in the new-session form)", when: () => newForm.contains(document.activeElement), run: () => void createSession() });
  app.shortcuts.add({ keys: "s", description: "Scan the next layer", when: () => !!session && !scanBtn.disabled, run: () => void startCapture(nextLayer()) });
  app.shortcuts.add({ keys: "Escape", description: "Abort the running capture (stops the platter)", when: () => !!devices?.busy && !document.querySelector("dialog[open]"), run: () => void abort() });

  // --- start --------------------------------------------------------------------------------------
  renderSession();
  renderCapture();
  await Promise.all([refreshDevices(), refreshSessions(), refreshJobs(), refreshSession()]);
  timers.push(window.setInterval(() => void refreshDevices(), 2000));
  timers.push(window.setInterval(() => void pollPreview(), 700));
  timers.push(window.setInterval(() => etaLines.forEach((l) => (l.el.textContent = l.text())), 1000));

  return () => {
    disposed = true;
    off();
    timers.forEach((t) => window.clearInterval(t));
    window.clearTimeout(sessionTimer);
    window.clearTimeout(jobsTimer);
    delete app.hooks.benchOrbit;
    layerView?.dispose();
  };
}
