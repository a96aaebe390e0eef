/**
 * One baked animation in a three.js view: the glTF the station's animate job writes per mode
 * (`pipeline/animation/export_gltf.py`: the body a skinned mesh with its skeletal animation, each
 * garment layer a mesh whose morph targets are the per-frame point cache, one animation clip
 * driving both) on a {@link Viewer}, posed at whatever time the page's shared clock says.
 *
 * The clip is not left to play on its own: the page sets every view to the same time each frame
 * (`setTime`), so views that render at different speeds still show the same frame.  Layers are
 * found by their node names (`body`, `layer_K_TYPE`) and shown or hidden one by one.
 *
 * Units and axes are the bake's: metres, +Y up, +Z the character's front, feet on y = 0 at the
 * start; the clip's root motion moves the character over the floor, so the camera frames the
 * body's whole path (its poses at the start, middle and end), not only the first pose, and not
 * the cloth: a simulation that goes wrong (cloth falling off, a loose bit dropping away) must not
 * take the camera with it.
 *
 * What the station serves is the browser preview (`preview_glb`): garments as quantised
 * per-frame increments (KHR_mesh_quantization, within 1 mm of the bake at every key), without
 * normals (three.js then shades them flat from the morphed triangles), and for a large scanned
 * garment only every k-th frame; `asset.extras.preview` says which frames (see {@link PreviewInfo}).
 * Downloads report their bytes ({@link readWithProgress}) and loading yields to the browser between
 * its steps, so the page keeps answering while the views are prepared.
 */

import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
import { type AnimLayer, layerOfNode } from "./clock";
import { Viewer } from "./viewer";

/** What the file says about itself (`asset.extras.preview`), null for a full-resolution export. */
export interface PreviewInfo {
  /** The bake's frame numbers kept as keys. */
  frames: number[];
  /** Metres: every garment vertex at a key is within this of the bake. */
  tolerance_m: number;
  /** The preview's garment vertices, and the bake's (fewer when the garments were decimated to fit). */
  garment_vertices?: number;
  of_garment_vertices?: number;
  full_resolution?: string;
}

/** Let the browser paint and answer input before the next step of a long job. */
export function nextFrame(): Promise<void> {
  return new Promise((resolve) => requestAnimationFrame(() => setTimeout(resolve, 0)));
}

/**
 * The body of a response, read chunk by chunk: `onProgress(received, total)` after each chunk
 * (total from Content-Length, null when the station did not send one).
 */
export async function readWithProgress(res: Response, onProgress: (received: number, total: number | null) => void): Promise<ArrayBuffer> {
  const declared = Number(res.headers.get("Content-Length"));
  const total = Number.isFinite(declared) && declared > 0 ? declared : null;
  if (!res.body) {
    const buf = await res.arrayBuffer();
    onProgress(buf.byteLength, total ?? buf.byteLength);
    return buf;
  }
  const reader = res.body.getReader();
  const chunks: Uint8Array[] = [];
  let received = 0;
  onProgress(0, total);
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    chunks.push(value);
    received += value.byteLength;
    onProgress(received, total);
  }
  const out = new Uint8Array(received);
  let at = 0;
  for (const c of chunks) {
    out.set(c, at);
    at += c.byteLength;
  }
  return out.buffer;
}

export class AnimatedView {
  /** Null for a full-resolution file; else which frames the preview keeps and how exactly. */
  preview: PreviewInfo | null = null;
  readonly layers = new Map<string, { layer: AnimLayer; object: THREE.Object3D }>();
  /** Seconds: the time of the clip's last keyframe. */
  readonly duration: number;
  private readonly mixer: THREE.AnimationMixer;
  private readonly action: THREE.AnimationAction;
  private readonly grid: THREE.GridHelper;

  private constructor(readonly viewer: Viewer, readonly root: THREE.Object3D, clip: THREE.AnimationClip) {
    this.mixer = new THREE.AnimationMixer(root);
    this.action = this.mixer.clipAction(clip);
    // Played once and clamped: setting the time to the clip's end shows the last frame (a
    // repeating action would wrap round to the first).
    this.action.setLoop(THREE.LoopOnce, 1);
    this.action.clampWhenFinished = true;
    this.action.play();
    this.duration = clip.duration;
    root.traverse((o) => {
      // The skinned body and the morphing cloth leave their rest bounds as they move: bounds
      // computed once would cull them in the wrong place.
      if ((o as THREE.Mesh).isMesh) o.frustumCulled = false;
      const l = layerOfNode(o.name);
      if (l && !this.layers.has(l.id)) this.layers.set(l.id, { layer: l, object: o });
    });
    this.grid = new THREE.GridHelper(8, 32, 0x6a7489, 0x394155);
    viewer.scene.add(this.grid);
    viewer.set("animation", "animated character", root);
  }

  /** Parse a GLB (ArrayBuffer) and put it in a new view inside `container`.  Yields to the
   * browser between parsing, building the view and its first draw (which uploads the morph
   * targets to the GPU), so several views load without one long freeze. */
  static async load(container: HTMLElement, label: string, data: ArrayBuffer): Promise<AnimatedView> {
    const gltf = await new GLTFLoader().parseAsync(data, "");
    const clip = gltf.animations[0];
    if (!clip) throw new Error(`${label}: the glTF holds no animation`);
    await nextFrame();
    const viewer = new Viewer(container, { label, platter: false });
    viewer.camera.position.set(1.4, 1.3, 3.4); // three-quarter view from the character's front left
    const view = new AnimatedView(viewer, gltf.scene, clip);
    const extras = (gltf.asset as { extras?: { preview?: PreviewInfo } }).extras;
    view.preview = extras?.preview ?? null;
    view.viewer.frameBox(view.motionBox());
    await nextFrame();
    view.render();
    return view;
  }

  /** Pose everything at clip time `t` (seconds, clamped to the clip). */
  setTime(t: number): void {
    const clamped = Math.min(Math.max(Number.isFinite(t) ? t : 0, 0), this.duration);
    // A once-played action pauses itself at its end; it is posed, not played, so undo that.
    this.action.enabled = true;
    this.action.paused = false;
    this.action.time = clamped;
    this.mixer.update(0);
  }

  get time(): number {
    return this.action.time;
  }

  /** The layers, body first then each garment innermost first. */
  layerList(): AnimLayer[] {
    return [...this.layers.values()].map((v) => v.layer).sort((a, b) => a.index - b.index);
  }

  setVisible(id: string, visible: boolean): void {
    const l = this.layers.get(id);
    if (!l) return;
    l.object.visible = visible;
    this.viewer.requestRender();
  }

  /** The box (world, metres) the body fills over the clip: its joints at the start, the middle
   * and the end, plus 25 cm for the flesh and the cloth around them (the whole scene when there is
   * no skeleton).  From the joints, not the skinned vertices: skinning a 60k-vertex scanned body
   * on the CPU three times held the page for a second per view. */
  motionBox(): THREE.Box3 {
    const box = new THREE.Box3();
    const bones: THREE.Object3D[] = [];
    this.root.traverse((o) => {
      if ((o as THREE.Bone).isBone) bones.push(o);
    });
    const keep = this.action.time;
    const p = new THREE.Vector3();
    for (const f of [0, 0.5, 1]) {
      this.setTime(f * this.duration);
      this.root.updateMatrixWorld(true);
      if (bones.length) for (const b of bones) box.expandByPoint(b.getWorldPosition(p));
      else box.expandByObject(this.root);
    }
    this.setTime(keep);
    return box.isEmpty() ? box : box.expandByScalar(bones.length ? 0.25 : 0.1);
  }

  render(): void {
    this.viewer.render();
  }

  dispose(): void {
    this.mixer.stopAllAction();
    this.mixer.uncacheRoot(this.root);
    this.viewer.scene.remove(this.grid);
    this.grid.geometry.dispose();
    (this.grid.material as THREE.Material).dispose();
    this.viewer.dispose();
  }
}
