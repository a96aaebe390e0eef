/**
 * Colour maps for per-vertex scalars (fit residual, clearance): values to RGB in 0..1.
 *
 * `sequential` (viridis-like, for magnitudes: 0 = dark blue, high = yellow) and `diverging`
 * (blue - white - red around a centre, for signed distances: a clearance below zero is a
 * penetration).  Values outside [min, max] are clamped; NaN is grey.
 */

export type MapName = "sequential" | "diverging";

// Viridis, sampled at 9 stops.
const VIRIDIS: [number, number, number][] = [
  [0.267, 0.005, 0.329], [0.283, 0.141, 0.458], [0.254, 0.265, 0.53], [0.207, 0.372, 0.553], [0.164, 0.471, 0.558],
  [0.128, 0.567, 0.551], [0.135, 0.659, 0.518], [0.478, 0.821, 0.318], [0.993, 0.906, 0.144],
];
// Blue, white, red.
const DIVERGING: [number, number, number][] = [[0.23, 0.3, 0.75], [0.55, 0.69, 0.99], [0.95, 0.95, 0.95], [0.96, 0.6, 0.48], [0.71, 0.02, 0.15]];

const NAN_RGB: [number, number, number] = [0.5, 0.5, 0.5];

function sample(stops: [number, number, number][], t: number): [number, number, number] {
  const x = Math.min(1, Math.max(0, t)) * (stops.length - 1);
  const i = Math.min(stops.length - 2, Math.floor(x));
  const f = x - i;
  const a = stops[i], b = stops[i + 1];
  return [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + (b[2] - a[2]) * f];
}

/** RGB (0..1) of one value. */
export function colour(value: number, min: number, max: number, map: MapName = "sequential"): [number, number, number] {
  if (!Number.isFinite(value)) return NAN_RGB;
  if (map === "diverging") {
    // Symmetric about zero when the range straddles it, so white means exactly 0.
    const m = Math.max(Math.abs(min), Math.abs(max)) || 1;
    return sample(DIVERGING, 0.5 + value / (2 * m));
  }
  const span = max - min;
  return sample(VIRIDIS, span > 0 ? (value - min) / span : 0);
}

/** (3V) float32 colours of `values`. */
export function colours(values: ArrayLike<number>, min: number, max: number, map: MapName = "sequential"): Float32Array {
  const out = new Float32Array(values.length * 3);
  for (let i = 0; i < values.length; i++) {
    const c = colour(values[i], min, max, map);
    out[3 * i] = c[0];
    out[3 * i + 1] = c[1];
    out[3 * i + 2] = c[2];
  }
  return out;
}

/** The `p`-th percentile (0..100) of the finite values (linear interpolation); NaN when there are none. */
export function percentile(values: ArrayLike<number>, p: number): number {
  const v = Array.from(values).filter(Number.isFinite).sort((a, b) => a - b);
  if (!v.length) return NaN;
  const x = (Math.min(100, Math.max(0, p)) / 100) * (v.length - 1);
  const i = Math.floor(x);
  return i + 1 < v.length ? v[i] + (v[i + 1] - v[i]) * (x - i) : v[i];
}

/** A range that ignores outliers: [2nd, 98th] percentile (a flat field gives [v, v + 1e-9]). */
export function robustRange(values: ArrayLike<number>): [number, number] {
  const lo = percentile(values, 2), hi = percentile(values, 98);
  if (!Number.isFinite(lo)) return [0, 1];
  return hi > lo ? [lo, hi] : [lo, lo + 1e-9];
}

/** CSS `linear-gradient` stops of a map, for a legend bar. */
export function gradientCss(map: MapName): string {
  const stops = map === "diverging" ? DIVERGING : VIRIDIS;
  return `linear-gradient(to right, ${stops.map((c, i) => `rgb(${c.map((x) => Math.round(x * 255)).join(",")}) ${((100 * i) / (stops.length - 1)).toFixed(0)}%`).join(", ")})`;
}
