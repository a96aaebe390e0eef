/**
 * A capture's progress in the console: one record per capture job, fed by the station's
 * `capture.progress` events and by the booth status it is polled for (`current`), both made on the
 * station from one report (station.service.booth.capture_progress).  The dial, the bar, the busy
 * line and the job row all read this record, so they cannot disagree; a report older than what is
 * shown (the poll and the event stream arrive in any order) never moves them back.
 *
 * `angle_deg` is the part of the turn the frames read so far cover (the platter may have stopped
 * long before the camera delivers its last frame), `platter_deg` where the platter is.
 */

export interface CaptureProgress {
  job_id: number;
  scan_id: number | null;
  angle_deg: number;
  platter_deg: number;
  degrees: number;
  fraction: number;
  frames: number;
  phase: string;
  message: string;
  /** Browser clock (ms) at the first report of this job. */
  since: number;
  /** The first report that moved the fraction above where it started (browser ms, fraction): the
   * estimate's pace is measured from there, so the turntable's start-up does not count as slow progress. */
  moved: { at: number; fraction: number } | null;
  /** Browser clock (ms) at the newest report that moved it. */
  at: number;
}

/** A report as the station sends it (event data or the booth status's `current`). */
export type ProgressReport = Partial<Omit<CaptureProgress, "since" | "at">> & { job_id: number };

/** The record after a report: a new job starts afresh; for the same job nothing goes back. */
export function mergeProgress(prev: CaptureProgress | null, r: ProgressReport, now: number): CaptureProgress {
  const num = (v: unknown, d: number) => (Number.isFinite(Number(v)) && v !== null && v !== undefined ? Number(v) : d);
  if (!prev || prev.job_id !== r.job_id) {
    return {
      job_id: r.job_id, scan_id: r.scan_id ?? null, angle_deg: num(r.angle_deg, 0), platter_deg: num(r.platter_deg, num(r.angle_deg, 0)),
      degrees: num(r.degrees, 360), fraction: Math.min(1, num(r.fraction, 0)), frames: num(r.frames, 0), phase: r.phase ?? "starting",
      message: r.message ?? "", since: now, at: now, moved: null,
    };
  }
  const fraction = Math.min(1, num(r.fraction, 0));
  const frames = num(r.frames, 0);
  if (fraction < prev.fraction || frames < prev.frames || (fraction === prev.fraction && frames === prev.frames && (r.phase ?? prev.phase) === prev.phase)) {
    // Older (or no newer) than what is shown: only a later phase name may come through.
    return prev;
  }
  return {
    ...prev, scan_id: r.scan_id ?? prev.scan_id, fraction, frames, angle_deg: Math.max(prev.angle_deg, num(r.angle_deg, prev.angle_deg)),
    platter_deg: Math.max(prev.platter_deg, num(r.platter_deg, prev.platter_deg)), degrees: num(r.degrees, prev.degrees),
    phase: r.phase ?? prev.phase, message: r.message ?? prev.message, at: now,
    moved: prev.moved ?? (fraction > prev.fraction ? { at: now, fraction } : null),
  };
}

/** The capture finished: the whole turn is covered. */
export function completeProgress(p: CaptureProgress, now: number): CaptureProgress {
  return { ...p, fraction: 1, angle_deg: p.degrees, phase: "written", at: now };
}

/** Seconds still to go, from the pace since the fraction first moved (as the station estimates
 * every job's: station.service.estimate); null until that pace is known (2 % and 1 s past it). */
export function secondsLeft(p: CaptureProgress, now: number): number | null {
  if (!p.moved || p.fraction >= 1) return null;
  const elapsed = (now - p.moved.at) / 1000;
  const done = p.fraction - p.moved.fraction;
  if (done < 0.02 || elapsed < 1) return null;
  return Math.max(0, (elapsed * (1 - p.fraction)) / done);
}

/** "about 40 s left", "about 2 min left". */
export function fmtLeft(s: number | null): string {
  if (s === null) return "";
  if (s < 10) return "a few seconds left";
  if (s < 90) return `about ${Math.round(s / 5) * 5} s left`;
  return `about ${Math.round(s / 60)} min left`;
}

/** The line under the bar: what the booth is doing, in the operator's words. */
export function phaseText(p: CaptureProgress): string {
  const of = `${Math.round(p.degrees)}°`;
  const n = `${p.frames} frame${p.frames === 1 ? "" : "s"}`;
  switch (p.phase) {
    case "starting":
      return "Starting the turntable…";
    case "turning":
      return `Turning: ${p.angle_deg.toFixed(0)}° of ${of} captured, ${n}. The subject stays still.`;
    case "written":
      return "Rotation captured; fusion follows in the job queue.";
    default:
      // The platter has stopped; the frames it took during the turn are still coming in.
      return `Platter stopped at ${p.platter_deg.toFixed(0)}°; receiving the frames taken during the turn: ${p.angle_deg.toFixed(0)}° of ${of}, ${n}. The subject stays still until this ends.`;
  }
}

// --- every other job: the station's own estimate ------------------------------------------------------

/** What a job's progress line needs of it (the station's job record). */
export interface JobFigures {
  state: string;
  progress: number;
  /** The station's estimate (station.service.estimate: the pace of the job's own progress), seconds, when it answered. */
  seconds_left?: number | null;
}

/**
 * A running job's time left: the station's `seconds_left`, counted down from `receivedMs` (the
 * browser clock when that figure arrived) to `nowMs`; null while the station has no estimate yet
 * (the pace is not known) and for a job that is not running.
 */
export function jobSecondsLeft(j: JobFigures, receivedMs: number, nowMs: number): number | null {
  if (j.state !== "running" || j.seconds_left === null || j.seconds_left === undefined) return null;
  return Math.max(0, j.seconds_left - Math.max(0, nowMs - receivedMs) / 1000);
}

/** "42 %" (never 100 % before the job is done). */
export function percentText(fraction: number): string {
  return `${Math.floor(100 * Math.min(1, Math.max(0, fraction)))} %`;
}

/** A running job's progress in words: "42 %, about 20 s left", or "…, estimating the time left" until the pace is known. */
export function jobProgressText(fraction: number, left: number | null): string {
  return `${percentText(fraction)}, ${left === null ? "estimating the time left…" : fmtLeft(left)}`;
}
