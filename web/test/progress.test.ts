import { describe, expect, it } from "vitest";
import { completeProgress, fmtLeft, mergeProgress, phaseText, secondsLeft } from "../src/progress";
import { adviceFor } from "../src/advice";
import { entryOrder } from "../src/layerview";
import { planRefusal, rescanWarning } from "../src/boothplan";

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

  it("estimates the time left from the pace so far", () => {
    const p = mergeProgress(null, { job_id: 1, fraction: 0 }, 0);
    expect(secondsLeft({ ...p, fraction: 0.02 }, 10_000)).toBeNull();
    expect(secondsLeft({ ...p, fraction: 0.25 }, 10_000)).toBeCloseTo(30);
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
