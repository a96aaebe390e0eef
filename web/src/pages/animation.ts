/**
 * The animation preview: the session's dressed character driven by a motion clip, baked by the
 * station (`POST /sessions/{id}/animations`, the `animate` job) in up to three modes (linear
 * blend skinning only, cloth simulation only, and their blend, Eq. 8) and played side by side.
 *
 * - Make: pick a clip (the station's library or one uploaded here; an upload the parser refuses
 *   shows its message), how much of it, the blend's physics weights and the modes; start the
 *   job and follow its progress.
 * - Play: every view loads its mode's glTF; one {@link SharedClock} drives all of them (each
 *   frame every view is posed at the clock's time before any is drawn, so they never drift
 *   apart), with play/pause, a scrub slider over the frames, single-frame steps, the frame and
 *   time; orbiting one view moves the others' cameras with it; each layer (the body, every
 *   garment) shows or hides in all views at once.
 *
 * The views load the station's preview glTFs (quantised, a few MB per second of animation): the
 * download shows bytes received of the total over all views, then each view is prepared in turn,
 * yielding to the browser between steps.  A running bake shows its overall share and an estimate
 * of the time left (from the job's progress rate as this page saw it), not only the mode's frame.
 *
 * For the tests and the curious: `main[data-state]` (empty, loading, ready), `data-frame`,
 * `data-frames`, `data-playing`, `data-animation` (the artifact id), the download's
 * `[data-testid=anim-download]` (`data-received`, `data-total`, bytes), the bake's estimate
 * `[data-testid=anim-eta]` (`data-seconds-left`) and
 * `window.layerscan.hooks.animationViews()` (per view: its mode, clip time and how much of its
 * canvas is drawn on).
 */

import { ApiError, ROUTES, type AnimationMode, type Artifact, type Clip, type Job, type Session } from "../api";
import { SharedClock, clockText, percent } from "../clock";
import { type App, type Cleanup, navigate } from "../main";
import { AnimatedView, type PreviewInfo, nextFrame, readWithProgress } from "../player";
import { jobProgressText, jobSecondsLeft, percentText } from "../progress";
import { button, clear, errorBox, field, fmtBytes, h, missingNotice, toast } from "../ui";
import { sessionPicker } from "./sessionpicker";

const MODES: { mode: AnimationMode; title: string; what: string }[] = [
  { mode: "lbs", title: "LBS", what: "linear blend skinning only: the cloth follows the bones" },
  { mode: "physics", title: "Physics", what: "cloth simulation only: the garments hang and swing, pushed by the body and the layers below" },
  { mode: "blend", title: "Blend", what: "Eq. 8: the simulation blended with skinning by the physics weights" },
];

export async function animationPage(app: App, root: HTMLElement, params: string[]): Promise<Cleanup> {
  const api = app.api;
  root.append(h("h1", { class: "page-title" }, "Animation"));
  root.dataset.state = "empty";
  const picked = await sessionPicker(app, root, "animation", params, "anim-session", "No sessions yet: scan a subject first.");
  if (picked === null) return () => undefined;
  const sessionId: number = picked;
  const missing = app.caps ? app.caps.missing(ROUTES.clips, ROUTES.startAnimation, ROUTES.animations) : [];
  if (missing.length) {
    root.append(missingNotice("Animating the dressed character", missing));
    return () => undefined;
  }
  const session = await api.session(sessionId);

  let disposed = false;
  let busy = false;
  let clips: Clip[] = [];
  let views: { mode: AnimationMode; view: AnimatedView }[] = [];
  let clock: SharedClock | null = null;
  let raf = 0;
  let loading: AbortController | null = null;
  let current: Artifact | null = null;
  const hidden = new Set<string>();

  // --- layout ---------------------------------------------------------------------------------------
  const clipSel = h("select", { id: "anim-clip", "data-testid": "anim-clip" });
  const clipInfo = h("p", { class: "small muted", "data-testid": "clip-info" });
  const upload = h("input", { type: "file", id: "anim-upload", accept: ".bvh,text/plain" });
  const uploadBtn = button("Upload", () => void uploadClip(), { testid: "upload-clip", title: "Store the BVH file with the session (the station checks that it parses and drives the body)" });
  const seconds = h("input", { type: "number", id: "anim-seconds", min: "0.1", max: "600", step: "0.1", value: "2", "data-testid": "anim-seconds" });
  const weights = h("select", { id: "anim-weights" },
    h("option", { value: "smooth" }, "smooth (per vertex, by distance to the body)"),
    h("option", { value: "paper" }, "paper (Eq. 9, one weight per garment part)"));
  const modeBoxes = new Map<AnimationMode, HTMLInputElement>();
  const modesSet = h("fieldset", {}, h("legend", {}, "Modes"),
    ...MODES.map(({ mode, title }) => {
      const box = h("input", { type: "checkbox", id: `mode-${mode}`, checked: true, "data-testid": `mode-${mode}` });
      modeBoxes.set(mode, box);
      return h("label", { class: "check" }, box, ` ${title}`);
    }));
  const animateBtn = button("Animate", () => void start(), { keys: "a", cls: "primary", testid: "animate" });
  const jobBox = h("div", { class: "anim-job", "data-testid": "anim-job", "aria-live": "polite" });
  const errors = h("div", { "aria-live": "assertive", "data-testid": "anim-errors" });
  const makePanel = h("section", { class: "panel anim-make", "aria-labelledby": "anim-make-h" },
    h("h2", { id: "anim-make-h" }, "Make an animation"),
    field("Motion clip", clipSel), clipInfo,
    h("div", { class: "row upload-row" }, field("Upload a BVH clip", upload), uploadBtn),
    field("Seconds of the clip", seconds, "From its start. The station bakes at most its animation_max_seconds (10 s unless set otherwise)."),
    field("Physics weights of the blend", weights),
    modesSet,
    h("div", { class: "row" }, animateBtn),
    jobBox, errors);

  const artSel = h("select", { id: "anim-artifact", "data-testid": "anim-artifact" });
  const viewsBox = h("div", { class: "anim-views", "data-testid": "anim-views" });
  const playBtn = button("Play", () => togglePlay(), { keys: "k", testid: "play", cls: "primary" });
  const backBtn = button("◀ Frame", () => stepFrames(-1), { keys: "j", testid: "step-back", title: "One frame back" });
  const fwdBtn = button("Frame ▶", () => stepFrames(1), { keys: "l", testid: "step-forward", title: "One frame forward" });
  const scrub = h("input", { type: "range", id: "anim-scrub", min: "0", max: "0", step: "1", value: "0", "aria-label": "Frame", "data-testid": "scrub", class: "scrub" });
  const counter = h("output", { for: "anim-scrub", class: "frame-counter", "data-testid": "frame-counter" }, "–");
  const loop = h("input", { type: "checkbox", id: "anim-loop", checked: true });
  const speed = h("select", { id: "anim-speed", "aria-label": "Playback speed" }, ...[0.25, 0.5, 1, 2].map((x) => h("option", { value: x, selected: x === 1 }, `${x}×`)));
  const layerBox = h("fieldset", { class: "anim-layers", "data-testid": "anim-layers" }, h("legend", {}, "Layers"));
  const transport = h("div", { class: "transport" }, playBtn, backBtn, fwdBtn, scrub, counter,
    h("label", { class: "check" }, loop, " Loop"), speed);
  const status = h("p", { class: "muted small", role: "status", "data-testid": "anim-status" });
  const playPanel = h("section", { class: "panel anim-play", "aria-labelledby": "anim-play-h" },
    h("div", { class: "row" }, h("h2", { id: "anim-play-h" }, "Preview"), h("span", { class: "spacer" }), field("Animation", artSel)),
    viewsBox, transport, layerBox, status,
    h("p", { class: "hint" }, "Drag a view to orbit (all three follow), wheel to zoom. K plays and pauses, J and L step one frame back and forward."));
  root.append(h("div", { class: "anim-grid" }, makePanel, playPanel));
  for (const el of [playBtn, backBtn, fwdBtn, scrub]) (el as HTMLButtonElement | HTMLInputElement).disabled = true;

  const character = session.character ?? null;
  /** Animate is offered once there is a character, a usable clip is chosen and no job of this page runs. */
  const updateAnimate = () => (animateBtn.disabled = busy || !character || !clipSel.value);
  animateBtn.disabled = true;
  if (!character) {
    const notice = h("div", { class: "notice", "data-testid": "no-character" }, ...noCharacterText(session));
    makePanel.insertBefore(notice, clipSel.parentElement);
    const dress = session.character_status?.job;
    if (dress && (dress.state === "queued" || dress.state === "running")) void followCharacter(dress.id, notice);
  }

  /** The dressed character being made: its dress job's progress and time left in the notice; the page
   * opens again with the character once it is made. */
  async function followCharacter(id: number, notice: HTMLElement) {
    const bar = h("progress", { max: 1, value: 0, "aria-label": "Dressed character progress" });
    const line = h("p", { class: "small", "data-testid": "character-build" }, "Waiting for a worker…");
    notice.append(bar, line);
    const gone = new Error("the page was left");
    try {
      const j = await api.waitJob(id, {
        intervalMs: 700,
        onProgress: (x) => {
          if (disposed) throw gone;
          bar.value = x.progress;
          line.textContent = x.state === "queued" ? "Waiting for a worker…" : x.state === "running" ? `Job ${x.id}: ${jobProgressText(x.progress, jobSecondsLeft(x, Date.now(), Date.now()))}${x.message ? `: ${x.message}` : ""}` : "";
        },
      });
      if (j.state === "succeeded") navigate(`/animation/${sessionId}`, true);
      else errors.prepend(errorBox(new Error(`making the dressed character (job ${j.id}) ${j.state}: ${j.error ?? "no reason given"}`), { context: "job", onDismiss: () => undefined }));
    } catch (e) {
      if (e !== gone && !disposed) errors.prepend(errorBox(e, { onDismiss: () => undefined }));
    }
  }

  // --- clips --------------------------------------------------------------------------------------------
  function clipText(c: Clip): string {
    if (c.error) return `${c.name}: cannot be used`;
    const extra = c.source === "upload" ? " (uploaded)" : "";
    return `${c.name}${extra}: ${c.duration_s?.toFixed(1)} s, ${c.frames} frames at ${Math.round(c.fps ?? 0)} fps`;
  }

  function renderClipInfo() {
    const c = clips.find((x) => x.id === clipSel.value);
    clipInfo.textContent = !c ? "" : c.error ? c.error : `${c.joints} joints${c.warnings.length ? `; ${c.warnings.join("; ")}` : ""}`;
    clipInfo.classList.toggle("fault", !!c?.error);
  }

  async function loadClips(select?: string) {
    try {
      clips = (await api.clips(sessionId)).items;
    } catch (e) {
      errors.prepend(errorBox(e));
      return;
    }
    const keep = select ?? clipSel.value;
    clear(clipSel);
    for (const c of clips) clipSel.append(h("option", { value: c.id, disabled: !!c.error }, clipText(c)));
    const usable = clips.filter((c) => !c.error);
    clipSel.value = usable.some((c) => c.id === keep) ? keep : (usable[0]?.id ?? "");
    if (!clips.length) clipInfo.textContent = "The station's clip library is empty (its mocap_dir setting): upload a BVH clip.";
    else renderClipInfo();
    updateAnimate();
  }
  clipSel.addEventListener("change", () => {
    renderClipInfo();
    updateAnimate();
  });

  async function uploadClip() {
    const file = upload.files?.[0];
    if (!file) {
      upload.focus();
      toast("Choose a BVH file first", "error");
      return;
    }
    uploadBtn.disabled = true;
    try {
      const name = file.name.replace(/[^A-Za-z0-9._ -]/g, "_").replace(/^[^A-Za-z0-9]+/, "").slice(0, 127) || "upload.bvh";
      const clip = await api.uploadClip(sessionId, name, file);
      toast(`Uploaded ${clip.name}`, "ok");
      upload.value = "";
      await loadClips(clip.id);
    } catch (e) {
      errors.prepend(errorBox(e, { onDismiss: () => undefined }));
    } finally {
      uploadBtn.disabled = false;
    }
  }

  // --- the job ------------------------------------------------------------------------------------------
  /** The bake overall, and the station's estimate of the time left (from the pace of the job's own progress). */
  function estimate(j: Job): { text: string; seconds: number | null } {
    if (j.state !== "running") return { text: "", seconds: null };
    const overall = `overall ${percentText(j.progress ?? 0)}`;
    const left = jobSecondsLeft(j, Date.now(), Date.now());
    if (left === null) return { text: `${overall}, estimating the time left…`, seconds: null };
    return { text: `${overall}, about ${duration(left)} left`, seconds: left };
  }

  function showJob(j: Job) {
    clear(jobBox);
    jobBox.dataset.state = j.state;
    jobBox.dataset.job = String(j.id);
    const pct = Math.round(100 * (j.state === "succeeded" ? 1 : j.progress));
    jobBox.append(
      h("div", { class: "row small" }, h("span", { class: `badge ${j.state}` }, j.state), ` job ${j.id}${j.reused ? " (the same animation was made before: reused)" : ""}`),
      h("progress", { max: "1", value: j.state === "succeeded" ? 1 : j.progress, "aria-label": `Animation job progress, ${pct}%`, "data-testid": "anim-progress" }),
      h("p", { class: "small", "data-testid": "anim-message" }, j.message ?? ""),
    );
    const eta = estimate(j);
    if (eta.text) {
      const el = h("p", { class: "small", "data-testid": "anim-eta" }, eta.text);
      if (eta.seconds !== null) el.dataset.secondsLeft = String(Math.round(eta.seconds));
      jobBox.append(el);
    }
  }

  async function follow(id: number) {
    busy = true;
    updateAnimate();
    try {
      for (;;) {
        if (disposed) return;
        const j = await api.job(id);
        if (disposed) return;
        showJob(j);
        if (j.state === "succeeded") {
          await loadAnimations(j.artifact_id ?? undefined);
          return;
        }
        if (j.state === "failed" || j.state === "cancelled") {
          errors.prepend(errorBox(new Error(j.error ?? `the animation job was ${j.state}`), {
            context: "job",
            actions: { "retry-job": () => void api.retryJob(j.id).then(() => follow(j.id), (e) => errors.prepend(errorBox(e))) },
            onDismiss: () => undefined,
          }));
          return;
        }
        await new Promise((r) => setTimeout(r, 400));
      }
    } catch (e) {
      if (!disposed) errors.prepend(errorBox(e, { onDismiss: () => undefined }));
    } finally {
      busy = false;
      updateAnimate();
    }
  }

  async function start() {
    if (busy || !character || !clipSel.value) return;
    const modes = MODES.map((m) => m.mode).filter((m) => modeBoxes.get(m)!.checked);
    if (!modes.length) {
      toast("Tick at least one mode", "error");
      return;
    }
    const s = seconds.value.trim() ? Number(seconds.value) : null;
    clear(errors);
    try {
      const started = await api.startAnimation(sessionId, { clip: clipSel.value, modes, seconds: s, weights: weights.value as "smooth" | "paper" });
      showJob(started.job);
      await follow(started.job.id);
    } catch (e) {
      errors.prepend(errorBox(e, { onDismiss: () => undefined }));
    }
  }

  // --- the animations and the players -----------------------------------------------------------------
  function artText(a: Artifact): string {
    const m = a.meta ?? {};
    return `v${a.version}: ${m.clip ?? "clip"}, ${Number(m.seconds ?? 0).toFixed(1)} s, ${(m.modes ?? []).join(", ")}${(m.modes ?? []).includes("blend") ? ` (${m.weights})` : ""}`;
  }

  let animations: Artifact[] = [];
  async function loadAnimations(select?: number) {
    try {
      animations = (await api.animations(sessionId, { limit: 50 })).items;
    } catch (e) {
      errors.prepend(errorBox(e));
      return;
    }
    clear(artSel);
    for (const a of animations) artSel.append(h("option", { value: a.id }, artText(a)));
    if (!animations.length) {
      status.textContent = character ? "No animation of this character yet: pick a clip and animate it." : "";
      return;
    }
    const target = animations.find((a) => a.id === select) ?? animations[0];
    artSel.value = String(target.id);
    if (current?.id !== target.id) await play(target);
  }
  artSel.addEventListener("change", () => {
    const a = animations.find((x) => String(x.id) === artSel.value);
    if (a) void play(a);
  });

  let downloadRow: HTMLElement | null = null;
  function disposeViews() {
    downloadRow?.remove();
    downloadRow = null;
    cancelAnimationFrame(raf);
    raf = 0;
    for (const v of views) v.view.dispose();
    views = [];
    clock = null;
    clear(viewsBox);
  }

  async function play(a: Artifact) {
    loading?.abort();
    const ctrl = new AbortController();
    loading = ctrl;
    disposeViews();
    current = a;
    root.dataset.state = "loading";
    root.dataset.animation = String(a.id);
    const m = a.meta ?? {};
    const modes = MODES.filter((x) => (m.modes ?? []).includes(x.mode));
    status.textContent = `Downloading ${modes.length} view(s)…`;
    const download = h("progress", { max: "1", value: "0", "aria-label": "Download of the animation's views", "data-testid": "anim-download" });
    const downloadText = h("span", { class: "small muted", "data-testid": "anim-download-text" });
    downloadRow = h("div", { class: "row small anim-download" }, download, downloadText);
    viewsBox.before(downloadRow);
    const received = modes.map(() => 0);
    const totals: (number | null)[] = modes.map(() => null);
    const showDownload = () => {
      const got = received.reduce((x, y) => x + y, 0);
      const known = totals.every((t) => t !== null);
      const total = known ? totals.reduce((x: number, y) => x + (y ?? 0), 0) : 0;
      download.dataset.received = String(got);
      if (known) {
        download.dataset.total = String(total);
        download.value = total ? got / total : 0;
        downloadText.textContent = `${fmtBytes(got)} of ${fmtBytes(total)}`;
      } else {
        download.removeAttribute("value"); // indeterminate: a size is not known yet
        downloadText.textContent = `${fmtBytes(got)} received`;
      }
    };
    const slots = modes.map(({ mode, title, what }) => {
      const stage = h("div", { class: "viewer anim-stage", "data-testid": `view-${mode}` });
      const pm = m.per_mode?.[mode] ?? {};
      const figures = pm.penetrating_fraction_max !== undefined
        ? `cloth inside the body or a lower layer: at most ${percent(pm.penetrating_fraction_max)} · ${strainText(pm)} · ${pm.ms_per_frame} ms per frame`
        : `${pm.ms_per_frame ?? "?"} ms per frame`;
      const heading = mode === "blend" ? `${title} (${m.weights} weights)` : title;
      viewsBox.append(h("figure", { class: "anim-view", "data-mode": mode },
        h("figcaption", {}, h("strong", {}, heading), h("span", { class: "small muted" }, `: ${what}`)),
        stage,
        h("p", { class: "small muted", "data-testid": `figures-${mode}` }, figures)));
      return { mode, title, stage };
    });
    try {
      const loaded = await Promise.all(slots.map(async ({ mode, title, stage }, i) => {
        const name: string = m.files?.[mode] ?? `${mode}/animation.glb`;
        const res = await api.request<Response>("GET", `/artifacts/${a.id}/files/${name.split("/").map(encodeURIComponent).join("/")}`, { raw: true, signal: ctrl.signal });
        const data = await readWithProgress(res, (got, total) => {
          received[i] = got;
          totals[i] = total;
          showDownload();
        });
        totals[i] = data.byteLength; // known now, whether or not the station sent a length
        showDownload();
        return { mode, stage, title, data };
      }));
      if (ctrl.signal.aborted || disposed) return;
      performance.mark("layerscan:animation-downloaded"); // the steps, for a performance trace
      for (const [i, { mode, stage, title, data }] of loaded.entries()) {
        status.textContent = `Preparing view ${i + 1} of ${loaded.length} (${title})…`;
        await nextFrame();
        if (ctrl.signal.aborted || disposed) return;
        const view = await AnimatedView.load(stage, `${title} view of the animation`, data);
        if (ctrl.signal.aborted || disposed) {
          view.dispose();
          return;
        }
        views.push({ mode, view });
        performance.mark(`layerscan:animation-view-${i + 1}`);
      }
    } catch (e) {
      if ((e as Error)?.name === "AbortError" || ctrl.signal.aborted) return;
      root.dataset.state = "empty";
      status.textContent = "";
      errors.prepend(errorBox(e, { onDismiss: () => undefined }));
      return;
    }
    clock = new SharedClock(Number(m.fps) || 30, Math.max(1, Number(m.frames) || 1));
    clock.loop = loop.checked;
    clock.speed = Number(speed.value);
    scrub.max = String(clock.frames - 1);
    for (const el of [playBtn, backBtn, fwdBtn, scrub]) (el as HTMLButtonElement | HTMLInputElement).disabled = false;
    // One framing for all: the views show the same body motion, so they start from one camera.
    const box = views[0]?.view.motionBox();
    if (box) for (const { view } of views) view.viewer.frameBox(box.clone());
    linkCameras();
    renderLayers();
    root.dataset.frames = String(clock.frames);
    root.dataset.state = "ready";
    status.textContent = `${m.frames} frames at ${m.fps} fps of ${m.clip}; ${(m.layers ?? []).map((l: any) => l.type).join(", ") || "no garment layers"}.${previewText(views[0]?.view.preview ?? null, Number(m.frames) || 0)}`;
    show();
  }

  /** Orbiting one view moves the other cameras the same way (the views compare one pose). */
  function linkCameras() {
    let syncing = false;
    for (const { view } of views) {
      view.viewer.controls.addEventListener("change", () => {
        if (syncing) return;
        syncing = true;
        for (const { view: other } of views) {
          if (other === view) continue;
          other.viewer.camera.position.copy(view.viewer.camera.position);
          other.viewer.camera.near = view.viewer.camera.near;
          other.viewer.camera.far = view.viewer.camera.far;
          other.viewer.camera.updateProjectionMatrix();
          other.viewer.controls.target.copy(view.viewer.controls.target);
          other.viewer.controls.update();
          other.viewer.requestRender();
        }
        syncing = false;
      });
    }
  }

  function renderLayers() {
    clear(layerBox);
    layerBox.append(h("legend", {}, "Layers"));
    const list = views[0]?.view.layerList() ?? [];
    for (const l of list) {
      const box = h("input", { type: "checkbox", id: `show-${l.id}`, checked: !hidden.has(l.id), "data-testid": `show-${l.id}` });
      box.addEventListener("change", () => {
        if (box.checked) hidden.delete(l.id);
        else hidden.add(l.id);
        applyLayers();
      });
      layerBox.append(h("label", { class: "check" }, box, ` ${l.label}`));
    }
    applyLayers();
  }

  function applyLayers() {
    for (const { view } of views) for (const l of view.layerList()) view.setVisible(l.id, !hidden.has(l.id));
    root.dataset.hidden = [...hidden].sort().join(",");
    show();
  }

  /** Pose every view at the clock's time, then draw them all, and update the transport. */
  function show() {
    if (!clock) return;
    const t = clock.poseTime;
    for (const { view } of views) view.setTime(t);
    for (const { view } of views) view.render();
    const f = clock.frame;
    scrub.value = String(f);
    counter.textContent = clockText(f, clock.frames, clock.fps);
    root.dataset.frame = String(f);
    root.dataset.playing = String(clock.playing);
    playBtn.firstChild!.textContent = clock.playing ? "Pause" : "Play";
    playBtn.setAttribute("aria-pressed", String(clock.playing));
  }

  function loopFrame(now: number) {
    if (!clock || disposed) return;
    clock.tick(now);
    show();
    raf = clock.playing ? requestAnimationFrame(loopFrame) : 0;
  }

  function togglePlay() {
    if (!clock) return;
    clock.toggle(performance.now());
    show();
    if (clock.playing && !raf) raf = requestAnimationFrame(loopFrame);
  }

  function stepFrames(df: number) {
    if (!clock) return;
    if (clock.playing) clock.pause(performance.now());
    clock.step(df);
    show();
  }

  scrub.addEventListener("input", () => {
    if (!clock) return;
    if (clock.playing) clock.pause(performance.now());
    clock.seekFrame(Number(scrub.value));
    show();
  });
  loop.addEventListener("change", () => clock && (clock.loop = loop.checked));
  speed.addEventListener("change", () => clock && (clock.speed = Number(speed.value)));

  app.shortcuts.add({ keys: "k", description: "Play or pause the animation", when: () => !!clock, run: () => togglePlay() });
  app.shortcuts.add({ keys: "j", description: "One frame back", when: () => !!clock, run: () => stepFrames(-1) });
  app.shortcuts.add({ keys: "l", description: "One frame forward", when: () => !!clock, run: () => stepFrames(1) });
  app.shortcuts.add({ keys: "a", description: "Animate the character with the chosen clip", when: () => !animateBtn.disabled, run: () => void start() });

  app.hooks.animationViews = () => views.map(({ mode, view }) => ({ mode, time: view.time, drawn: drawnFraction(view.viewer.canvas) }));

  await loadClips();
  await loadAnimations();
  // A job started before this page was opened (or from another browser) is followed too.
  try {
    const running = (await api.jobs({ session_id: sessionId, kind: "animate", limit: 1 })).items.find((j) => j.state === "queued" || j.state === "running");
    if (running && !disposed) {
      showJob(running);
      void follow(running.id);
    }
  } catch (e) {
    if (!(e instanceof ApiError)) throw e;
  }

  return () => {
    disposed = true;
    loading?.abort();
    disposeViews();
    delete app.hooks.animationViews;
  };
}

/** "about 3 min 20 s": a duration in words, rounded to what an estimate can promise. */
function duration(seconds: number): string {
  const s = Math.max(1, Math.round(seconds));
  if (s < 60) return `${s} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min${s % 60 >= 10 && s < 600 ? ` ${Math.round((s % 60) / 10) * 10} s` : ""}`;
  return `${Math.floor(s / 3600)} h ${Math.round((s % 3600) / 60)} min`;
}

/** What the preview keeps of the bake, for the status line ("" for a full-resolution file). */
function previewText(p: PreviewInfo | null, frames: number): string {
  if (!p) return "";
  const kept = p.frames.length === frames ? "every frame" : `${p.frames.length} of the ${frames} frames (in between, interpolated)`;
  const mesh = p.garment_vertices !== undefined && p.of_garment_vertices !== undefined && p.garment_vertices < p.of_garment_vertices
    ? ` on ${p.garment_vertices.toLocaleString("en")} of the garments' ${p.of_garment_vertices.toLocaleString("en")} vertices` : "";
  return ` Preview: ${kept}${mesh}, garments within ${(1000 * p.tolerance_m).toFixed(1)} mm of the bake; the full resolution comes from \`station export\`.`;
}

/** The share of a WebGL canvas's pixels that differ from its top-left (background) pixel, on a
 * 64 x 64 copy: 0 for a view that drew nothing. */
function drawnFraction(canvas: HTMLCanvasElement): number {
  const n = 64;
  const c = document.createElement("canvas");
  c.width = n;
  c.height = n;
  const g = c.getContext("2d", { willReadFrequently: true });
  if (!g) return 0;
  g.drawImage(canvas, 0, 0, n, n);
  const px = g.getImageData(0, 0, n, n).data;
  let drawn = 0;
  for (let i = 0; i < px.length; i += 4) {
    if (Math.abs(px[i] - px[0]) + Math.abs(px[i + 1] - px[1]) + Math.abs(px[i + 2] - px[2]) > 24) drawn++;
  }
  return drawn / (n * n);
}

/** Why there is nothing to animate: no character yet, one out of date (the station's reason), or its successor being made. */
function noCharacterText(session: Session): (string | HTMLElement)[] {
  const st = session.character_status;
  const v = st?.artifact ? ` v${st.artifact.version}` : "";
  if (st?.state === "stale")
    return [h("strong", {}, `Dressed character${v} of session #${session.id} is out of date. `), `${st.reason ?? "A layer changed since it was made."}`];
  if (st?.state === "building")
    return [h("strong", {}, `Dressed character of session #${session.id} is being made again. `), "It can be animated here once its job is done."];
  if (st?.job && (st.job.state === "queued" || st.job.state === "running"))
    return [h("strong", {}, `The dressed character of session #${session.id} is being made. `), "It can be animated here once its job is done."];
  return [h("strong", {}, `Session #${session.id} has no dressed character yet. `),
    "It is made once every planned garment layer is approved in the review; then it can be animated here."];
}

/** Edge stretch as most of the cloth has it: the median edge, and the worst frame's 99th percentile.
 * (The mean of |l - l0| / l0 is ruled by a few edges of near-zero rest length in a scanned garment,
 * and older animations have only it: then it says so.) */
function strainText(pm: { edge_strain_mean?: number; edge_strain_median?: number; edge_strain_p99_max?: number }): string {
  if (pm.edge_strain_median !== undefined && pm.edge_strain_p99_max !== undefined)
    return `edges stretched: ${percent(pm.edge_strain_median)} for the median edge, at most ${percent(pm.edge_strain_p99_max)} for 99 % of them`;
  return `edge strain: mean ${percent(pm.edge_strain_mean ?? 0)} (a mean of ratios, ruled by the shortest edges)`;
}
