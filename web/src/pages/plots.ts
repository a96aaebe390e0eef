/**
 * Plots where people would rather look than read numbers: the fit residual as a colour map on
 * the body, each layer's clearance (distance to the layer below) as a colour map, and the fusion
 * drift over the rotation of each layer's scan.
 */

import { ROUTES, type Api, type LayerSummary, type ScalarMesh } from "../api";
import { colours, gradientCss, type MapName, percentile, robustRange } from "../colormap";
import { layerName } from "../garments";
import type { App, Cleanup } from "../main";
import { PLYLoader } from "three/examples/jsm/loaders/PLYLoader.js";
import { MeshDistance } from "../distance";
import { meshFile } from "../layerview";
import { flatten } from "../mesh";
import { summaryLines } from "../figures";
import { clear, errorBox, field, h, missingNotice, svg } from "../ui";
import { sessionPicker } from "./sessionpicker";
import { indexedMesh, Viewer } from "../viewer";

export async function plotsPage(app: App, root: HTMLElement, params: string[]): Promise<Cleanup> {
  const api = app.api;
  const viewers: Viewer[] = [];
  root.append(h("h1", { class: "page-title" }, "Plots"));
  const picked = await sessionPicker(app, root, "plots", params, "plots-session", "No sessions yet.");
  if (picked === null) return () => undefined;
  const sessionId: number = picked;
  const session = await api.session(sessionId);
  const layers = session.layers ?? [];

  const residual = h("section", { class: "panel plot", "aria-labelledby": "residual-h", "data-testid": "plot-residual" }, h("h2", { id: "residual-h" }, "Fit residual on the body"));
  const clearance = h("section", { class: "panel plot", "aria-labelledby": "clearance-h", "data-testid": "plot-clearance" }, h("h2", { id: "clearance-h" }, "Clearance of each layer to the one below"));
  const drift = h("section", { class: "panel plot wide", "aria-labelledby": "drift-h", "data-testid": "plot-drift" }, h("h2", { id: "drift-h" }, "Fusion drift over the rotation"));
  root.append(h("div", { class: "plots-grid" }, residual, clearance, drift));

  const caps = app.caps;
  const need = (r: string) => (caps ? caps.missing(r) : [r]);

  // The three plots load side by side (the residual computed here can take seconds).
  const residualPlot = async () => {
    // Fit residual (layer 0): the station's map, else computed here from the fitted body and the scan.
    const naked = layers.find((l) => l.layer === 0);
    if (need(ROUTES.fitResidual).length) {
      if (naked?.artifacts?.body && naked.artifacts.scan) {
        try {
          const data = await residualInBrowser(api, naked);
          // A fixed scale in millimetres reads the same on every subject; larger values are clamped.
          viewers.push(scalarView(residual, data, "sequential", "Fit residual: distance from each fitted body vertex to the scan", [0, 10]));
          residual.append(h("p", { class: "small muted", "data-testid": "residual-source" },
            "Computed in this browser from the fitted body (", h("code", {}, String(data.bodyFile)), ") and the scan (", h("code", {}, String(data.scanFile)),
            "): the distance from each body vertex to the nearest point of the scan (large where the scan has no surface, e.g. hands outside the capture cylinder). The station's own map (", h("code", {}, `GET /api/v1${ROUTES.fitResidual.split(" ")[1]}`), ") is not offered yet."));
          residual.dataset.source = "browser";
        } catch (e) {
          residual.append(errorBox(e));
        }
      } else residual.append(missingNotice("The fit residual map", need(ROUTES.fitResidual)), h("p", { class: "muted small" }, "Without it, the map is computed here once layer 0 is fitted."));
    } else if (!layers.some((l) => l.layer === 0 && l.state === "ready")) residual.append(h("p", { class: "muted" }, "Scan and fit layer 0 (naked) first."));
    else {
      try {
        const data = await api.fitResidual(sessionId);
        viewers.push(scalarView(residual, data, "sequential", "Fit residual: distance from the scan to the fitted body"));
        residual.dataset.source = "station";
      } catch (e) {
        residual.append(errorBox(e));
      }
    }

  };

  const clearancePlot = async () => {
    // Clearance (layers >= 1).
    const garmentLayers = layers.filter((l) => l.layer >= 1);
    if (need(ROUTES.clearance).length) clearance.append(missingNotice("The clearance map", need(ROUTES.clearance)));
    else if (!garmentLayers.length) clearance.append(h("p", { class: "muted" }, "No garment layer yet."));
    else {
      const layerSel = h("select", { id: "clearance-layer" }, ...garmentLayers.map((l) => h("option", { value: l.layer }, layerName(l.layer, l.garment))));
      const holder = h("div");
      clearance.append(field("Layer", layerSel), holder);
      const show = async () => {
        clear(holder);
        viewers.splice(0).forEach((v) => v.dispose());
        try {
          const data = await api.clearance(sessionId, Number(layerSel.value));
          viewers.push(scalarView(holder, data, "diverging", "Clearance: distance from the layer to the one below (below zero: inside it)"));
        } catch (e) {
          holder.append(errorBox(e));
        }
      };
      layerSel.addEventListener("change", () => void show());
      await show();
    }

  };

  // Fusion drift, from each scan's metadata (scan.json).
  await Promise.all([residualPlot(), clearancePlot(), driftPlot(api, drift, layers)]);

  return () => viewers.forEach((v) => v.dispose());
}

/** The fit residual from two artifacts of layer 0: body vertices (fitted.ply) to the scan (scan.ply), in mm. */
async function residualInBrowser(api: Api, naked: LayerSummary): Promise<ScalarMesh> {
  const body = naked.artifacts.body, scan = naked.artifacts.scan;
  const bodyFile = meshFile(body), scanFile = meshFile(scan);
  if (!bodyFile || !scanFile) throw new Error("the body or the scan artifact names no mesh file");
  const [b, s] = await Promise.all([api.file(body.id, bodyFile), api.file(scan.id, scanFile)]);
  const bg = new PLYLoader().parse(b), sg = new PLYLoader().parse(s);
  const bp = Float32Array.from(bg.getAttribute("position").array as ArrayLike<number>);
  const sp = Float32Array.from(sg.getAttribute("position").array as ArrayLike<number>);
  if (!bg.index || !sg.index) throw new Error("a mesh file has no faces");
  // In slices, yielding between them, so the page stays responsive; distances past 50 mm are
  // not searched for (the colour scale ends at 10 mm).
  const md = new MeshDistance(sp, sg.index.array);
  const values: number[] = new Array(bp.length / 3);
  for (let p = 0; p < values.length; p++) {
    values[p] = md.distance(bp[3 * p], bp[3 * p + 1], bp[3 * p + 2], 0.05) * 1000;
    if (p % 1000 === 999) await new Promise((r) => setTimeout(r, 0));
  }
  return { vertices: Array.from(bp), faces: Array.from(bg.index.array), values, unit: "mm", bodyFile, scanFile, summary: { searched_up_to_mm: 50 } };
}

/** A mesh coloured by a per-vertex scalar, with a legend. */
function scalarView(parent: HTMLElement, data: ScalarMesh, map: MapName, label: string, range?: [number, number]): Viewer {
  const pos = Float32Array.from(flatten("vertex", data.vertices, 3));
  const faces = Uint32Array.from(flatten("face", data.faces, 3));
  if (data.values.length !== pos.length / 3) throw new Error(`${data.values.length} values for ${pos.length / 3} vertices`);
  const [lo, hi] = range ?? robustRange(data.values);
  const stage = h("div", { class: "viewer small-viewer" });
  parent.append(stage);
  const viewer = new Viewer(stage, { label, platter: false });
  viewer.set("map", label, indexedMesh(pos, faces, colours(data.values, lo, hi, map)));
  viewer.frame();
  const unit = data.unit || "";
  const fmt = (v: number) => `${v.toFixed(Math.abs(hi - lo) < 0.01 ? 4 : 2)} ${unit}`;
  const lmin = map === "diverging" ? -Math.max(Math.abs(lo), Math.abs(hi)) : lo;
  const lmax = map === "diverging" ? Math.max(Math.abs(lo), Math.abs(hi)) : hi;
  parent.append(
    h("div", { class: "legend-bar", role: "img", "aria-label": `Colour scale from ${fmt(lmin)} to ${fmt(lmax)}` },
      h("span", {}, fmt(lmin)), h("span", { class: "bar", style: `background:${gradientCss(map)}` }), h("span", {}, `${range ? "≥ " : ""}${fmt(lmax)}`)),
    h("p", { class: "small muted" },
      `median ${fmt(percentile(data.values, 50))}, 95th percentile ${fmt(percentile(data.values, 95))}, max ${fmt(percentile(data.values, 100))}`),
    ...summaryLines(data.summary ?? {}, data.values.length).map((t) => h("p", { class: "small muted", "data-testid": "plot-summary" }, t)),
  );
  return viewer;
}

interface DriftSeries {
  layer: LayerSummary;
  points: [number, number][]; // motor angle (deg), correction (deg)
  measured: number | null;
  perFrame: boolean;
  reintegrated: boolean;
}

async function driftPlot(api: Api, box: HTMLElement, layers: LayerSummary[]) {
  const series: DriftSeries[] = [];
  for (const l of layers) {
    const a = l.artifacts?.scan;
    if (!a) continue;
    const metaFile = typeof a.meta?.files?.meta === "string" ? a.meta.files.meta : "scan.json";
    let meta: any;
    try {
      meta = await api.json(a.id, metaFile);
    } catch (e) {
      box.append(errorBox(e));
      continue;
    }
    const d = typeof meta.loop_drift_deg === "number" ? meta.loop_drift_deg : null;
    if (Array.isArray(meta.frames) && meta.frames.length && typeof meta.frames[0].motor_deg === "number") {
      series.push({ layer: l, points: meta.frames.map((f: any) => [f.motor_deg, f.angle_deg - f.motor_deg]), measured: d, perFrame: true, reintegrated: !!meta.reintegrated });
    } else if (d !== null) {
      // The fusion spreads the loop-closure drift linearly over the turn: drift * angle / 360.
      series.push({ layer: l, points: [[0, 0], [360, d]], measured: d, perFrame: false, reintegrated: !!meta.reintegrated });
    }
  }
  if (!series.length) {
    box.append(h("p", { class: "muted" }, "No fused layer with a loop-closure measurement yet (a rotation has to come round past 340°)."));
    return;
  }
  const W = 640, H = 260, L = 56, R = 16, T = 16, B = 40;
  const ymax = Math.max(0.1, ...series.flatMap((s) => s.points.map((p) => Math.abs(p[1]))), 0.5) * 1.15;
  const x = (a: number) => L + (a / 360) * (W - L - R);
  const y = (v: number) => T + ((ymax - v) / (2 * ymax)) * (H - T - B);
  const palette = ["#e8731a", "#4fa3e0", "#7fd1b9", "#d36ba6", "#e0c14f", "#9d8df1"];
  const chart = svg("svg", { viewBox: `0 0 ${W} ${H}`, class: "chart", role: "img", "aria-labelledby": "drift-title drift-desc" });
  chart.append(svg("title", { id: "drift-title" }));
  chart.lastChild!.textContent = "Fusion drift over the rotation";
  const desc = svg("desc", { id: "drift-desc" });
  desc.textContent = series.map((s) => `${layerName(s.layer.layer, s.layer.garment)}: loop drift ${s.measured?.toFixed(3) ?? "unknown"} degrees`).join("; ");
  chart.append(desc);
  for (const a of [0, 90, 180, 270, 360]) {
    chart.append(svg("line", { x1: x(a), x2: x(a), y1: T, y2: H - B, class: "grid" }));
    const t = svg("text", { x: x(a), y: H - B + 16, class: "tick", "text-anchor": "middle" });
    t.textContent = `${a}°`;
    chart.append(t);
  }
  const step = ymax > 1 ? 0.5 : ymax > 0.4 ? 0.2 : 0.1;
  for (let v = -Math.floor(ymax / step) * step; v <= ymax + 1e-9; v += step) {
    chart.append(svg("line", { x1: L, x2: W - R, y1: y(v), y2: y(v), class: Math.abs(v) < 1e-9 ? "axis" : "grid" }));
    const t = svg("text", { x: L - 6, y: y(v) + 4, class: "tick", "text-anchor": "end" });
    t.textContent = v.toFixed(1);
    chart.append(t);
  }
  const xl = svg("text", { x: (L + W - R) / 2, y: H - 6, class: "label", "text-anchor": "middle" });
  xl.textContent = "turntable angle (motor), degrees";
  const yl = svg("text", { x: 14, y: (T + H - B) / 2, class: "label", "text-anchor": "middle", transform: `rotate(-90 14 ${(T + H - B) / 2})` });
  yl.textContent = "correction, degrees";
  chart.append(xl, yl);
  series.forEach((s, i) => {
    const colour = palette[i % palette.length];
    chart.append(svg("polyline", { points: s.points.map(([a, v]) => `${x(a).toFixed(1)},${y(v).toFixed(1)}`).join(" "), fill: "none", stroke: colour, "stroke-width": 2, "stroke-dasharray": s.perFrame ? "" : "6 4" }));
    if (s.measured !== null) chart.append(svg("circle", { cx: x(360), cy: y(s.measured), r: 4, fill: colour }));
  });
  box.append(chart);
  const legend = h("ul", { class: "chart-legend" });
  series.forEach((s, i) => legend.append(h("li", {}, h("span", { class: "swatch", style: `background:${palette[i % palette.length]}` }),
    ` ${layerName(s.layer.layer, s.layer.garment)}: loop-closure drift ${s.measured === null ? "not measured" : `${s.measured.toFixed(3)}°`}`,
    s.perFrame ? " (per-frame corrections)" : " (spread linearly over the turn, as the fusion does)",
    s.reintegrated ? "; re-integrated with the correction" : "; under the 0.5° threshold, not re-integrated")));
  box.append(legend);
  const table = h("table", { class: "small" }, h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Layer"), h("th", { scope: "col" }, "Loop drift (°)"), h("th", { scope: "col" }, "Points"))));
  const tb = h("tbody");
  for (const s of series) tb.append(h("tr", {}, h("td", {}, layerName(s.layer.layer, s.layer.garment)), h("td", {}, s.measured?.toFixed(3) ?? "—"), h("td", {}, String(s.points.length))));
  table.append(tb);
  box.append(h("details", {}, h("summary", {}, "The numbers"), table));
  box.dataset.series = String(series.length);
}
