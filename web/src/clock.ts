/**
 * The one clock the animation preview's views play from, and the mapping between time, frame
 * numbers and the scrub slider.  Pure (no DOM, no three.js): the page feeds it `performance.now()`
 * (milliseconds) and sets every view's AnimationMixer to the time it reads, so the LBS, physics
 * and blend views always show the same frame.
 *
 * Frames: a bake of F frames at `fps` frames per second has frame f at t = f / fps, f = 0..F-1;
 * the clip lasts (F - 1) / fps seconds (the time of its last frame, what the glTF's keyframes
 * span).  Looping plays each frame for 1 / fps: the period is F / fps, the last frame is held for
 * one frame interval before frame 0 comes round again.
 */

import { layerName } from "./garments";

/** The frame shown at time `t` (seconds): the nearest one, clamped to 0..frames-1. */
export function frameAt(t: number, fps: number, frames: number): number {
  if (!(frames > 0) || !(fps > 0) || !Number.isFinite(t)) return 0;
  return Math.min(frames - 1, Math.max(0, Math.round(t * fps)));
}

/** The time of frame `f` (clamped to the bake), seconds. */
export function timeOf(f: number, fps: number, frames: number): number {
  if (!(frames > 0) || !(fps > 0)) return 0;
  return Math.min(frames - 1, Math.max(0, Math.round(f))) / fps;
}

export class SharedClock {
  /** Seconds into the clip (0 .. period). */
  time = 0;
  playing = false;
  loop = true;
  /** Clip seconds per real second. */
  speed = 1;
  private last: number | null = null;

  constructor(readonly fps: number, readonly frames: number) {
    if (!(fps > 0) || !Number.isInteger(frames) || frames < 1) throw new RangeError(`a clock needs fps > 0 and frames >= 1 (got ${fps}, ${frames})`);
  }

  /** Time of the last frame, seconds. */
  get duration(): number {
    return (this.frames - 1) / this.fps;
  }

  /** One loop: every frame for 1 / fps. */
  get period(): number {
    return this.frames / this.fps;
  }

  get frame(): number {
    return frameAt(this.time, this.fps, this.frames);
  }

  /** The time to pose the views at: the clock's time, never past the last keyframe. */
  get poseTime(): number {
    return Math.min(this.time, this.duration);
  }

  /** Start (again from frame 0 when a clip that does not loop has reached its end). */
  play(now: number): void {
    if (!this.loop && this.frame >= this.frames - 1) this.time = 0;
    this.playing = true;
    this.last = now;
  }

  pause(now: number): void {
    this.tick(now);
    this.playing = false;
    this.last = null;
  }

  toggle(now: number): void {
    if (this.playing) this.pause(now);
    else this.play(now);
  }

  /** Advance to `now` (ms) while playing; returns the time. */
  tick(now: number): number {
    if (!this.playing || this.last === null) return this.time;
    const dt = Math.max(0, (now - this.last) / 1000) * this.speed;
    this.last = now;
    let t = this.time + dt;
    if (t >= this.period) {
      if (this.loop) t %= this.period;
      else {
        t = this.duration;
        this.playing = false;
        this.last = null;
      }
    }
    this.time = t;
    return t;
  }

  /** Show frame `f` (clamped); playback, if on, carries on from there. */
  seekFrame(f: number): void {
    this.time = timeOf(f, this.fps, this.frames);
  }

  /** Move by `df` frames, wrapping round when looping. */
  step(df: number): void {
    let f = this.frame + Math.round(df);
    if (this.loop) f = ((f % this.frames) + this.frames) % this.frames;
    this.seekFrame(f);
  }
}

/** "frame 12 / 30 · 0.40 s / 1.00 s": the frame (of frames - 1) and the time (of the duration). */
export function clockText(frame: number, frames: number, fps: number): string {
  const last = Math.max(0, frames - 1);
  return `frame ${frame} / ${last} · ${(frame / fps).toFixed(2)} s / ${(last / fps).toFixed(2)} s`;
}

/** A layer of an exported animation, from its glTF node name: `body`, or `layer_K_TYPE`. */
export interface AnimLayer {
  id: string;
  label: string;
  /** 0 = the body, K = garment layer K (innermost 1). */
  index: number;
}

export function layerOfNode(name: string): AnimLayer | null {
  if (name === "body") return { id: "body", label: "Body", index: 0 };
  const m = /^layer_(\d+)_([A-Za-z0-9_-]+)$/.exec(name);
  if (!m) return null;
  return { id: name, label: layerName(Number(m[1]), m[2]), index: Number(m[1]) };
}

/** A fraction as a percentage with a sensible number of decimals ("0.42%", "12%"). */
export function percent(x: number | null | undefined): string {
  if (x === null || x === undefined || !Number.isFinite(x)) return "–";
  const p = 100 * x;
  return `${p < 1 ? p.toFixed(2) : p < 10 ? p.toFixed(1) : p.toFixed(0)}%`;
}
