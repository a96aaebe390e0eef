/** The garment types the station knows, innermost first (pipeline.synth.garments.CATALOGUE). */
export const GARMENTS = ["tshirt", "longsleeve", "shorts", "trousers", "skirt", "dress", "coat"] as const;

const NAMES: Record<string, string> = {
  tshirt: "T-shirt",
  longsleeve: "Long-sleeve shirt",
  shorts: "Shorts",
  trousers: "Trousers",
  skirt: "Skirt",
  dress: "Dress",
  coat: "Coat",
};

export function garmentName(g: string | null | undefined): string {
  if (!g) return "naked";
  return NAMES[g] ?? g;
}

/** "Layer 0 (naked)", "Layer 2 (trousers)". */
export function layerName(layer: number, garment: string | null | undefined): string {
  return layer === 0 ? "Layer 0 (naked)" : `Layer ${layer} (${garmentName(garment)})`;
}
