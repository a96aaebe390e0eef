import { describe, expect, it } from "vitest";
import { pointsToMesh, pointTriangleDistance2 } from "../src/distance";

describe("point to triangle", () => {
  const a = [0, 0, 0], b = [1, 0, 0], c = [0, 1, 0];
  it("is the distance to the face, an edge or a corner", () => {
    expect(pointTriangleDistance2([0.2, 0.2, 0.5], a, b, c)).toBeCloseTo(0.25);
    expect(pointTriangleDistance2([0.5, -1, 0], a, b, c)).toBeCloseTo(1);
    expect(pointTriangleDistance2([2, 0, 0], a, b, c)).toBeCloseTo(1);
    expect(pointTriangleDistance2([1, 1, 0], a, b, c)).toBeCloseTo(0.5);
  });
});

describe("points to mesh", () => {
  it("matches brute force on a bumpy sheet", () => {
    const n = 20, pos: number[] = [], tri: number[] = [];
    for (let j = 0; j < n; j++) for (let i = 0; i < n; i++) pos.push(i * 0.05, j * 0.05, 0.02 * Math.sin(i) * Math.cos(j));
    for (let j = 0; j < n - 1; j++) for (let i = 0; i < n - 1; i++) {
      const v = j * n + i;
      tri.push(v, v + 1, v + n + 1, v, v + n + 1, v + n);
    }
    const pts: number[] = [];
    let s = 1;
    const rnd = () => ((s = (s * 16807) % 2147483647) / 2147483647);
    for (let k = 0; k < 60; k++) pts.push(rnd() * 1.4 - 0.2, rnd() * 1.4 - 0.2, rnd() * 0.6 - 0.3);
    const got = pointsToMesh(pts, pos, tri);
    for (let k = 0; k < 60; k++) {
      let best = Infinity;
      for (let t = 0; t < tri.length; t += 3) {
        const at = (v: number) => pos.slice(3 * v, 3 * v + 3);
        best = Math.min(best, pointTriangleDistance2(pts.slice(3 * k, 3 * k + 3), at(tri[t]), at(tri[t + 1]), at(tri[t + 2])));
      }
      expect(got[k]).toBeCloseTo(Math.sqrt(best), 5);
    }
    const capped = pointsToMesh(pts, pos, tri, 0.1);
    for (let k = 0; k < 60; k++) expect(capped[k]).toBeCloseTo(Math.min(got[k], 0.1), 5);
    expect(pointsToMesh([5, 5, 5], pos, tri, 0.5)[0]).toBe(0.5);
  });
});
