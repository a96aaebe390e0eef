import { describe, expect, it } from "vitest";
import { Capabilities } from "../src/api";
import { summaryLines } from "../src/figures";

describe("summaryLines", () => {
  it("says what each of the station's figures is, with its unit", () => {
    const clearance = summaryLines({ median_mm: 4.2, inside_vertices: 97, below_thickness_vertices: 288, thickness_mm: 1.5 }, 2668);
    expect(clearance).toEqual([
      "Inside the layer below: 97 of 2,668 vertices (3.6 %).",
      "Closer to it than the layer's thickness (1.5 mm): 288 vertices (10.8 %); the layering (Eq. 7) pushes these out.",
    ]);
    expect(summaryLines({ median_mm: 3, p95_mm: 9, within_10mm: 0.887 }, 13718)).toEqual(["Within 10 mm of the scan: 88.7 % of the 13,718 body vertices."]);
    // A figure this page does not know yet: its key's unit, not a bare number.
    expect(summaryLines({ gap_mm: 2.5, loose_vertices: 12 }, 10)).toEqual(["Gap: 2.50 mm.", "Loose: 12 vertices."]);
  });
});

describe("Capabilities.roles", () => {
  it("takes the roles from the OpenAPI document's GET /me", () => {
    const doc = { paths: {}, components: { schemas: { MeOut: { properties: { role: { enum: ["asset", "reviewer", "operator", "admin"] } } } } } };
    expect(new Capabilities(doc).roles).toEqual(["asset", "reviewer", "operator", "admin"]);
    expect(new Capabilities({ paths: {} }).roles).toEqual([]);
  });
});
