/**
 * The finished layers of a session in one 3D view, with a check box per mesh to show or hide it,
 * and "side by side" to set the layers apart along X.
 */

import type * as THREE from "three";
import type { Api, Artifact, LayerSummary } from "./api";
import { layerName } from "./garments";
import { button, clear, h } from "./ui";
import { plyMesh, Viewer, WebGLUnavailable } from "./viewer";

/** The mesh file of an artifact: its meta's `files.mesh`, else the first .ply among its files. */
export function meshFile(a: Artifact): string | null {
  const files = a.meta?.files ?? {};
  if (typeof files.mesh === "string") return files.mesh;
  const listed = Object.values(files).find((f) => typeof f === "string" && f.endsWith(".ply"));
  if (typeof listed === "string") return listed;
  const ply = a.files?.find((f) => f.path.endsWith(".ply"));
  if (ply) return ply.path;
  return a.kind === "scan" ? "scan.ply" : a.kind === "garment" ? "garment.ply" : null;
}

/** Sort key of a list entry: `layer-K-kind` by layer, then kind (scan, garment, fitted body); others (the live mesh) last. */
export function entryOrder(id: string): number {
  const m = id.match(/^layer-(\d+)-(\w+)$/);
  if (!m) return 1e9;
  const kinds = Object.keys(KINDS);
  const k = kinds.indexOf(m[2]);
  return Number(m[1]) * 10 + (k < 0 ? kinds.length : k);
}

/** Which artifact kinds are drawn, and how. */
const KINDS: Record<string, { label: string; color?: number }> = {
  scan: { label: "scan" },
  garment: { label: "garment", color: 0xe8731a },
  body: { label: "fitted body", color: 0x8fb3e8 },
};

export class LayerView {
  readonly viewer: Viewer | null = null;
  private loaded = new Map<string, number>(); // entry id -> artifact id
  private loading = new Set<number>();
  private sideBySide = false;
  private list: HTMLElement;
  private status: HTMLElement;
  private userVisibility = new Map<string, boolean>();
  onLoaded: ((id: string) => void) | null = null;

  constructor(private readonly api: Api, readonly root: HTMLElement, title = "Layers in 3D") {
    const stage = h("div", { class: "viewer", "data-testid": "layer-viewer" });
    this.list = h("ul", { class: "layer-list", "aria-label": "Meshes shown" });
    this.status = h("p", { class: "muted", role: "status" });
    const side = h("input", { type: "checkbox", id: "side-by-side" });
    side.addEventListener("change", () => {
      this.sideBySide = side.checked;
      this.layout();
    });
    root.append(
      h("div", { class: "viewer-wrap" }, stage,
        h("div", { class: "viewer-side" },
          h("h3", {}, title),
          this.list,
          h("label", { class: "check" }, side, " Side by side"),
          h("div", { class: "row" }, button("Frame all", () => this.viewer?.frame(), { title: "Point the camera at what is shown (0 in the view)" })),
          this.status,
          h("p", { class: "hint" }, "Drag to orbit, right-drag to pan, wheel to zoom. Focus the view (Tab) for the arrow keys."),
        ),
      ),
    );
    try {
      this.viewer = new Viewer(stage, { label: title });
      this.viewer.onChange = () => this.renderList();
    } catch (e) {
      if (!(e instanceof WebGLUnavailable)) throw e;
      stage.append(h("p", { class: "error-box", role: "alert" }, e.message));
    }
  }

  /** Show the artifacts of these layers (loads what is new, drops what is gone). */
  async update(layers: LayerSummary[]): Promise<void> {
    if (!this.viewer) return;
    const wanted = new Map<string, { a: Artifact; label: string; layer: number; kind: string }>();
    for (const l of layers) {
      for (const [kind, a] of Object.entries(l.artifacts ?? {})) {
        if (!(kind in KINDS)) continue;
        wanted.set(`layer-${l.layer}-${kind}`, { a, kind, layer: l.layer, label: `${layerName(l.layer, l.garment)}: ${KINDS[kind].label} v${a.version}` });
      }
    }
    for (const id of [...this.loaded.keys()]) if (!wanted.has(id)) {
      this.viewer.remove(id);
      this.loaded.delete(id);
    }
    const top = Math.max(-1, ...layers.filter((l) => l.artifacts?.scan).map((l) => l.layer));
    const jobs: Promise<void>[] = [];
    for (const [id, w] of wanted) {
      if (this.loaded.get(id) === w.a.id || this.loading.has(w.a.id)) continue;
      const file = meshFile(w.a);
      if (!file) continue;
      this.loading.add(w.a.id);
      this.status.textContent = `loading ${w.label}…`;
      jobs.push(
        this.api.file(w.a.id, file).then(
          (buf) => {
            const mesh = plyMesh(buf, { color: KINDS[w.kind].color });
            mesh.userData = { layer: w.layer, kind: w.kind, artifact: w.a.id };
            const first = !this.loaded.size;
            const visible = this.userVisibility.get(id) ?? (w.kind === "scan" && w.layer === top);
            this.viewer!.set(id, w.label, mesh, visible);
            this.loaded.set(id, w.a.id);
            this.loading.delete(w.a.id);
            this.layout();
            if (first) this.viewer!.frame();
            this.status.textContent = "";
            this.onLoaded?.(id);
          },
          (e) => {
            this.loading.delete(w.a.id);
            this.status.textContent = `could not load ${w.label}: ${(e as Error).message}`;
          },
        ),
      );
    }
    await Promise.all(jobs);
    // A new top layer: show it, hide the one below unless the person chose otherwise.
    for (const [id] of this.loaded) {
      const m = id.match(/^layer-(\d+)-scan$/);
      if (m && !this.userVisibility.has(id)) this.viewer.setVisible(id, Number(m[1]) === top);
    }
  }

  /** Show a mesh that is not an artifact of a layer (the growing fused mesh during a capture). */
  setExtra(id: string, label: string, mesh: THREE.Object3D) {
    this.viewer?.set(id, label, mesh, true);
  }

  /** Drop such a mesh (the capture ended: its fused scan replaces it). */
  removeExtra(id: string) {
    this.viewer?.remove(id);
  }

  private layout() {
    if (!this.viewer) return;
    for (const e of this.viewer.list()) {
      const layer = Number(e.object.userData?.layer ?? 0);
      e.object.position.x = this.sideBySide ? layer * 0.8 : 0;
    }
    this.viewer.requestRender();
    if (this.sideBySide) this.viewer.frame();
  }

  private renderList() {
    if (!this.viewer) return;
    clear(this.list);
    // In layer order (innermost first, scan before garment before body), whatever order the files arrived in.
    const entries = [...this.viewer.list()].sort((a, b) => entryOrder(a.id) - entryOrder(b.id) || a.id.localeCompare(b.id));
    if (!entries.length) this.list.append(h("li", { class: "muted" }, "No finished layer yet."));
    for (const e of entries) {
      const box = h("input", { type: "checkbox", checked: e.visible, "data-testid": `show-${e.id}` });
      box.addEventListener("change", () => {
        this.userVisibility.set(e.id, box.checked);
        this.viewer!.setVisible(e.id, box.checked);
      });
      this.list.append(h("li", {}, h("label", { class: "check" }, box, " ", e.label)));
    }
    this.root.dataset.meshes = String(entries.length);
    this.root.dataset.visible = entries.filter((e) => e.visible).map((e) => e.id).join(" ");
  }

  dispose() {
    this.viewer?.dispose();
  }
}
