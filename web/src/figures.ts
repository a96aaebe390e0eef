/** Figures the station reports, as sentences a reader understands: a name, a value and its unit. */

const pct = (n: number, of: number) => `${((100 * n) / Math.max(of, 1)).toFixed(1)} %`;

/**
 * The station's summary figures as sentences with units (its keys name the unit: `_mm`, a
 * `_vertices` count, a fraction `within_10mm`); the median and 95th percentile are on the line
 * above already.  `n`: the mesh's vertex count.
 */
export function summaryLines(summary: Record<string, unknown>, n: number): string[] {
  const out: string[] = [];
  const num = (k: string) => (typeof summary[k] === "number" ? (summary[k] as number) : null);
  const within = num("within_10mm");
  if (within !== null) out.push(`Within 10 mm of the scan: ${(100 * within).toFixed(1)} % of the ${n.toLocaleString()} body vertices.`);
  const inside = num("inside_vertices");
  if (inside !== null) out.push(`Inside the layer below: ${Math.round(inside).toLocaleString()} of ${n.toLocaleString()} vertices (${pct(inside, n)}).`);
  const thin = num("below_thickness_vertices"), t = num("thickness_mm");
  if (thin !== null) out.push(`Closer to it than the layer's thickness${t !== null ? ` (${t.toFixed(1)} mm)` : ""}: ${Math.round(thin).toLocaleString()} vertices (${pct(thin, n)}); the layering (Eq. 7) pushes these out.`);
  const searched = num("searched_up_to_mm");
  if (searched !== null) out.push(`Distances searched up to ${searched.toFixed(0)} mm (farther ones shown as ${searched.toFixed(0)} mm).`);
  const shown = new Set(["within_10mm", "inside_vertices", "below_thickness_vertices", "thickness_mm", "searched_up_to_mm", "median_mm", "p95_mm"]);
  for (const [k, v] of Object.entries(summary)) {
    if (shown.has(k) || typeof v !== "number") continue;
    const m = k.match(/^(.*)_(mm|m|deg|s|vertices)$/);
    const unit = m ? { mm: " mm", m: " m", deg: "°", s: " s", vertices: " vertices" }[m[2]]! : "";
    const name = (m ? m[1] : k).replace(/_/g, " ");
    out.push(`${name[0].toUpperCase()}${name.slice(1)}: ${m?.[2] === "vertices" ? Math.round(v).toLocaleString() : v.toFixed(2)}${unit}.`);
  }
  return out;
}
