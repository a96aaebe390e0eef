import { describe, expect, it } from "vitest";
import { brushRadius, LabelEditor } from "../src/paint";

describe("LabelEditor", () => {
  it("paints a stroke and undoes and redoes it exactly", () => {
    const e = new LabelEditor([1, 1, 0, 0, 1]);
    e.begin(0);
    expect(e.paint([0, 1, 2])).toEqual([0, 1]); // 2 was already 0
    expect(e.paint([1, 4])).toEqual([4]); // 1 is already painted in this stroke
    expect(e.end()).toBe(true);
    expect(Array.from(e.labels)).toEqual([0, 0, 0, 0, 0]);
    expect(e.changedFromBase()).toBe(3);
    expect(e.undo().sort()).toEqual([0, 1, 4]);
    expect(Array.from(e.labels)).toEqual([1, 1, 0, 0, 1]);
    expect(e.dirty).toBe(false);
    expect(e.canRedo).toBe(true);
    e.redo();
    expect(Array.from(e.labels)).toEqual([0, 0, 0, 0, 0]);
    expect(e.canRedo).toBe(false);
  });

  it("restores each vertex's own earlier value across overlapping strokes", () => {
    const e = new LabelEditor([0, 1, 0, 1]);
    e.begin(1);
    e.paint([0, 1, 2]);
    e.end();
    e.begin(0);
    e.paint([2, 3]);
    e.end();
    expect(Array.from(e.labels)).toEqual([1, 1, 0, 0]);
    e.undo();
    expect(Array.from(e.labels)).toEqual([1, 1, 1, 1]);
    e.undo();
    expect(Array.from(e.labels)).toEqual([0, 1, 0, 1]);
    expect(e.undo()).toEqual([]); // nothing left
  });

  it("drops the redo history on a new stroke and ignores strokes that change nothing", () => {
    const e = new LabelEditor([0, 0, 0]);
    e.begin(1);
    e.paint([0]);
    e.end();
    e.undo();
    expect(e.canRedo).toBe(true);
    e.begin(0);
    e.paint([1]); // already 0: no change
    expect(e.end()).toBe(false);
    expect(e.canRedo).toBe(true); // a no-op stroke is not a new edit
    e.begin(1);
    e.paint([2]);
    e.end();
    expect(e.canRedo).toBe(false);
    expect(e.countGarment()).toBe(1);
  });

  it("keeps at most maxUndo strokes", () => {
    const e = new LabelEditor(new Array(10).fill(0), 3);
    for (let i = 0; i < 5; i++) {
      e.begin(1);
      e.paint([i]);
      e.end();
    }
    let n = 0;
    while (e.undo().length) n++;
    expect(n).toBe(3);
    expect(Array.from(e.labels.slice(0, 5))).toEqual([1, 1, 0, 0, 0]);
  });

  it("refuses labels other than 0 and 1 and vertices out of range", () => {
    expect(() => new LabelEditor([0, 2])).toThrow(/labels are 0/);
    const e = new LabelEditor([0, 0]);
    e.begin(1);
    expect(() => e.paint([2])).toThrow(RangeError);
    expect(() => new LabelEditor([0, 1]).paint([0])).toThrow(/begin/);
  });

  it("takes a cancelled stroke back without a trace in the history", () => {
    const e = new LabelEditor([0, 1, 0, 1]);
    e.begin(1);
    e.paint([0]);
    e.end();
    e.begin(0); // a finger that turns out to be the first of a pinch
    e.paint([0, 1, 2]);
    expect(e.cancel().sort()).toEqual([0, 1]);
    expect(Array.from(e.labels)).toEqual([1, 1, 0, 1]);
    expect(e.painting).toBe(false);
    expect(e.undo()).toEqual([0]); // the stroke before it is still the last one
    expect(e.cancel()).toEqual([]);
  });

  it("reset takes a new version and clears the history", () => {
    const e = new LabelEditor([0, 0]);
    e.begin(1);
    e.paint([0]);
    e.end();
    e.reset([1, 1]);
    expect(e.canUndo).toBe(false);
    expect(e.dirty).toBe(false);
    expect(() => e.reset([1])).toThrow(/expected 2/);
  });
});

describe("brushRadius", () => {
  it("scales a pen's radius with pressure, not a mouse's", () => {
    expect(brushRadius(0.04, "mouse", 0.5)).toBe(0.04);
    expect(brushRadius(0.04, "pen", 1)).toBeCloseTo(0.04);
    expect(brushRadius(0.04, "pen", 0)).toBeCloseTo(0.01);
    expect(brushRadius(0.04, "pen", 0.5)).toBeCloseTo(0.025);
    expect(brushRadius(0.04, "pen", Number.NaN)).toBeCloseTo(0.025);
  });
});
