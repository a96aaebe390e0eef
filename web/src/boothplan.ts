/** What the console checks before it asks the station to scan: a plan the booth can scan, a re-scan that undoes an approval. */

import type { LayerSummary } from "./api";

/** A layer as GET /sessions/{id} gives it: why an approved layer went back to review, when it did. */
export type Layer = LayerSummary & { reopened?: string | null };

/**
 * Why a plan cannot be scanned on this booth (its virtual subject wears `worn`, innermost first:
 * the scan of layer K shows its first K), or null; the station refuses the same plan with the same
 * reason (station.service.booth.Booth.plan_refusal), this says it before asking.
 */
export function planRefusal(worn: string[] | null | undefined, garments: string[]): string | null {
  if (!worn) return null;
  for (let k = 1; k <= garments.length; k++) {
    const g = garments[k - 1];
    if (k > worn.length) return `layer ${k} (${g}): the virtual subject cannot wear it, it wears ${worn.length} garment(s) (${worn.join(", ") || "none"}, innermost first): plan at most those`;
    if (g !== worn[k - 1]) return `layer ${k} (${g}): the virtual subject wears a ${worn[k - 1]} as layer ${k}; plan ${worn.slice(0, k).join(", ")} (innermost first) or a prefix of it`;
  }
  return null;
}

/** What a new scan of `layer` undoes, for the confirmation; null when nothing approved is touched. */
export function rescanWarning(layers: Layer[], layer: number, hasCharacter: boolean): string | null {
  const self = layers.find((l) => l.layer === layer);
  const above = layers.filter((l) => l.layer > layer && l.state === "approved").map((l) => l.layer);
  if (self?.state !== "approved" && !above.length) return null;
  const parts = [self?.state === "approved" ? `Layer ${layer} is approved; the new scan is a new version that needs a review and an approval again.` : `Layer ${layer} gets a new version.`];
  if (above.length) parts.push(`Approved layer${above.length > 1 ? "s" : ""} ${above.join(", ")} above ${above.length > 1 ? "are" : "is"} extracted again over it and go${above.length > 1 ? "" : "es"} back to review.`);
  if (hasCharacter) parts.push("The dressed character is out of date until they are approved again; then it is made again.");
  return parts.join(" ");
}
