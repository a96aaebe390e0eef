/**
 * The quad remesh the reviewer paints on, as flat typed arrays, and what the painting needs from
 * it: triangles to draw, vertex neighbours for the brush, and the hem (where the labels change).
 *
 * Layout: `positions` (3V) float32 x, y, z in metres (turntable frame, +Y up); `quads` (4Q)
 * uint32 vertex indices in order round each face; a triangle in a quad-dominant mesh repeats its
 * last index (`a, b, c, c`).
 */

export interface QuadMesh {
  positions: Float32Array;
  quads: Uint32Array;
}

/** Flat (n*k) array from nested (`[[...], ...]`) or flat input; checks the width and the values. */
export function flatten(what: string, data: ArrayLike<number> | number[][], width: number): number[] {
  if (data.length && Array.isArray((data as number[][])[0])) {
    const rows = data as number[][];
    const out: number[] = new Array(rows.length * width);
    rows.forEach((r, i) => {
      if (r.length === 3 && width === 4) {
        out[i * 4] = r[0];
        out[i * 4 + 1] = r[1];
        out[i * 4 + 2] = r[2];
        out[i * 4 + 3] = r[2];
        return;
      }
      if (r.length !== width) throw new RangeError(`${what} ${i} has ${r.length} values, expected ${width}`);
      for (let k = 0; k < width; k++) out[i * width + k] = r[k];
    });
    return out;
  }
  const flat = Array.from(data as ArrayLike<number>);
  if (flat.length % width) throw new RangeError(`${what}: ${flat.length} values is not a multiple of ${width}`);
  return flat;
}

/** A checked {@link QuadMesh} from the station's JSON (vertices and quads, nested or flat). */
export function quadMesh(vertices: ArrayLike<number> | number[][], quads: ArrayLike<number> | number[][]): QuadMesh {
  const positions = Float32Array.from(flatten("vertex", vertices, 3));
  const q = flatten("quad", quads, 4);
  const n = positions.length / 3;
  for (let i = 0; i < q.length; i++) {
    const v = q[i];
    if (!Number.isInteger(v) || v < 0 || v >= n) throw new RangeError(`quad ${Math.floor(i / 4)} refers to vertex ${v}; there are ${n}`);
  }
  for (let i = 0; i < positions.length; i++) if (!Number.isFinite(positions[i])) throw new RangeError(`vertex ${Math.floor(i / 3)} is not finite`);
  return { positions, quads: Uint32Array.from(q) };
}

export function vertexCount(m: QuadMesh): number {
  return m.positions.length / 3;
}

/** Triangle indices (3T) for drawing: two per quad (a b c, a c d), one for a triangle (d == c or d == a). */
export function triangulate(quads: Uint32Array): Uint32Array {
  const out: number[] = [];
  for (let f = 0; f < quads.length; f += 4) {
    const a = quads[f], b = quads[f + 1], c = quads[f + 2], d = quads[f + 3];
    out.push(a, b, c);
    if (d !== c && d !== a) out.push(a, c, d);
  }
  return Uint32Array.from(out);
}

/** The distinct edges of the faces (2E, a < b), for a wireframe of the quads. */
export function quadEdges(quads: Uint32Array): Uint32Array {
  const seen = new Set<number>();
  const out: number[] = [];
  const add = (a: number, b: number) => {
    if (a === b) return;
    const lo = Math.min(a, b), hi = Math.max(a, b);
    const key = lo * 4294967296 + hi;
    if (seen.has(key)) return;
    seen.add(key);
    out.push(lo, hi);
  };
  for (let f = 0; f < quads.length; f += 4) {
    const a = quads[f], b = quads[f + 1], c = quads[f + 2], d = quads[f + 3];
    add(a, b);
    add(b, c);
    add(c, d);
    add(d, a);
  }
  return Uint32Array.from(out);
}

/** Vertex neighbours along face edges, compressed: neighbours of v are `list[offsets[v] .. offsets[v+1])`. */
export interface Adjacency {
  offsets: Uint32Array;
  list: Uint32Array;
}

export function adjacency(nVertices: number, quads: Uint32Array): Adjacency {
  const edges = quadEdges(quads);
  const deg = new Uint32Array(nVertices + 1);
  for (let i = 0; i < edges.length; i++) deg[edges[i] + 1]++;
  for (let v = 0; v < nVertices; v++) deg[v + 1] += deg[v];
  const offsets = deg.slice();
  const fill = deg.slice(0, nVertices);
  const list = new Uint32Array(edges.length);
  for (let e = 0; e < edges.length; e += 2) {
    const a = edges[e], b = edges[e + 1];
    list[fill[a]++] = b;
    list[fill[b]++] = a;
  }
  return { offsets, list };
}

/**
 * The vertices a brush of `radius` (metres) centred at `centre` paints: those within the radius
 * that are connected to the `seeds` (the vertices of the face under the pointer) through
 * vertices within the radius.  Walking the surface keeps a stroke on the arm from reaching the
 * torso beside it.
 */
export function brushSelect(positions: Float32Array, adj: Adjacency, seeds: Iterable<number>, centre: [number, number, number], radius: number): number[] {
  const r2 = radius * radius;
  const [cx, cy, cz] = centre;
  const inside = (v: number) => {
    const dx = positions[3 * v] - cx, dy = positions[3 * v + 1] - cy, dz = positions[3 * v + 2] - cz;
    return dx * dx + dy * dy + dz * dz <= r2;
  };
  const seen = new Set<number>();
  const out: number[] = [];
  const stack: number[] = [];
  for (const s of seeds) {
    if (seen.has(s)) continue;
    seen.add(s);
    // The seeds are painted even when the brush is smaller than the face under the pointer.
    out.push(s);
    stack.push(s);
  }
  while (stack.length) {
    const v = stack.pop()!;
    for (let k = adj.offsets[v]; k < adj.offsets[v + 1]; k++) {
      const n = adj.list[k];
      if (seen.has(n)) continue;
      seen.add(n);
      if (!inside(n)) continue;
      out.push(n);
      stack.push(n);
    }
  }
  return out;
}

/** The hem: where the labels change across the mesh, as line segments and the loops they form. */
export interface Hem {
  /** (6S) segment end points x, y, z, x, y, z: through the mid-points of the edges whose ends differ. */
  segments: Float32Array;
  /** Each loop (or open chain, at a hole in the mesh) as the number of segments in it, longest first. */
  loops: { segments: number; length: number; closed: boolean }[];
  /** Total length in metres. */
  length: number;
}

/**
 * The hem curves of per-vertex labels on a quad mesh (marching squares on each face): in a face
 * whose corners are not all one label, the curve joins the mid-points of its edges with
 * different labels at their ends (two of them, or four: then joined in order round the face).
 */
export function hem(m: QuadMesh, labels: ArrayLike<number>): Hem {
  const P = m.positions;
  const segs: number[] = [];
  const ends: [number, number][] = [];
  const key = (a: number, b: number) => (a < b ? a * 4294967296 + b : b * 4294967296 + a);
  const mid = (a: number, b: number) => [(P[3 * a] + P[3 * b]) / 2, (P[3 * a + 1] + P[3 * b + 1]) / 2, (P[3 * a + 2] + P[3 * b + 2]) / 2];
  const q = m.quads;
  for (let f = 0; f < q.length; f += 4) {
    const corners = q[f + 3] === q[f + 2] ? [q[f], q[f + 1], q[f + 2]] : [q[f], q[f + 1], q[f + 2], q[f + 3]];
    const crossing: [number, number][] = [];
    for (let k = 0; k < corners.length; k++) {
      const a = corners[k], b = corners[(k + 1) % corners.length];
      if (a !== b && (labels[a] ? 1 : 0) !== (labels[b] ? 1 : 0)) crossing.push([a, b]);
    }
    for (let k = 0; k + 1 < crossing.length; k += 2) {
      const [a0, b0] = crossing[k], [a1, b1] = crossing[k + 1];
      segs.push(...mid(a0, b0), ...mid(a1, b1));
      ends.push([key(a0, b0), key(a1, b1)]);
    }
  }
  // Chain the segments: each crossing edge is shared by the (one or two) faces beside it.
  const byEnd = new Map<number, number[]>();
  ends.forEach(([a, b], i) => {
    for (const e of [a, b]) {
      const l = byEnd.get(e);
      if (l) l.push(i);
      else byEnd.set(e, [i]);
    }
  });
  const segLen = (i: number) => Math.hypot(segs[6 * i] - segs[6 * i + 3], segs[6 * i + 1] - segs[6 * i + 4], segs[6 * i + 2] - segs[6 * i + 5]);
  const visited = new Uint8Array(ends.length);
  const loops: Hem["loops"] = [];
  let total = 0;
  for (let s = 0; s < ends.length; s++) {
    if (visited[s]) continue;
    let count = 0, length = 0, closed = true;
    const stack = [s];
    visited[s] = 1;
    while (stack.length) {
      const i = stack.pop()!;
      count++;
      length += segLen(i);
      for (const e of ends[i]) {
        const around = byEnd.get(e)!;
        if (around.length < 2) closed = false;
        for (const j of around) {
          if (!visited[j]) {
            visited[j] = 1;
            stack.push(j);
          }
        }
      }
    }
    total += length;
    loops.push({ segments: count, length, closed });
  }
  loops.sort((a, b) => b.length - a.length);
  return { segments: Float32Array.from(segs), loops, length: total };
}

/** Axis-aligned bounds of positions (3V): [min, max]. */
export function bounds(positions: ArrayLike<number>): [[number, number, number], [number, number, number]] {
  const lo: [number, number, number] = [Infinity, Infinity, Infinity];
  const hi: [number, number, number] = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < positions.length; i += 3) {
    for (let k = 0; k < 3; k++) {
      const v = positions[i + k];
      if (v < lo[k]) lo[k] = v;
      if (v > hi[k]) hi[k] = v;
    }
  }
  return [lo, hi];
}
