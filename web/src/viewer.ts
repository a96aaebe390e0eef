/**
 * A three.js view of meshes in the turntable frame (metres, +Y up the axis, +Z the subject's
 * front): orbit (drag, or the arrow keys when focused), zoom (wheel, or + and -), show and hide
 * each mesh.  It renders only when something changed, so an idle page costs nothing.
 */

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { PLYLoader } from "three/examples/jsm/loaders/PLYLoader.js";

export interface Entry {
  id: string;
  label: string;
  object: THREE.Object3D;
  visible: boolean;
}

export interface OrbitBench {
  frames: number;
  seconds: number;
  fps: number;
  /** Mean time inside renderer.render per frame (ms), GPU work included by a final readPixels. */
  renderMs: number;
  /** One full-resolution frame at rest (ms). */
  stillMs: number;
  movingPixelRatio: number;
  canvas: string;
  vertices: number;
  triangles: number;
  renderer: string;
}

export class WebGLUnavailable extends Error {}

export class Viewer {
  readonly renderer: THREE.WebGLRenderer;
  readonly scene = new THREE.Scene();
  readonly camera: THREE.PerspectiveCamera;
  readonly controls: OrbitControls;
  readonly canvas: HTMLCanvasElement;
  private entries = new Map<string, Entry>();
  private pending = false;
  private disposed = false;
  private resize: ResizeObserver;
  private readonly light: THREE.DirectionalLight;
  onChange: (() => void) | null = null;
  /** Called after each render (for overlays that follow the camera). */
  onRender: (() => void) | null = null;

  constructor(readonly container: HTMLElement, opts: { label: string; background?: number; platter?: boolean }) {
    this.canvas = document.createElement("canvas");
    this.canvas.tabIndex = 0;
    this.canvas.setAttribute("role", "img");
    this.canvas.setAttribute("aria-label", `${opts.label}. Drag to orbit, wheel to zoom; when focused: arrow keys orbit, + and - zoom, 0 frames everything.`);
    this.canvas.setAttribute("aria-keyshortcuts", "ArrowLeft ArrowRight ArrowUp ArrowDown + - 0");
    this.canvas.className = "viewer-canvas";
    container.append(this.canvas);
    try {
      this.renderer = new THREE.WebGLRenderer({ canvas: this.canvas, antialias: false, powerPreference: "high-performance", preserveDrawingBuffer: true });
    } catch (e) {
      this.canvas.remove();
      throw new WebGLUnavailable(`the 3D view needs WebGL, which this browser cannot give (${(e as Error).message})`);
    }
    this.renderer.setPixelRatio(this.fullRatio);
    this.scene.background = new THREE.Color(opts.background ?? 0x1d2330);
    this.camera = new THREE.PerspectiveCamera(35, 1, 0.01, 50);
    this.camera.position.set(0, 1.1, 3.6);
    this.controls = new OrbitControls(this.camera, this.canvas);
    this.controls.target.set(0, 0.9, 0);
    this.controls.enableDamping = false;
    this.controls.screenSpacePanning = true;
    this.controls.addEventListener("change", () => this.requestRender());
    // While orbiting, draw at a lower resolution (software GL is fill-bound); sharp again at rest.
    this.controls.addEventListener("start", () => this.setMoving(true));
    this.controls.addEventListener("end", () => this.setMoving(false));
    this.scene.add(new THREE.HemisphereLight(0xf4f6ff, 0x40352c, 1.6));
    this.light = new THREE.DirectionalLight(0xffffff, 1.6);
    this.camera.add(this.light);
    this.light.position.set(0.4, 0.8, 0.2);
    this.scene.add(this.camera);
    if (opts.platter !== false) {
      const platter = new THREE.Mesh(new THREE.CylinderGeometry(0.45, 0.45, 0.02, 64), new THREE.MeshStandardMaterial({ color: 0x39404f, roughness: 0.9 }));
      platter.position.y = -0.01;
      platter.name = "platter";
      this.scene.add(platter);
      const grid = new THREE.PolarGridHelper(0.45, 8, 4, 64, 0x596277, 0x596277);
      grid.position.y = 0.001;
      this.scene.add(grid);
    }
    this.canvas.addEventListener("keydown", (e) => this.key(e));
    this.resize = new ResizeObserver(() => this.fit());
    this.resize.observe(container);
    this.fit();
  }

  /** Pixel ratio at rest and while moving. */
  private readonly fullRatio = Math.min(window.devicePixelRatio || 1, 1.5);
  moveRatio = 0.5;
  private moving = false;

  setMoving(moving: boolean) {
    if (moving === this.moving) return;
    this.moving = moving;
    this.renderer.setPixelRatio(moving ? Math.min(this.moveRatio, this.fullRatio) : this.fullRatio);
    this.fit();
  }

  private fit() {
    const w = Math.max(1, this.container.clientWidth), h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h, false);
    this.canvas.style.width = "100%";
    this.canvas.style.height = "100%";
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  private key(e: KeyboardEvent) {
    const step = Math.PI / 18;
    const offset = this.camera.position.clone().sub(this.controls.target);
    const sph = new THREE.Spherical().setFromVector3(offset);
    let handled = true;
    switch (e.key) {
      case "ArrowLeft": sph.theta -= step; break;
      case "ArrowRight": sph.theta += step; break;
      case "ArrowUp": sph.phi = Math.max(0.05, sph.phi - step); break;
      case "ArrowDown": sph.phi = Math.min(Math.PI - 0.05, sph.phi + step); break;
      case "+": case "=": sph.radius *= 0.85; break;
      case "-": case "_": sph.radius /= 0.85; break;
      case "0": this.frame(); return e.preventDefault();
      default: handled = false;
    }
    if (!handled) return;
    e.preventDefault();
    e.stopPropagation();
    this.camera.position.copy(this.controls.target).add(new THREE.Vector3().setFromSpherical(sph));
    this.camera.lookAt(this.controls.target);
    this.controls.update();
    this.requestRender();
  }

  requestRender() {
    if (this.pending || this.disposed) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      if (!this.disposed) this.render();
    });
  }

  render() {
    this.renderer.render(this.scene, this.camera);
    this.onRender?.();
  }

  /** Add (or replace) a mesh; returns the entry. */
  set(id: string, label: string, object: THREE.Object3D, visible = true): Entry {
    this.remove(id);
    object.visible = visible;
    const e = { id, label, object, visible };
    this.entries.set(id, e);
    this.scene.add(object);
    this.requestRender();
    this.onChange?.();
    return e;
  }

  get(id: string): Entry | undefined {
    return this.entries.get(id);
  }

  list(): Entry[] {
    return [...this.entries.values()];
  }

  setVisible(id: string, visible: boolean) {
    const e = this.entries.get(id);
    if (!e) return;
    e.visible = visible;
    e.object.visible = visible;
    this.requestRender();
    this.onChange?.();
  }

  remove(id: string) {
    const e = this.entries.get(id);
    if (!e) return;
    this.scene.remove(e.object);
    disposeObject(e.object);
    this.entries.delete(id);
    this.requestRender();
    this.onChange?.();
  }

  clear() {
    for (const id of [...this.entries.keys()]) this.remove(id);
  }

  /** Point the camera at the visible meshes (the whole scene if none). */
  frame() {
    const box = new THREE.Box3();
    for (const e of this.entries.values()) if (e.visible) box.expandByObject(e.object);
    this.frameBox(box);
  }

  /** Point the camera at a box (world coordinates, metres), from the direction it looks now. */
  frameBox(box: THREE.Box3) {
    if (box.isEmpty()) box.set(new THREE.Vector3(-0.4, 0, -0.4), new THREE.Vector3(0.4, 1.8, 0.4));
    const centre = box.getCenter(new THREE.Vector3());
    const size = box.getSize(new THREE.Vector3());
    const radius = Math.max(size.x, size.y, size.z) * 0.6 + 0.05;
    const dist = radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2)) * (this.camera.aspect < 1 ? 1 / this.camera.aspect : 1);
    const dir = this.camera.position.clone().sub(this.controls.target).normalize();
    if (!Number.isFinite(dir.x) || dir.lengthSq() === 0) dir.set(0, 0.15, 1).normalize();
    this.controls.target.copy(centre);
    this.camera.position.copy(centre).add(dir.multiplyScalar(dist));
    this.camera.near = Math.max(0.005, dist / 100);
    this.camera.far = dist * 10;
    this.camera.updateProjectionMatrix();
    this.controls.update();
    this.requestRender();
  }

  /** What is under the pointer on `object` (client coordinates). */
  pick(clientX: number, clientY: number, object: THREE.Object3D): THREE.Intersection | null {
    const r = this.canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(((clientX - r.left) / r.width) * 2 - 1, -((clientY - r.top) / r.height) * 2 + 1);
    const ray = new THREE.Raycaster();
    ray.setFromCamera(ndc, this.camera);
    const hits = ray.intersectObject(object, false);
    return hits.length ? hits[0] : null;
  }

  /** Orbit once round the target for `seconds`, one step per animation frame; the frame rate. */
  benchOrbit(seconds = 3): Promise<OrbitBench> {
    return new Promise((resolve) => {
      const offset = this.camera.position.clone().sub(this.controls.target);
      const sph = new THREE.Spherical().setFromVector3(offset);
      const start = performance.now();
      let frames = 0;
      let renderTime = 0;
      const gl = this.renderer.getContext();
      const px = new Uint8Array(4);
      this.setMoving(true);
      const step = () => {
        const t = (performance.now() - start) / 1000;
        sph.theta += (2 * Math.PI) / (60 * seconds);
        this.camera.position.copy(this.controls.target).add(new THREE.Vector3().setFromSpherical(sph));
        this.camera.lookAt(this.controls.target);
        const r0 = performance.now();
        this.renderer.render(this.scene, this.camera);
        gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px); // wait for the GPU (or SwiftShader)
        renderTime += performance.now() - r0;
        frames++;
        if (t < seconds) requestAnimationFrame(step);
        else {
          const elapsed = (performance.now() - start) / 1000;
          this.setMoving(false);
          const s0 = performance.now();
          this.renderer.render(this.scene, this.camera);
          gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
          const stillMs = performance.now() - s0;
          this.controls.update();
          let vertices = 0, triangles = 0;
          this.scene.traverse((o) => {
            const m = o as THREE.Mesh;
            if (m.isMesh && m.visible && m.geometry && m.name !== "platter") {
              vertices += m.geometry.attributes.position.count;
              triangles += (m.geometry.index ? m.geometry.index.count : m.geometry.attributes.position.count) / 3;
            }
          });
          const size = this.renderer.getDrawingBufferSize(new THREE.Vector2());
          resolve({ frames, seconds: elapsed, fps: frames / elapsed, renderMs: renderTime / frames, stillMs, movingPixelRatio: Math.min(this.moveRatio, this.fullRatio), canvas: `${size.x}x${size.y}`, vertices, triangles, renderer: rendererName(gl) });
        }
      };
      requestAnimationFrame(step);
    });
  }

  dispose() {
    this.disposed = true;
    this.resize.disconnect();
    this.clear();
    this.controls.dispose();
    this.renderer.dispose();
    this.canvas.remove();
  }
}

function rendererName(gl: WebGLRenderingContext | WebGL2RenderingContext): string {
  const ext = gl.getExtension("WEBGL_debug_renderer_info");
  return String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
}

function disposeObject(o: THREE.Object3D) {
  o.traverse((c) => {
    const m = c as THREE.Mesh;
    if (m.geometry) m.geometry.dispose();
    const mat = (m as any).material;
    if (Array.isArray(mat)) mat.forEach((x) => x.dispose());
    else if (mat) mat.dispose();
  });
}

/** A mesh from a PLY file (binary or ASCII; vertex colours when it has them). */
export function plyMesh(data: ArrayBuffer, opts: { color?: number; opacity?: number } = {}): THREE.Mesh {
  const geom = new PLYLoader().parse(data);
  // Open3D writes double-precision vertices; WebGL takes float32 only.
  for (const [name, attr] of Object.entries(geom.attributes)) {
    const a = attr as THREE.BufferAttribute;
    if (a.array instanceof Float64Array) geom.setAttribute(name, new THREE.BufferAttribute(Float32Array.from(a.array), a.itemSize, a.normalized));
  }
  if (!geom.getAttribute("normal")) geom.computeVertexNormals();
  const hasColour = !!geom.getAttribute("color") && opts.color === undefined;
  const mat = new THREE.MeshLambertMaterial({
    color: hasColour ? 0xffffff : (opts.color ?? 0xc9ced8),
    vertexColors: hasColour,
    side: THREE.DoubleSide,
    transparent: opts.opacity !== undefined && opts.opacity < 1,
    opacity: opts.opacity ?? 1,
  });
  const m = new THREE.Mesh(geom, mat);
  m.name = "ply";
  return m;
}

/** A mesh from flat positions (3V) and triangle indices (3T), coloured per vertex (3V, 0..1). */
export function indexedMesh(positions: Float32Array, triangles: Uint32Array, colours?: Float32Array): THREE.Mesh {
  const geom = new THREE.BufferGeometry();
  geom.setAttribute("position", new THREE.BufferAttribute(positions, 3));
  geom.setIndex(new THREE.BufferAttribute(triangles, 1));
  if (colours) geom.setAttribute("color", new THREE.BufferAttribute(colours, 3));
  geom.computeVertexNormals();
  geom.computeBoundingSphere();
  const mat = new THREE.MeshLambertMaterial({ color: 0xffffff, vertexColors: !!colours, side: THREE.DoubleSide });
  return new THREE.Mesh(geom, mat);
}

/** Line segments (6S positions) in one colour, drawn on top of the surfaces when `onTop`. */
export function lines(positions: Float32Array, color: number, onTop = false, indices?: Uint32Array): THREE.LineSegments {
  const geom = new THREE.BufferGeometry();
  geom.setAttribute("position", new THREE.BufferAttribute(positions, 3));
  if (indices) geom.setIndex(new THREE.BufferAttribute(indices, 1));
  const mat = new THREE.LineBasicMaterial({ color, depthTest: !onTop, transparent: onTop, opacity: onTop ? 0.95 : 1 });
  const l = new THREE.LineSegments(geom, mat);
  l.renderOrder = onTop ? 10 : 0;
  return l;
}
