/**
 * Distances from points to a triangle mesh, for colour maps computed in the browser from two
 * artifacts (the fit residual: each fitted body vertex to the scan).
 *
 * d(p) = min over triangles T of |p - closest point of T to p|, in the mesh's units, found with
 * a uniform grid of triangle bounding boxes (cell ~ the mean edge length) searched in growing
 * shells of cells until no closer triangle can be in the next shell.
 */

/** Closest distance squared from p to triangle (a, b, c) (Ericson, Real-Time Collision Detection 5.1.5). */
export function pointTriangleDistance2(p: ArrayLike<number>, a: ArrayLike<number>, b: ArrayLike<number>, c: ArrayLike<number>): number {
  const ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
  const ac = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
  const ap = [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
  const dot = (u: number[], v: number[]) => u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
  const q = (x: number, y: number, z: number) => (p[0] - x) ** 2 + (p[1] - y) ** 2 + (p[2] - z) ** 2;
  const d1 = dot(ab, ap), d2 = dot(ac, ap);
  if (d1 <= 0 && d2 <= 0) return q(a[0], a[1], a[2]);
  const bp = [p[0] - b[0], p[1] - b[1], p[2] - b[2]];
  const d3 = dot(ab, bp), d4 = dot(ac, bp);
  if (d3 >= 0 && d4 <= d3) return q(b[0], b[1], b[2]);
  const vc = d1 * d4 - d3 * d2;
  if (vc <= 0 && d1 >= 0 && d3 <= 0) {
    const v = d1 / (d1 - d3);
    return q(a[0] + v * ab[0], a[1] + v * ab[1], a[2] + v * ab[2]);
  }
  const cp = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
  const d5 = dot(ab, cp), d6 = dot(ac, cp);
  if (d6 >= 0 && d5 <= d6) return q(c[0], c[1], c[2]);
  const vb = d5 * d2 - d1 * d6;
  if (vb <= 0 && d2 >= 0 && d6 <= 0) {
    const w = d2 / (d2 - d6);
    return q(a[0] + w * ac[0], a[1] + w * ac[1], a[2] + w * ac[2]);
  }
  const va = d3 * d6 - d5 * d4;
  if (va <= 0 && d4 - d3 >= 0 && d5 - d6 >= 0) {
    const w = (d4 - d3) / (d4 - d3 + (d5 - d6));
    return q(b[0] + w * (c[0] - b[0]), b[1] + w * (c[1] - b[1]), b[2] + w * (c[2] - b[2]));
  }
  const denom = 1 / (va + vb + vc);
  const v = vb * denom, w = vc * denom;
  return q(a[0] + ab[0] * v + ac[0] * w, a[1] + ab[1] * v + ac[1] * w, a[2] + ab[2] * v + ac[2] * w);
}

/**
 * Distances from points to one triangle mesh (3V positions, 3T triangle indices), searching only
 * up to `maxDistance`: a point farther than that from every triangle gets `maxDistance`.
 */
export class MeshDistance {
  private readonly cells = new Map<number, number[]>();
  private readonly lo = [Infinity, Infinity, Infinity];
  private readonly hi = [-Infinity, -Infinity, -Infinity];
  private readonly dims: number[];
  private readonly cell: number;
  private readonly seen: Int32Array;
  private stamp = 0;

  constructor(private readonly positions: ArrayLike<number>, private readonly triangles: ArrayLike<number>) {
    const nT = triangles.length / 3;
    let edge = 0;
    for (let t = 0; t < nT; t++) {
      const i = triangles[3 * t], j = triangles[3 * t + 1];
      edge += Math.hypot(positions[3 * i] - positions[3 * j], positions[3 * i + 1] - positions[3 * j + 1], positions[3 * i + 2] - positions[3 * j + 2]);
    }
    for (let v = 0; v < positions.length; v += 3) for (let k = 0; k < 3; k++) {
      this.lo[k] = Math.min(this.lo[k], positions[v + k]);
      this.hi[k] = Math.max(this.hi[k], positions[v + k]);
    }
    this.cell = Math.max(nT ? (2 * edge) / nT : 1, 1e-6);
    this.dims = [0, 1, 2].map((k) => (nT ? Math.max(1, Math.ceil((this.hi[k] - this.lo[k]) / this.cell) + 1) : 1));
    this.seen = new Int32Array(nT).fill(-1);
    for (let t = 0; t < nT; t++) {
      const tl = [Infinity, Infinity, Infinity], th = [-Infinity, -Infinity, -Infinity];
      for (let c = 0; c < 3; c++) {
        const v = triangles[3 * t + c];
        for (let k = 0; k < 3; k++) {
          tl[k] = Math.min(tl[k], positions[3 * v + k]);
          th[k] = Math.max(th[k], positions[3 * v + k]);
        }
      }
      for (let z = this.ci(tl[2], 2); z <= this.ci(th[2], 2); z++) for (let y = this.ci(tl[1], 1); y <= this.ci(th[1], 1); y++) for (let x = this.ci(tl[0], 0); x <= this.ci(th[0], 0); x++) {
        const kk = this.key(x, y, z);
        const l = this.cells.get(kk);
        if (l) l.push(t);
        else this.cells.set(kk, [t]);
      }
    }
  }

  private key(x: number, y: number, z: number) {
    return (z * this.dims[1] + y) * this.dims[0] + x;
  }

  private ci(v: number, k: number) {
    return Math.min(this.dims[k] - 1, Math.max(0, Math.floor((v - this.lo[k]) / this.cell)));
  }

  /** The distance from (x, y, z) to the mesh, at most `maxDistance`. */
  distance(x: number, y: number, z: number, maxDistance: number): number {
    const P = [x, y, z];
    // Cells are only searched within maxDistance of the point (clamped into the grid).
    const outside = Math.hypot(...[0, 1, 2].map((k) => Math.max(0, this.lo[k] - P[k], P[k] - this.hi[k])));
    if (outside > maxDistance || !this.seen.length) return maxDistance;
    const c0 = [this.ci(x, 0), this.ci(y, 1), this.ci(z, 2)];
    const me = ++this.stamp;
    const A = [0, 0, 0], B = [0, 0, 0], C = [0, 0, 0];
    const pos = this.positions, tri = this.triangles;
    let best = maxDistance * maxDistance;
    const rmax = Math.ceil(maxDistance / this.cell) + 1;
    const visit = (cx: number, cy: number, cz: number) => {
      if (cx < 0 || cy < 0 || cz < 0 || cx >= this.dims[0] || cy >= this.dims[1] || cz >= this.dims[2]) return;
      const l = this.cells.get(this.key(cx, cy, cz));
      if (!l) return;
      for (const t of l) {
        if (this.seen[t] === me) continue;
        this.seen[t] = me;
        for (let k = 0; k < 3; k++) {
          A[k] = pos[3 * tri[3 * t] + k];
          B[k] = pos[3 * tri[3 * t + 1] + k];
          C[k] = pos[3 * tri[3 * t + 2] + k];
        }
        const d = pointTriangleDistance2(P, A, B, C);
        if (d < best) best = d;
      }
    };
    for (let r = 0; r <= rmax; r++) {
      // The surface of the cube of cells at Chebyshev distance r.
      for (let dz = -r; dz <= r; dz++) for (let dy = -r; dy <= r; dy++) {
        if (Math.abs(dz) === r || Math.abs(dy) === r) for (let dx = -r; dx <= r; dx++) visit(c0[0] + dx, c0[1] + dy, c0[2] + dz);
        else {
          visit(c0[0] - r, c0[1] + dy, c0[2] + dz);
          if (r) visit(c0[0] + r, c0[1] + dy, c0[2] + dz);
        }
      }
      // A triangle not seen yet lies only in cells beyond shell r: at least r cells away.
      if (Math.sqrt(best) <= r * this.cell) break;
    }
    return Math.min(Math.sqrt(best), maxDistance);
  }
}

/** (P,) distances from each point (3P positions) to the mesh, each at most `maxDistance`. */
export function pointsToMesh(points: ArrayLike<number>, positions: ArrayLike<number>, triangles: ArrayLike<number>, maxDistance = Infinity): Float32Array {
  const md = new MeshDistance(positions, triangles);
  const out = new Float32Array(points.length / 3);
  const cap = Number.isFinite(maxDistance) ? maxDistance : 1e9;
  for (let p = 0; p < out.length; p++) out[p] = md.distance(points[3 * p], points[3 * p + 1], points[3 * p + 2], cap);
  return out;
}
