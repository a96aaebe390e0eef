import { describe, expect, it } from "vitest";
import { adjacency, bounds, brushSelect, hem, quadEdges, quadMesh, triangulate } from "../src/mesh";

/** An n x n grid of vertices in the XY plane (spacing 1), (n-1)^2 quads. */
function grid(n: number, z = 0, offset = 0) {
  const v: number[][] = [];
  const q: number[][] = [];
  for (let j = 0; j < n; j++) for (let i = 0; i < n; i++) v.push([i, j, z]);
  for (let j = 0; j < n - 1; j++) for (let i = 0; i < n - 1; i++) q.push([offset + j * n + i, offset + j * n + i + 1, offset + (j + 1) * n + i + 1, offset + (j + 1) * n + i]);
  return { v, q };
}

describe("quadMesh", () => {
  it("takes nested or flat arrays and triangles as quads", () => {
    const a = quadMesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2, 3]]);
    const b = quadMesh([0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0], [0, 1, 2, 3]);
    expect(Array.from(a.positions)).toEqual(Array.from(b.positions));
    expect(Array.from(quadMesh([[0, 0, 0], [1, 0, 0], [1, 1, 0]], [[0, 1, 2]]).quads)).toEqual([0, 1, 2, 2]);
  });
  it("refuses bad indices, widths and values", () => {
    expect(() => quadMesh([[0, 0, 0]], [[0, 0, 0, 1]])).toThrow(/vertex 1/);
    expect(() => quadMesh([[0, 0]], [])).toThrow(/expected 3/);
    expect(() => quadMesh([0, 0, Number.NaN], [])).toThrow(/not finite/);
    expect(() => quadMesh([0, 0, 0, 1], [])).toThrow(/multiple of 3/);
  });
});

describe("topology", () => {
  it("triangulates quads in two and triangles in one", () => {
    expect(Array.from(triangulate(Uint32Array.from([0, 1, 2, 3, 4, 5, 6, 6])))).toEqual([0, 1, 2, 0, 2, 3, 4, 5, 6]);
  });
  it("lists each edge once", () => {
    const { v, q } = grid(3);
    const m = quadMesh(v, q);
    expect(quadEdges(m.quads).length / 2).toBe(12);
    const adj = adjacency(9, m.quads);
    const centre = Array.from(adj.list.slice(adj.offsets[4], adj.offsets[5])).sort();
    expect(centre).toEqual([1, 3, 5, 7]);
  });
});

describe("brushSelect", () => {
  it("paints within the radius, walking the surface only", () => {
    // Two parallel sheets 0.5 apart: a brush of radius 1.2 on one must not reach the other.
    const a = grid(5, 0, 0), b = grid(5, 0.5, 25);
    const m = quadMesh([...a.v, ...b.v], [...a.q, ...b.q]);
    const adj = adjacency(50, m.quads);
    const got = brushSelect(m.positions, adj, [12], [2, 2, 0], 1.2).sort((x, y) => x - y);
    expect(got).toEqual([7, 11, 12, 13, 17]); // the diagonals are 1.41 away; the other sheet 0.5 away but not connected
  });
  it("always paints the seeds", () => {
    const { v, q } = grid(3);
    const m = quadMesh(v, q);
    expect(brushSelect(m.positions, adjacency(9, m.quads), [0, 1], [0.5, 0, 0], 0.01).sort()).toEqual([0, 1]);
  });
});

describe("hem", () => {
  it("is one closed loop round a patch inside the mesh", () => {
    const { v, q } = grid(6);
    const m = quadMesh(v, q);
    const labels = v.map(([x, y]) => (x >= 2 && x <= 3 && y >= 2 && y <= 3 ? 1 : 0));
    const hm = hem(m, labels);
    expect(hm.loops.length).toBe(1);
    expect(hm.loops[0].closed).toBe(true);
    // Through the edge mid-points round a 2 x 2 vertex patch: 8 segments, 4 of length 1 and 4 diagonals.
    expect(hm.loops[0].segments).toBe(8);
    expect(hm.length).toBeCloseTo(4 + 4 * Math.SQRT1_2, 6);
  });
  it("is open where it runs into the mesh's border, and empty for one label", () => {
    const { v, q } = grid(4);
    const m = quadMesh(v, q);
    const hm = hem(m, v.map(([x]) => (x >= 2 ? 1 : 0)));
    expect(hm.loops.length).toBe(1);
    expect(hm.loops[0].closed).toBe(false);
    expect(hm.length).toBeCloseTo(3, 6);
    expect(hem(m, v.map(() => 1)).loops.length).toBe(0);
  });
  it("bounds", () => {
    expect(bounds([0, 1, 2, -1, 5, 0])).toEqual([[-1, 1, 0], [0, 5, 2]]);
  });
});
