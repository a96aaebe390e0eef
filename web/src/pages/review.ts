/**
 * Segmentation review: the quad remesh of a garment layer's scan with the automatic labels in
 * colour, a brush (mouse, finger or pen, a pen's pressure-sensitive) that paints garment / not garment, undo and
 * redo, the hem curves, submit (the station re-extracts the garment) and approve.
 */

import * as THREE from "three";
import { ApiError, ROUTES, type Artifact, type CorrectionOutcome, type Segmentation, type Session } from "../api";
import { layerName } from "../garments";
import { meshFile } from "../layerview";
import { type App, type Cleanup, navigate } from "../main";
import { adjacency, brushSelect, hem, quadEdges, quadMesh, triangulate, vertexCount, type Adjacency, type QuadMesh } from "../mesh";
import { brushRadius, type Label, LabelEditor } from "../paint";
import { jobProgressText, jobSecondsLeft } from "../progress";
import { button, clear, confirmDialog, errorBox, field, h, missingNotice, toast } from "../ui";
import { indexedMesh, lines, plyMesh, Viewer, WebGLUnavailable } from "../viewer";

const GARMENT_RGB = [0.91, 0.45, 0.1]; // orange
const OTHER_RGB = [0.6, 0.66, 0.74]; // blue-grey (orange/blue: readable with red-green colour blindness)

type Tool = "orbit" | "garment" | "not";

export async function reviewPage(app: App, root: HTMLElement, params: string[]): Promise<Cleanup | void> {
  const api = app.api;
  const sessionId = params[0] ? Number(params[0]) : null;
  const layer = params[1] ? Number(params[1]) : null;
  if (sessionId === null || layer === null) return pickPage(app, root, sessionId);

  root.append(h("h1", { class: "page-title" }, `Segmentation review: session #${sessionId}, layer ${layer}`));
  const caps = app.caps;
  const missing = caps ? caps.missing(ROUTES.segmentation, ROUTES.submitSegmentation, ROUTES.approveSegmentation) : [ROUTES.segmentation, ROUTES.submitSegmentation, ROUTES.approveSegmentation];
  if (missing.length) {
    root.append(missingNotice("Segmentation review", missing), h("p", {}, h("a", { href: `#/session/${sessionId}` }, "Back to the session")));
    root.dataset.missing = missing.join(", ");
    return;
  }

  let seg: Segmentation;
  try {
    seg = await api.segmentation(sessionId, layer);
  } catch (e) {
    if (e instanceof ApiError && e.status === 0) throw e; // the shell retries until the station answers
    root.append(errorBox(e), h("p", {}, h("a", { href: `#/session/${sessionId}` }, "Back to the session")));
    return;
  }

  // --- the model ----------------------------------------------------------------------------------
  let mesh: QuadMesh = quadMesh(seg.vertices, seg.quads);
  if (seg.labels.length !== vertexCount(mesh)) {
    root.append(errorBox(new Error(`the station sent ${seg.labels.length} labels for ${vertexCount(mesh)} vertices`)));
    return;
  }
  let adj: Adjacency = adjacency(vertexCount(mesh), mesh.quads);
  let editor = new LabelEditor(seg.labels);
  let tool: Tool = "garment";
  let size = 0.04; // metres
  let busy = false;

  // --- layout -------------------------------------------------------------------------------------
  const stage = h("div", { class: "viewer review-stage", "data-testid": "review-viewer" });
  const sideInfo = h("div", { class: "review-info", role: "status", "aria-live": "polite", "data-testid": "review-info" });
  const messages = h("div", { "aria-live": "assertive" });
  const toolButtons: Record<Tool, HTMLButtonElement> = {
    garment: button("Paint garment", () => setTool("garment"), { keys: "g", testid: "tool-garment" }),
    not: button("Paint not garment", () => setTool("not"), { keys: "x", testid: "tool-not" }),
    orbit: button("Orbit", () => setTool("orbit"), { keys: "o", testid: "tool-orbit" }),
  };
  const sizeIn = h("input", { type: "range", min: 0.5, max: 30, step: 0.5, value: size * 100, id: "brush-size", "aria-valuetext": `${size * 100} cm`, "data-testid": "brush-size" });
  const sizeOut = h("output", { for: "brush-size" }, `${(size * 100).toFixed(1)} cm`);
  const undoBtn = button("Undo", () => doUndo(), { keys: "Control+z", testid: "undo" });
  const redoBtn = button("Redo", () => doRedo(), { keys: "Control+Shift+z", testid: "redo" });
  const hemBox = h("input", { type: "checkbox", checked: true, "data-testid": "show-hem" });
  const wireBox = h("input", { type: "checkbox", "data-testid": "show-quads" });
  const garmentBox = h("input", { type: "checkbox", "data-testid": "show-garment" });
  const submitBtn = button("Submit corrections", () => void submit(), { cls: "primary", keys: "Control+Enter", testid: "submit" });
  const approveBtn = button("Approve", () => void approve(), { cls: "ok", keys: "Control+Shift+Enter", testid: "approve" });
  const hemList = h("ul", { class: "hem-list", "data-testid": "hem-list" });
  const hemNote = h("p", { class: "small muted", "data-testid": "hem-note" });
  const reopenBtn = button("Reopen for review", () => void reopen(), { testid: "reopen" });
  const readOnly = h("div", { class: "notice readonly-note", role: "note", "data-testid": "read-only" });

  root.append(
    h("div", { class: "review-grid" },
      h("aside", { class: "panel review-tools", "aria-label": "Painting tools" },
        h("p", { class: "small" }, h("a", { href: `#/session/${sessionId}` }, "← Session"), " · ", `${layerName(layer, seg.garment)}`),
        h("div", { class: "toolgroup", role: "group", "aria-label": "Tool" }, toolButtons.garment, toolButtons.not, toolButtons.orbit),
        field("Brush size", h("div", { class: "row" }, sizeIn, sizeOut), "[ and ] change it; a pen's pressure scales it"),
        h("div", { class: "row" }, undoBtn, redoBtn),
        h("fieldset", {}, h("legend", {}, "Show"),
          h("label", { class: "check" }, hemBox, " Hem curves ", h("kbd", { "aria-hidden": "true" }, "H")),
          h("label", { class: "check" }, wireBox, " Quads ", h("kbd", { "aria-hidden": "true" }, "Q")),
          h("label", { class: "check" }, garmentBox, " Extracted garment ", h("kbd", { "aria-hidden": "true" }, "E"))),
        h("div", { class: "legend" }, h("span", { class: "swatch garment" }), " garment ", h("span", { class: "swatch other" }), " not garment ", h("span", { class: "swatch hem" }), " hem"),
        readOnly,
        sideInfo,
        h("h3", {}, "Hem"), hemList, hemNote,
        h("div", { class: "row" }, submitBtn, approveBtn),
        messages,
        h("p", { class: "hint" }, "Left button, pen or one finger: paint. Right-drag (or the pen's barrel button): orbit; wheel or two fingers: zoom and pan; Orbit tool (O): the left button or a finger orbits."),
      ),
      stage,
    ),
  );

  let viewer: Viewer;
  try {
    viewer = new Viewer(stage, { label: `Scan of ${layerName(layer, seg.garment)} with garment labels`, background: 0x20252f, platter: false });
  } catch (e) {
    if (e instanceof WebGLUnavailable) {
      stage.append(h("p", { class: "error-box", role: "alert" }, e.message));
      return;
    }
    throw e;
  }

  // --- drawing ------------------------------------------------------------------------------------
  let colours = new Float32Array(vertexCount(mesh) * 3);
  let surface: THREE.Mesh;
  let wire: THREE.LineSegments | null = null;

  function colourAll() {
    for (let i = 0; i < editor.size; i++) colourOne(i);
  }
  function colourOne(i: number) {
    const c = editor.labels[i] ? GARMENT_RGB : OTHER_RGB;
    colours[3 * i] = c[0];
    colours[3 * i + 1] = c[1];
    colours[3 * i + 2] = c[2];
  }

  function build() {
    colours = new Float32Array(vertexCount(mesh) * 3);
    colourAll();
    surface = indexedMesh(mesh.positions, triangulate(mesh.quads), colours);
    (surface.material as THREE.MeshLambertMaterial).polygonOffset = true;
    (surface.material as THREE.MeshLambertMaterial).polygonOffsetFactor = 1;
    (surface.material as THREE.MeshLambertMaterial).polygonOffsetUnits = 1;
    viewer.set("surface", "scan (quad remesh)", surface);
    wire = lines(mesh.positions, 0x1b1f27, false, quadEdges(mesh.quads));
    viewer.set("quads", "quads", wire, wireBox.checked);
    updateHem();
  }

  function updateColours(changed: number[] | null) {
    if (changed === null) colourAll();
    else for (const i of changed) colourOne(i);
    (surface.geometry.getAttribute("color") as THREE.BufferAttribute).needsUpdate = true;
    viewer.requestRender();
  }

  let hemTimer = 0;
  function updateHemSoon() {
    window.clearTimeout(hemTimer);
    hemTimer = window.setTimeout(updateHem, 120);
  }
  function updateHem() {
    const hm = hem(mesh, editor.labels);
    viewer.set("hem", "hem", lines(hm.segments, 0xffe14d, true), hemBox.checked);
    renderHemList(hemList, hemNote, hm.loops);
    root.dataset.hemLoops = String(hm.loops.length);
    renderInfo();
  }

  function renderInfo() {
    const changed = editor.changedFromBase();
    const g = editor.countGarment();
    clear(sideInfo);
    sideInfo.append(
      h("div", {}, `Version ${seg.version}, `, h("span", { class: `badge ${seg.state}`, "data-testid": "seg-state" }, seg.state)),
      h("div", {}, `${editor.size.toLocaleString()} vertices, ${g.toLocaleString()} garment`),
      h("div", { "data-testid": "changed" }, changed ? `${changed.toLocaleString()} vertices changed, not yet submitted` : "No unsubmitted changes"),
    );
    const approved = seg.state === "approved";
    undoBtn.disabled = !editor.canUndo || busy || approved;
    redoBtn.disabled = !editor.canRedo || busy || approved;
    submitBtn.disabled = !changed || busy || approved;
    approveBtn.disabled = !!changed || busy || approved;
    approveBtn.hidden = approved;
    // An approved version is read-only: painting it would be ignored, so the tools are off and the page says how to change it.
    for (const b of [toolButtons.garment, toolButtons.not]) b.disabled = approved || busy;
    sizeIn.disabled = approved;
    reopenBtn.disabled = busy;
    clear(readOnly);
    readOnly.hidden = !approved;
    if (approved) {
      readOnly.append(h("strong", {}, `Approved: version ${seg.version} is read-only.`), " ",
        app.can("review") ? "To correct it, reopen it for review (no re-scan; approving again moves the session on), or scan the layer again." : "A reviewer or operator can reopen it for review.",
        ...(app.can("review") ? [h("div", { class: "row" }, reopenBtn)] : []));
      if (tool !== "orbit") setTool("orbit");
    }
    root.dataset.version = String(seg.version);
    root.dataset.state = seg.state;
    root.dataset.garmentCount = String(g);
    root.dataset.changed = String(changed);
  }

  function setTool(t: Tool) {
    if (t !== "orbit" && seg.state === "approved") return; // read-only
    tool = t;
    for (const [k, b] of Object.entries(toolButtons)) b.setAttribute("aria-pressed", String(k === t));
    // The left button paints unless orbiting; right always orbits, middle zooms.
    viewer.controls.mouseButtons = { LEFT: t === "orbit" ? THREE.MOUSE.ROTATE : (-1 as unknown as THREE.MOUSE), MIDDLE: THREE.MOUSE.DOLLY, RIGHT: THREE.MOUSE.ROTATE };
    viewer.controls.touches = { ONE: t === "orbit" ? THREE.TOUCH.ROTATE : (-1 as unknown as THREE.TOUCH), TWO: THREE.TOUCH.DOLLY_PAN };
    stage.dataset.tool = t;
    cursor.visible = t !== "orbit";
    viewer.requestRender();
  }

  function setSize(cm: number) {
    size = Math.min(30, Math.max(0.5, cm)) / 100;
    sizeIn.value = String(size * 100);
    sizeIn.setAttribute("aria-valuetext", `${(size * 100).toFixed(1)} cm`);
    sizeOut.textContent = `${(size * 100).toFixed(1)} cm`;
    cursor.scale.setScalar(size);
  }
  sizeIn.addEventListener("input", () => setSize(Number(sizeIn.value)));

  // The brush outline, a ring on the surface under the pointer.
  const cursor = new THREE.Mesh(new THREE.RingGeometry(0.92, 1, 48), new THREE.MeshBasicMaterial({ color: 0xffffff, side: THREE.DoubleSide, depthTest: false, transparent: true, opacity: 0.9 }));
  cursor.renderOrder = 20;
  cursor.visible = false;
  viewer.scene.add(cursor);

  build();
  setTool(seg.state === "approved" ? "orbit" : "garment");
  setSize(4);
  viewer.frame();

  // --- painting -------------------------------------------------------------------------------------
  let strokeValue: Label | null = null;
  let queued: PointerEvent[] = [];
  let frameReq = 0;

  function hitAt(e: PointerEvent) {
    const hit = viewer.pick(e.clientX, e.clientY, surface);
    if (!hit || !hit.face) return null;
    return hit;
  }

  function moveCursor(e: PointerEvent, hit: THREE.Intersection | null) {
    if (!hit || tool === "orbit") {
      if (cursor.visible && !hit) {
        cursor.visible = false;
        viewer.requestRender();
      }
      return;
    }
    const n = hit.face!.normal.clone();
    cursor.position.copy(hit.point).addScaledVector(n, 0.002);
    cursor.lookAt(hit.point.clone().add(n));
    cursor.scale.setScalar(brushRadius(size, e.pointerType, e.pressure || 0.5));
    cursor.visible = true;
    viewer.requestRender();
  }

  function paintAt(e: PointerEvent) {
    const hit = hitAt(e);
    moveCursor(e, hit);
    if (!hit || strokeValue === null) return;
    const f = hit.face!;
    const r = brushRadius(size, e.pointerType, e.pressure);
    const picked = brushSelect(mesh.positions, adj, [f.a, f.b, f.c], [hit.point.x, hit.point.y, hit.point.z], r);
    const changed = editor.paint(picked);
    if (changed.length) {
      updateColours(changed);
      updateHemSoon();
    }
  }

  function flush() {
    frameReq = 0;
    const evs = queued;
    queued = [];
    // At most four samples per frame along the stroke: enough for a smooth line, cheap to raycast.
    const stride = Math.max(1, Math.ceil(evs.length / 4));
    for (let i = evs.length - 1; i >= 0; i -= stride) paintAt(evs[i]);
  }

  const canvas = viewer.canvas;
  // Fingers on the view: one paints, a second makes the gesture a pinch or a two-finger pan (the
  // orbit controls' zoom and pan), and the stroke the first finger began is taken back.
  const fingers = new Set<number>();
  const liftFinger = (e: PointerEvent) => {
    if (e.pointerType === "touch") fingers.delete(e.pointerId);
  };
  function cancelStroke() {
    if (frameReq) cancelAnimationFrame(frameReq);
    frameReq = 0;
    queued = [];
    strokeValue = null;
    const c = editor.cancel();
    if (c.length) updateColours(c);
    updateHem();
  }
  canvas.addEventListener("pointerdown", (e) => {
    if (e.pointerType === "touch") fingers.add(e.pointerId);
    if (fingers.size > 1) {
      if (strokeValue !== null) cancelStroke();
      return;
    }
    if (busy || tool === "orbit" || e.button !== 0 || seg.state === "approved") return;
    e.preventDefault();
    canvas.setPointerCapture(e.pointerId);
    strokeValue = tool === "garment" ? 1 : 0;
    editor.begin(strokeValue);
    paintAt(e);
  });
  canvas.addEventListener("pointermove", (e) => {
    if (strokeValue === null) {
      if (e.pointerType !== "touch" && !frameReq) moveCursor(e, hitAt(e));
      return;
    }
    const evs = typeof e.getCoalescedEvents === "function" ? e.getCoalescedEvents() : [e];
    queued.push(...(evs.length ? evs : [e]));
    if (!frameReq) frameReq = requestAnimationFrame(flush);
  });
  const endStroke = (e: PointerEvent) => {
    if (strokeValue === null) return;
    if (frameReq) {
      cancelAnimationFrame(frameReq);
      flush();
    }
    strokeValue = null;
    editor.end();
    if (canvas.hasPointerCapture(e.pointerId)) canvas.releasePointerCapture(e.pointerId);
    updateHem();
  };
  canvas.addEventListener("pointerup", (e) => {
    liftFinger(e);
    endStroke(e);
  });
  canvas.addEventListener("pointercancel", (e) => {
    liftFinger(e);
    endStroke(e);
  });
  canvas.addEventListener("pointerleave", () => {
    if (strokeValue === null && cursor.visible) {
      cursor.visible = false;
      viewer.requestRender();
    }
  });
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());

  function doUndo() {
    const c = editor.undo();
    if (c.length) updateColours(c);
    updateHem();
  }
  function doRedo() {
    const c = editor.redo();
    if (c.length) updateColours(c);
    updateHem();
  }

  hemBox.addEventListener("change", () => viewer.setVisible("hem", hemBox.checked));
  wireBox.addEventListener("change", () => viewer.setVisible("quads", wireBox.checked));
  garmentBox.addEventListener("change", () => void showGarment());

  // --- the extracted garment ---------------------------------------------------------------------------
  let garmentArtifact: Artifact | null = null;
  async function loadGarment(): Promise<Artifact | null> {
    const id = seg.garment_artifact_id;
    if (!id) return null;
    if (garmentArtifact?.id === id) return garmentArtifact;
    try {
      garmentArtifact = await api.artifact(id);
    } catch (e) {
      messages.append(errorBox(e, { onDismiss: () => undefined }));
      return null;
    }
    return garmentArtifact;
  }
  async function showGarment() {
    if (!garmentBox.checked) {
      viewer.remove("garment");
      return;
    }
    const a = await loadGarment();
    if (!a) {
      messages.append(h("p", { class: "notice" }, "No extracted garment for this version yet."));
      garmentBox.checked = false;
      return;
    }
    const file = meshFile(a);
    if (!file) return;
    const m = plyMesh(await api.file(a.id, file), { color: 0xe8731a, opacity: 0.8 });
    viewer.set("garment", `extracted garment v${a.version}`, m, true);
    root.dataset.garmentArtifact = `${a.id}:${a.version}:${a.content_hash}`;
  }

  // --- submit and approve ------------------------------------------------------------------------------
  async function submit() {
    if (busy || !editor.dirty) return;
    busy = true;
    renderInfo();
    clear(messages);
    const status = h("p", { role: "status", class: "busy", "data-testid": "submit-status" }, "Sending the corrections…");
    const bar = h("progress", { max: 1, value: 0, "aria-label": "Re-extraction progress" });
    const eta = h("p", { class: "small", "data-testid": "submit-eta" });
    messages.append(status, bar, eta);
    const before = { version: seg.version, garment: seg.garment_artifact_id ?? null, count: seg.labels.reduce((a, x) => a + (x ? 1 : 0), 0), painted: editor.countGarment() };
    try {
      const r = await api.submitSegmentation(sessionId!, layer!, { base_version: seg.version, labels: Array.from(editor.labels) });
      status.textContent = `Re-extracting the garment (job ${r.job.id})…`;
      const j = await api.waitJob(r.job.id, {
        onProgress: (x) => {
          bar.value = x.progress;
          eta.textContent = x.state === "running" ? `${jobProgressText(x.progress, jobSecondsLeft(x, Date.now(), Date.now()))}${x.message ? `: ${x.message}` : ""}` : x.state === "queued" ? "Waiting for a worker…" : "";
        },
      });
      if (j.state !== "succeeded") throw new Error(`the re-extraction job ${j.id} ${j.state}: ${j.error ?? "no reason given"}`);
      await reload();
      clear(messages);
      const next = seg.garment_artifact_id ?? null;
      messages.append(h("div", { class: "ok-box", role: "status", "data-testid": "submit-result" },
        h("p", {}, `Re-extracted: version ${before.version} → ${seg.version}; garment vertices ${before.count.toLocaleString()} in version ${before.version}, ${before.painted.toLocaleString()} as painted, ${editor.countGarment().toLocaleString()} in version ${seg.version}`,
          next !== before.garment ? `; new garment artifact ${next}` : "", "."),
        seg.correction ? outcomeView(seg.correction) : h("p", { class: "small" }, "The station did not say what it kept of the painting (an older station): compare the colours with your strokes.")));
      garmentBox.checked = true;
      await showGarment();
      toast("Garment re-extracted", "ok");
    } catch (e) {
      clear(messages);
      messages.append(errorBox(e, { context: "job", onDismiss: () => undefined }));
    } finally {
      busy = false;
      renderInfo();
    }
  }

  async function reload() {
    seg = await api.segmentation(sessionId!, layer!);
    const m = quadMesh(seg.vertices, seg.quads);
    if (m.positions.length !== mesh.positions.length || m.quads.length !== mesh.quads.length) {
      mesh = m;
      adj = adjacency(vertexCount(mesh), mesh.quads);
      editor = new LabelEditor(seg.labels);
      build();
    } else {
      editor.reset(seg.labels);
      updateColours(null);
      updateHem();
    }
    garmentArtifact = null;
    renderInfo();
  }

  async function reopen() {
    if (busy || seg.state !== "approved") return;
    const ok = await confirmDialog(`Reopen layer ${layer} for review?`,
      `Version ${seg.version} goes back to review: you can paint and submit corrections, then approve again. Nothing is deleted. ` +
      "Layers above keep their approval if you approve this same version again; approving another version sends them back to review.",
      { confirm: "Reopen for review" });
    if (!ok) return;
    busy = true;
    renderInfo();
    try {
      const r = await api.reopenSegmentation(sessionId!, layer!, seg.version, "reopened from the review page");
      await reload();
      setTool("garment");
      clear(messages);
      messages.append(h("p", { class: "ok-box", role: "status", "data-testid": "reopen-result" }, `Version ${r.version} is in review again.`,
        r.layers_above.length ? ` Layer(s) ${r.layers_above.join(", ")} above were extracted on it: approving another version sends them back to review.` : "",
        r.character_kept ? " The dressed character made from it stays until every layer is approved again." : ""));
    } catch (e) {
      messages.append(errorBox(e, { onDismiss: () => undefined }));
    } finally {
      busy = false;
      renderInfo();
    }
  }

  async function approve() {
    if (busy || editor.dirty) return;
    busy = true;
    renderInfo();
    try {
      await api.approveSegmentation(sessionId!, layer!, seg.version);
      await reload();
      toast(`Layer ${layer} approved`, "ok");
      messages.append(h("p", { class: "ok-box", role: "status", "data-testid": "approve-result" }, `Version ${seg.version} approved; the session moves on.`));
    } catch (e) {
      messages.append(errorBox(e, { onDismiss: () => undefined }));
    } finally {
      busy = false;
      renderInfo();
    }
  }

  // --- shortcuts and hooks -------------------------------------------------------------------------------
  app.shortcuts.add({ keys: "g", description: "Brush: paint garment", run: () => setTool("garment") });
  app.shortcuts.add({ keys: "x", description: "Brush: paint not garment", run: () => setTool("not") });
  app.shortcuts.add({ keys: "o", description: "Orbit with the left button", run: () => setTool("orbit") });
  app.shortcuts.add({ keys: "[", description: "Smaller brush", run: () => setSize(size * 100 / 1.25) });
  app.shortcuts.add({ keys: "]", description: "Larger brush", run: () => setSize(size * 100 * 1.25) });
  app.shortcuts.add({ keys: "Control+z", description: "Undo the last stroke", run: doUndo });
  app.shortcuts.add({ keys: "Control+Shift+z,Control+y", description: "Redo", run: doRedo });
  app.shortcuts.add({ keys: "h", description: "Show or hide the hem curves", run: () => { hemBox.checked = !hemBox.checked; viewer.setVisible("hem", hemBox.checked); } });
  app.shortcuts.add({ keys: "q", description: "Show or hide the quads", run: () => { wireBox.checked = !wireBox.checked; viewer.setVisible("quads", wireBox.checked); } });
  app.shortcuts.add({ keys: "e", description: "Show or hide the extracted garment", run: () => { garmentBox.checked = !garmentBox.checked; void showGarment(); } });
  app.shortcuts.add({ keys: "Control+Enter", description: "Submit the corrections (re-extract)", run: () => void submit() });
  app.shortcuts.add({ keys: "Control+Shift+Enter", description: "Approve this version", run: () => void approve() });

  /** For tests: the screen point (client px) of a visible vertex near the middle of the region labelled `label`. */
  app.hooks.reviewTarget = (label: number) => {
    const P = mesh.positions;
    const idx: number[] = [];
    for (let i = 0; i < editor.size; i++) if (editor.labels[i] === label) idx.push(i);
    if (!idx.length) return null;
    const c = new THREE.Vector3();
    for (const i of idx) c.add(new THREE.Vector3(P[3 * i], P[3 * i + 1], P[3 * i + 2]));
    c.divideScalar(idx.length);
    const rect = canvas.getBoundingClientRect();
    const byDist = idx.map((i) => [i, (P[3 * i] - c.x) ** 2 + (P[3 * i + 1] - c.y) ** 2 + (P[3 * i + 2] - c.z) ** 2] as const).sort((a, b) => a[1] - b[1]);
    for (const [i] of byDist.slice(0, 400)) {
      const v = new THREE.Vector3(P[3 * i], P[3 * i + 1], P[3 * i + 2]).project(viewer.camera);
      const x = rect.left + ((v.x + 1) / 2) * rect.width, y = rect.top + ((1 - v.y) / 2) * rect.height;
      const hit = viewer.pick(x, y, surface);
      if (hit?.face && [hit.face.a, hit.face.b, hit.face.c].every((k) => editor.labels[k] === label)) return { x, y, vertex: i };
    }
    return null;
  };
  /** For tests: like reviewTarget, but a vertex at least `apart` metres from every vertex of the other label (a spot well away from the hem). */
  app.hooks.reviewTargetApart = (label: number, apart: number) => {
    const P = mesh.positions;
    const mine: number[] = [], other: number[] = [];
    for (let i = 0; i < editor.size; i++) (editor.labels[i] === label ? mine : other).push(i);
    viewer.camera.updateMatrixWorld(); // the camera as the next frame draws it, also before the first frame
    const far = (i: number) => other.every((j) => (P[3 * i] - P[3 * j]) ** 2 + (P[3 * i + 1] - P[3 * j + 1]) ** 2 + (P[3 * i + 2] - P[3 * j + 2]) ** 2 > apart * apart);
    const rect = canvas.getBoundingClientRect();
    for (const i of mine) {
      const v = new THREE.Vector3(P[3 * i], P[3 * i + 1], P[3 * i + 2]).project(viewer.camera);
      const x = rect.left + ((v.x + 1) / 2) * rect.width, y = rect.top + ((1 - v.y) / 2) * rect.height;
      if (x < rect.left + 30 || x > rect.right - 30 || y < rect.top + 30 || y > rect.bottom - 30) continue;
      const hit = viewer.pick(x, y, surface);
      if (hit?.face && [hit.face.a, hit.face.b, hit.face.c].every((k) => editor.labels[k] === label) && far(i)) return { x, y, vertex: i };
    }
    return null;
  };
  app.hooks.reviewLabels = () => Array.from(editor.labels);
  /** For tests: how far the camera stands from what it orbits (metres): a pinch changes it. */
  app.hooks.reviewCameraDistance = () => viewer.camera.position.distanceTo(viewer.controls.target);
  app.hooks.benchOrbit = (s?: number) => viewer.benchOrbit(s);

  // Leaving by a link, the nav, a shortcut or closing the tab: the shell asks first while there is unsubmitted paint.
  app.leaveGuard = () => {
    const n = editor.changedFromBase();
    return n ? `${n.toLocaleString()} painted vertices of layer ${layer} are not submitted: leaving discards them. Submit them first (Ctrl+Enter) to keep them.` : null;
  };
  renderInfo();
  if (seg.garment_artifact_id) root.dataset.garmentArtifact = String(seg.garment_artifact_id);

  return () => {
    window.clearTimeout(hemTimer);
    delete app.hooks.reviewTarget;
    delete app.hooks.reviewLabels;
    delete app.hooks.reviewCameraDistance;
    delete app.hooks.reviewTargetApart;
    delete app.hooks.benchOrbit;
    viewer.dispose();
  };
}

/** Hems shorter than this are specks of paint, not openings: counted, not listed. */
const MIN_HEM_M = 0.02;

/**
 * The hem loops as a reviewer reads them: the openings longest first with their length; specks
 * (under 2 cm) counted in one line; "open" explained once (a loop that runs into a hole of the
 * scan, under an arm or at the crotch, where there is no surface to close it on).
 */
function renderHemList(list: HTMLElement, note: HTMLElement, loops: { length: number; closed: boolean }[]) {
  clear(list);
  clear(note);
  if (!loops.length) {
    list.append(h("li", { class: "muted" }, "No hem: every vertex has one label."));
    return;
  }
  const real = loops.filter((l) => l.length >= MIN_HEM_M).sort((a, b) => b.length - a.length);
  const specks = loops.length - real.length;
  real.slice(0, 8).forEach((l, i) => list.append(h("li", { "data-closed": String(l.closed) }, `${i + 1}: ${(l.length * 100).toFixed(0)} cm`)));
  if (real.length > 8) list.append(h("li", { class: "muted" }, `and ${real.length - 8} shorter ones`));
  if (specks) list.append(h("li", { class: "muted", "data-testid": "hem-specks" }, `${specks} speck${specks > 1 ? "s" : ""} under ${MIN_HEM_M * 100} cm round (a few stray vertices): paint them away`));
  const open = real.slice(0, 8).map((l, i) => (l.closed ? 0 : i + 1)).filter(Boolean);
  if (open.length) note.append(`${open.length === 1 ? "Hem" : "Hems"} ${open.join(", ")} end${open.length === 1 ? "s" : ""} at holes of the scan (under the arms, at the crotch: no surface there to close on); nothing to paint.`);
}

/** What the re-extraction kept of the painting, and why not the rest (the station's correction outcome). */
function outcomeView(o: CorrectionOutcome): HTMLElement {
  const part = (n: number, kept: number, what: string) => (n ? `${kept.toLocaleString()} of ${n.toLocaleString()} vertices painted ${what} kept` : null);
  const said = [part(o.added, o.added_kept, "garment"), part(o.removed, o.removed_kept, "not garment")].filter(Boolean).join("; ");
  const box = h("div", { class: "outcome", "data-testid": "correction-outcome" }, h("p", {}, said ? `${said}.` : "Nothing painted differed from the version painted on."));
  if (o.reverted.length) {
    const ul = h("ul", { class: "small" });
    for (const r of o.reverted) ul.append(h("li", { "data-kind": r.kind }, `${r.vertices - r.kept} of ${r.vertices} painted ${r.kind === "addition" ? "garment" : "not garment"} not kept: ${r.reason}.`));
    box.append(h("p", { class: "small" }, "Not kept, and why:"), ul);
  }
  if (o.changed_unpainted) box.append(h("p", { class: "small muted" }, `${o.changed_unpainted.toLocaleString()} unpainted vertices beside the strokes changed as the hem was smoothed.`));
  return box;
}

/** Without a session and layer: choose them. */
async function pickPage(app: App, root: HTMLElement, sessionId: number | null): Promise<void> {
  root.append(h("h1", { class: "page-title" }, "Segmentation review"));
  const caps = app.caps;
  const missing = caps ? caps.missing(ROUTES.segmentation, ROUTES.submitSegmentation, ROUTES.approveSegmentation) : [];
  if (missing.length) root.append(missingNotice("Segmentation review", missing));
  const box = h("div", { class: "panel" });
  root.append(box);
  let sessions: Session[];
  try {
    sessions = (await app.api.sessions({ limit: 50 })).items;
  } catch (e) {
    box.append(errorBox(e));
    return;
  }
  if (!sessions.length) {
    box.append(h("p", {}, "No sessions yet."));
    return;
  }
  const sel = h("select", { id: "review-session" }, ...sessions.map((s) => h("option", { value: s.id, selected: s.id === sessionId }, `#${s.id} ${s.name}`)));
  const layers = h("ul", { class: "review-layers" });
  async function show() {
    clear(layers);
    try {
      const s = await app.api.session(Number(sel.value));
      const garmentLayers = (s.layers ?? []).filter((l) => l.layer >= 1);
      if (!garmentLayers.length) layers.append(h("li", { class: "muted" }, "No garment layer scanned in this session yet."));
      for (const l of garmentLayers) layers.append(h("li", {}, h("a", { href: `#/review/${s.id}/${l.layer}` }, `${layerName(l.layer, l.garment)}`), ` ${l.state}`));
    } catch (e) {
      layers.append(h("li", {}, errorBox(e)));
    }
  }
  sel.addEventListener("change", () => {
    void show();
    if (Number(sel.value) !== sessionId) navigate(`/review/${sel.value}`);
  });
  box.append(field("Session", sel), h("h2", {}, "Garment layers"), layers);
  await show();
}
