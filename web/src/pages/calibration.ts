/**
 * The turntable-axis calibration, step by step: place the ChArUco board, run, see the recovered
 * axis (direction, platter centre, residual, age) in numbers and in 3D, and the earlier ones.
 */

import * as THREE from "three";
import { type Calibration, type Job } from "../api";
import { type App, type Cleanup } from "../main";
import { jobProgressText, jobSecondsLeft } from "../progress";
import { button, clear, errorBox, fmtAge, fmtTime, h } from "../ui";
import { lines, Viewer, WebGLUnavailable } from "../viewer";

export async function calibrationPage(app: App, root: HTMLElement): Promise<Cleanup> {
  const api = app.api;
  let disposed = false;
  let running: Job | null = null;

  const step2 = h("div", { "data-testid": "calibration-run" });
  const result = h("div", { "data-testid": "calibration-result" });
  const history = h("div");
  const stage = h("div", { class: "viewer small-viewer" });
  const runBtn = button("Run the calibration", () => void run(), { cls: "primary big", keys: "r", testid: "run-calibration" });
  const abortBtn = button("Abort", () => void api.abort().catch(() => undefined), { cls: "danger", keys: "Escape" });
  abortBtn.hidden = true;
  const bar = h("progress", { max: 1, value: 0, "aria-label": "Calibration progress", hidden: true });
  const log = h("ol", { class: "calib-log", "aria-label": "Calibration steps", "aria-live": "polite" });
  const messages = h("div", { "aria-live": "assertive" });
  // The angles the station really takes (GET /devices), not a number typed here.
  const plan = h("span", {}, "The station turns it through a range of angles and detects it at each.");
  void api.devices().then((d) => {
    const a = d.calibration_angles_deg ?? [];
    if (a.length < 2) return;
    const steps = a.slice(1).map((x, i) => x - a[i]);
    const even = steps.every((x) => Math.abs(x - steps[0]) < 1e-6);
    const deg = (x: number) => `${x > 0 ? "+" : x < 0 ? "−" : ""}${Math.abs(x).toFixed(Number.isInteger(x) ? 0 : 1)}°`;
    plan.textContent = `The station turns it from ${deg(a[0])} to ${deg(a[a.length - 1])}${even ? ` in ${Math.abs(steps[0])}° steps` : ""} (${a.length} views).`;
  }, () => undefined);

  root.append(
    h("h1", { class: "page-title" }, "Turntable-axis calibration"),
    h("ol", { class: "steps" },
      h("li", { class: "panel" }, h("h2", {}, "1. Place the board"),
        h("p", {}, "Print a ChArUco board of 5 × 4 squares of 10 cm with 7.5 cm markers from OpenCV's DICT_4X4_50 on a rigid sheet."),
        h("p", { "data-testid": "calibration-plan" }, "Stand it upright on the platter, facing the camera, near the platter's edge; nobody on the platter. ", plan),
        h("p", { class: "muted small" }, "On a virtual booth the station renders the board itself.")),
      h("li", { class: "panel" }, h("h2", {}, "2. Run"), h("div", { class: "row" }, runBtn, abortBtn), bar, step2, log, messages),
      h("li", { class: "panel" }, h("h2", {}, "3. The recovered axis"), h("div", { class: "calib-result" }, result, stage))),
    h("section", { class: "panel", "aria-labelledby": "calib-history-h" }, h("h2", { id: "calib-history-h" }, "Earlier calibrations"), history),
  );

  let viewer: Viewer | null = null;
  try {
    viewer = new Viewer(stage, { label: "The recovered turntable axis relative to the camera", platter: false });
  } catch (e) {
    if (!(e instanceof WebGLUnavailable)) throw e;
    stage.append(h("p", { class: "notice" }, e.message));
  }

  function showAxis(c: Calibration) {
    if (!viewer) return;
    const d = new THREE.Vector3(...(c.doc.direction as [number, number, number])).normalize();
    const p = new THREE.Vector3(...(c.doc.centre_m as [number, number, number]));
    // The camera frame (+X right, +Y down, +Z forward, as OpenCV) shown with +Y up: flip Y.
    const flip = (v: THREE.Vector3) => new THREE.Vector3(v.x, -v.y, v.z);
    const a = flip(p.clone().addScaledVector(d, -0.1)), b = flip(p.clone().addScaledVector(d, 1.9));
    viewer.set("axis", "axis", lines(new Float32Array([a.x, a.y, a.z, b.x, b.y, b.z]), 0xffe14d));
    const ring = new THREE.Mesh(new THREE.TorusGeometry(0.45, 0.005, 8, 64), new THREE.MeshBasicMaterial({ color: 0x7fd1b9 }));
    ring.position.copy(flip(p));
    ring.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, 1), flip(d));
    viewer.set("platter", "platter", ring);
    const s = 0.12; // the camera, a small pyramid at the origin looking along +Z
    const cam = [0, 0, 0, -s, s * 0.7, s * 2, 0, 0, 0, s, s * 0.7, s * 2, 0, 0, 0, -s, -s * 0.7, s * 2, 0, 0, 0, s, -s * 0.7, s * 2,
      -s, s * 0.7, s * 2, s, s * 0.7, s * 2, s, s * 0.7, s * 2, s, -s * 0.7, s * 2, s, -s * 0.7, s * 2, -s, -s * 0.7, s * 2, -s, -s * 0.7, s * 2, -s, s * 0.7, s * 2];
    viewer.set("camera", "camera", lines(new Float32Array(cam), 0xffffff));
    viewer.camera.position.set(2.2, 1.2, -0.8);
    viewer.frame();
  }

  function renderResult(c: Calibration | null) {
    clear(result);
    if (!c) {
      result.append(h("p", { class: "notice" }, "No active calibration: captures use the pose the camera reports. Run one (step 2)."));
      return;
    }
    const d = c.doc.direction, p = c.doc.centre_m;
    const n = Math.hypot(d[0], d[1], d[2]) || 1;
    const tilt = (Math.acos(Math.min(1, Math.abs(d[1]) / n)) * 180) / Math.PI;
    result.append(
      h("dl", { class: "kv" },
        h("dt", {}, "Axis direction (camera frame)"), h("dd", { "data-testid": "axis-direction" }, `(${d.map((x) => (x / n).toFixed(4)).join(", ")})`),
        h("dt", {}, "Angle to the camera's vertical"), h("dd", {}, `${tilt.toFixed(2)}°`),
        h("dt", {}, "Platter centre (camera frame)"), h("dd", {}, `(${p.map((x) => (x * 1000).toFixed(1)).join(", ")}) mm`),
        h("dt", {}, "Residual"), h("dd", { "data-testid": "axis-residual" }, `${c.residual_mm.toFixed(2)} mm`),
        h("dt", {}, "Views"), h("dd", {}, String(c.views)),
        h("dt", {}, "Made"), h("dd", {}, `${fmtTime(c.created_at)} (${fmtAge(c.created_at)}), ${c.source} by ${c.created_by || "?"}`)),
    );
    if (c.residual_mm > 2) result.append(h("p", { class: "fault" }, "The residual is high: check the board is flat and fully visible, then run again."));
    showAxis(c);
  }

  async function refresh() {
    try {
      const page = await api.calibrations({ limit: 20 });
      const active = page.items.find((c) => c.active) ?? null;
      renderResult(active);
      clear(history);
      if (!page.items.length) history.append(h("p", { class: "muted" }, "None yet."));
      else {
        const t = h("table", {}, h("thead", {}, h("tr", {}, ...["#", "Made", "Source", "Residual", "Views", "Active"].map((x) => h("th", { scope: "col" }, x)))));
        const tb = h("tbody");
        for (const c of page.items) tb.append(h("tr", {}, h("td", {}, String(c.id)), h("td", {}, fmtTime(c.created_at)), h("td", {}, c.source), h("td", {}, `${c.residual_mm.toFixed(2)} mm`), h("td", {}, String(c.views)), h("td", {}, c.active ? "yes" : "")));
        t.append(tb);
        history.append(t);
      }
      root.dataset.calibrations = String(page.items.length);
    } catch (e) {
      clear(result);
      result.append(errorBox(e));
    }
  }

  async function run() {
    if (running) return;
    clear(messages);
    clear(log);
    try {
      const r = await api.runCalibration();
      running = r.job;
    } catch (e) {
      messages.append(errorBox(e, { actions: { abort: () => void api.abort() } }));
      return;
    }
    runBtn.disabled = true;
    abortBtn.hidden = false;
    bar.hidden = false;
    root.dataset.state = "running";
    step2.textContent = `Turning the board (job ${running.id})…`;
    let last = "";
    try {
      const j = await api.waitJob(running.id, {
        intervalMs: 400,
        onProgress: (x) => {
          bar.value = x.progress;
          if (x.state === "running") step2.textContent = `Turning the board (job ${x.id}): ${jobProgressText(x.progress, jobSecondsLeft(x, Date.now(), Date.now()))}`;
          if (x.message && x.message !== last) {
            last = x.message;
            log.append(h("li", {}, x.message));
          }
        },
      });
      if (disposed) return;
      if (j.state === "succeeded") {
        step2.textContent = j.message ?? "Done.";
        root.dataset.state = "succeeded";
      } else {
        step2.textContent = "";
        root.dataset.state = "failed";
        messages.append(errorBox(new Error(j.error ?? `the calibration ${j.state}`), { context: "request" }));
      }
    } catch (e) {
      messages.append(errorBox(e));
    } finally {
      running = null;
      runBtn.disabled = false;
      abortBtn.hidden = true;
      bar.hidden = true;
      await refresh();
    }
  }

  app.shortcuts.add({ keys: "r", description: "Run the calibration", when: () => !running && !runBtn.disabled, run: () => void run() }); // disabled: the role may not
  app.shortcuts.add({ keys: "Escape", description: "Abort the running calibration", when: () => !!running, run: () => void api.abort().catch(() => undefined) });
  const off = app.on((e) => {
    if (e.type === "calibration.created") void refresh();
  });
  await refresh();
  return () => {
    disposed = true;
    off();
    viewer?.dispose();
  };
}
