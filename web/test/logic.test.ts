import { describe, expect, it } from "vitest";
import { adviceFor } from "../src/advice";
import { colour, percentile, robustRange } from "../src/colormap";
import { comboOf, label, matches } from "../src/shortcuts";

const key = (k: string, mods: Partial<Record<"ctrlKey" | "altKey" | "metaKey" | "shiftKey", boolean>> = {}) => ({ key: k, ctrlKey: false, altKey: false, metaKey: false, shiftKey: false, ...mods });

describe("adviceFor", () => {
  it("names the fault and the next step", () => {
    expect(adviceFor("the turntable did not complete the rotation after 120.0 of 360 degrees: ALARM:1 hard limit").title).toBe("Motor alarm");
    expect(adviceFor("camera lost during the rotation: no frame for 2 s").title).toBe("Camera lost");
    expect(adviceFor("aborted by operator (token 3)").action).toBe("rescan");
    expect(adviceFor("a capture is running (job 4, 30%); wait for it or abort it", 409).action).toBe("abort");
    expect(adviceFor("unknown token", 401).action).toBe("sign-in");
    expect(adviceFor("this needs the operator role", 403).title).toBe("Not allowed");
    expect(adviceFor("x", 0).title).toBe("Station unreachable");
    expect(adviceFor("KeyError: 'faces'", undefined, "job").action).toBe("retry-job");
  });
});

describe("colour maps", () => {
  it("clamps, centres the diverging map on zero, greys NaN", () => {
    expect(colour(-5, 0, 1)).toEqual(colour(0, 0, 1));
    expect(colour(0, -2, 1, "diverging")).toEqual([0.95, 0.95, 0.95]);
    expect(colour(Number.NaN, 0, 1)).toEqual([0.5, 0.5, 0.5]);
    expect(percentile([1, 2, 3, 4, Number.NaN], 50)).toBe(2.5);
    expect(robustRange([2, 2, 2])[1]).toBeGreaterThan(2);
  });
});

describe("shortcuts", () => {
  it("matches combos as people write them", () => {
    expect(matches("Control+z", key("z", { ctrlKey: true }))).toBe(true);
    expect(matches("Control+z", key("Z", { ctrlKey: true, shiftKey: true }))).toBe(false);
    expect(matches("Control+Shift+z,Control+y", key("Z", { ctrlKey: true, shiftKey: true }))).toBe(true);
    expect(matches("?", key("?", { shiftKey: true }))).toBe(true);
    expect(matches("Escape", key("Escape"))).toBe(true);
    expect(comboOf(key("1", { altKey: true }))).toBe("alt+1");
    expect(label("Control+Shift+Enter")).toBe("Ctrl+Shift+Enter");
  });
});
