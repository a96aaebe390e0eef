import { describe, expect, it } from "vitest";
import { completeProgress, fmtLeft, jobProgressText, jobSecondsLeft, mergeProgress, percentText, phaseText, secondsLeft } from "../src/progress";
import { adviceFor } from "../src/advice";
import { entryOrder } from "../src/layerview";
import { planRefusal, rescanWarning } from "../src/boothplan";

describe("every other job's progress", () => {
  it("counts the station's estimate down from when it arrived, and says so in words", () => {
    const j = { state: "running", progress: 0.42, seconds_left: 30 };
    expect(jobSecondsLeft(j, 1000, 1000)).toBe(30);
    expect(jobSecondsLeft(j, 1000, 11_000)).toBe(20);
    expect(jobSecondsLeft(j, 1000, 99_000)).toBe(0); // overdue: never negative
    expect(jobSecondsLeft({ ...j, seconds_left: null }, 0, 0)).toBeNull(); // the pace not known yet
    expect(jobSecondsLeft({ ...j, state: "succeeded" }, 0, 0)).toBeNull();
    expect(jobProgressText(0.42, 20)).toBe("42 %, about 20 s left");
    expect(jobProgressText(0.42, null)).toBe("42 %, estimating the time left…");
    expect(percentText(0.999)).toBe("99 %"); // 100 % only when it is done
    expect(percentText(1)).toBe("100 %");
  });
});

describe("capture progress", () => {
  it("only moves forward for a job, and starts afresh for the next", () => {
    let p = mergeProgress(null, { job_id: 1, phase: "starting" }, 0);
    p = mergeProgress(p, { job_id: 1, angle_deg: 90, fraction: 0.25, frames: 12, phase: "turning", message: "turning" }, 1000);
    const older = mergeProgress(p, { job_id: 1, angle_deg: 45, fraction: 0.125, frames: 6, phase: "turning" }, 1100);
    expect(older).toBe(p); // a poll answered before the newest event: ignored
    p = mergeProgress(p, { job_id: 1, angle_deg: 180, platter_deg: 360, fraction: 0.5, frames: 24, phase: "reading the frames taken during the turn" }, 2000);
    expect([p.angle_deg, p.fraction, p.frames, p.platter_deg]).toEqual([180, 0.5, 24, 360]);
    expect(phaseText(p)).toContain("Platter stopped at 360°");
    expect(completeProgress(p, 3000)).toMatchObject({ fraction: 1, angle_deg: 360, phase: "written" });
    const next = mergeProgress(p, { job_id: 2, phase: "starting" }, 4000);
    expect([next.job_id, next.fraction, next.since]).toEqual([2, 0, 4000]);
  });

  it("estimates the time left from the pace since the turn began to show", () => {
    let p = mergeProgress(null, { job_id: 1, fraction: 0, phase: "starting" }, 0);
    p = mergeProgress(p, { job_id: 1, fraction: 0, phase: "turning" }, 4000);
    expect(secondsLeft(p, 5000)).toBeNull(); // nothing moved yet
    p = mergeProgress(p, { job_id: 1, fraction: 0.05, frames: 2, phase: "turning" }, 5000); // 5 s of start-up: not a pace
    expect(secondsLeft(p, 5500)).toBeNull();
    p = mergeProgress(p, { job_id: 1, fraction: 0.55, frames: 22, phase: "turning" }, 15_000);
    expect(secondsLeft(p, 15_000)).toBeCloseTo((10 * 0.45) / 0.5); // 9 s, not 15 * 0.45 / 0.55 from the start
    expect(secondsLeft(completeProgress(p, 16_000), 16_000)).toBeNull();
    expect(fmtLeft(30)).toBe("about 30 s left");
    expect(fmtLeft(200)).toBe("about 3 min left");
  });
});

describe("booth checks", () => {
  it("refuses a plan the virtual subject cannot wear, with the reason", () => {
    expect(planRefusal(["tshirt"], ["tshirt"])).toBeNull();
    expect(planRefusal(null, ["coat"])).toBeNull(); // a real camera: any plan
    expect(planRefusal(["tshirt"], ["tshirt", "coat"])).toContain("layer 2 (coat): the virtual subject cannot wear it");
    expect(planRefusal(["tshirt", "trousers"], ["trousers"])).toContain("wears a tshirt as layer 1");
    // Said as a change of plan, not as "wait for the subject to be built".
    expect(adviceFor(`This booth cannot scan that plan: ${planRefusal(["tshirt"], ["tshirt", "coat"])}.`).title).toBe("Not wearable on this booth");
    expect(adviceFor("the virtual subject is still being built", 503).title).toBe("Virtual subject not ready");
  });

  it("warns before a re-scan undoes an approval", () => {
    const l = (layer: number, state: string) => ({ layer, state }) as never;
    expect(rescanWarning([l(0, "ready"), l(1, "in_review")], 0, false)).toBeNull();
    expect(rescanWarning([l(0, "ready"), l(1, "approved")], 0, true)).toContain("Approved layer 1 above is extracted again");
    expect(rescanWarning([l(0, "ready"), l(1, "approved")], 1, false)).toContain("Layer 1 is approved");
  });

  it("lists the meshes in layer order", () => {
    const ids = ["layer-1-garment", "live", "layer-0-body", "layer-1-scan", "layer-0-scan"];
    expect([...ids].sort((a, b) => entryOrder(a) - entryOrder(b))).toEqual(["layer-0-scan", "layer-0-body", "layer-1-scan", "layer-1-garment", "live"]);
  });
});
