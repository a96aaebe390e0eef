import { describe, expect, it } from "vitest";
import { SharedClock, clockText, frameAt, layerOfNode, percent, timeOf } from "../src/clock";

describe("frames and times", () => {
  it("maps time to the nearest frame and back, clamped to the bake", () => {
    expect(frameAt(0, 30, 31)).toBe(0);
    expect(frameAt(0.4, 30, 31)).toBe(12);
    expect(frameAt(0.4 + 0.4 / 30, 30, 31)).toBe(12); // under half a frame later: still 12
    expect(frameAt(0.4 + 0.6 / 30, 30, 31)).toBe(13);
    expect(frameAt(5, 30, 31)).toBe(30);
    expect(frameAt(-1, 30, 31)).toBe(0);
    expect(frameAt(Number.NaN, 30, 31)).toBe(0);
    expect(timeOf(12, 30, 31)).toBeCloseTo(0.4, 12);
    expect(timeOf(99, 30, 31)).toBeCloseTo(1.0, 12);
    for (let f = 0; f < 31; f++) expect(frameAt(timeOf(f, 30, 31), 30, 31)).toBe(f);
  });

  it("formats the counter", () => {
    expect(clockText(12, 31, 30)).toBe("frame 12 / 30 · 0.40 s / 1.00 s");
    expect(clockText(0, 1, 30)).toBe("frame 0 / 0 · 0.00 s / 0.00 s");
  });
});

describe("SharedClock", () => {
  it("plays from the wall clock, loops with every frame held 1/fps", () => {
    const c = new SharedClock(30, 31);
    expect(c.duration).toBeCloseTo(1, 12);
    expect(c.period).toBeCloseTo(31 / 30, 12);
    c.play(1000);
    expect(c.tick(1500)).toBeCloseTo(0.5, 9);
    expect(c.frame).toBe(15);
    c.tick(2000); // t = 1.0: the last frame, held
    expect(c.frame).toBe(30);
    expect(c.poseTime).toBeCloseTo(1, 9);
    c.tick(2000 + 1000 / 30 + 1); // one frame interval later: round again
    expect(c.frame).toBe(0);
    expect(c.playing).toBe(true);
  });

  it("pauses where it is, and a seek moves every view to one frame", () => {
    const c = new SharedClock(30, 31);
    c.play(0);
    c.pause(300);
    expect(c.playing).toBe(false);
    expect(c.frame).toBe(9);
    c.tick(10_000); // paused: time stands still
    expect(c.frame).toBe(9);
    c.seekFrame(20);
    expect(c.time).toBeCloseTo(20 / 30, 12);
    c.seekFrame(500);
    expect(c.frame).toBe(30);
    c.step(1); // wraps round when looping
    expect(c.frame).toBe(0);
    c.step(-1);
    expect(c.frame).toBe(30);
    c.loop = false;
    c.step(1);
    expect(c.frame).toBe(30);
  });

  it("stops at the end without looping, and plays again from the start", () => {
    const c = new SharedClock(10, 11);
    c.loop = false;
    c.speed = 2;
    c.play(0);
    c.tick(400);
    expect(c.frame).toBe(8);
    c.tick(1000);
    expect(c.playing).toBe(false);
    expect(c.frame).toBe(10);
    c.play(5000);
    expect(c.frame).toBe(0);
  });

  it("refuses a clock without frames", () => {
    expect(() => new SharedClock(30, 0)).toThrow(RangeError);
    expect(() => new SharedClock(0, 10)).toThrow(RangeError);
  });
});

describe("layers of an exported animation", () => {
  it("names the body and each garment layer from the glTF nodes", () => {
    expect(layerOfNode("body")).toEqual({ id: "body", label: "Body", index: 0 });
    expect(layerOfNode("layer_2_skirt")).toEqual({ id: "layer_2_skirt", label: "Layer 2 (Skirt)", index: 2 });
    expect(layerOfNode("layer_1_tshirt")?.label).toBe("Layer 1 (T-shirt)");
    expect(layerOfNode("pelvis")).toBeNull();
    expect(layerOfNode("layer_x_coat")).toBeNull();
  });

  it("formats fractions", () => {
    expect(percent(0.0042)).toBe("0.42%");
    expect(percent(0.052)).toBe("5.2%");
    expect(percent(0.5)).toBe("50%");
    expect(percent(undefined)).toBe("–");
  });
});
