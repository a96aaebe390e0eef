"""Cut the new garment out of scan k: template transfer, automatic refinement, hem curves.

Paper Sec. 6.2 labels each scan vertex with the template of the nearest body vertex and has a person
cut along each hem.  Here the cut is automatic: a binary labelling of the scan's vertices (garment k
or not) that minimises, by a graph cut on the scan's edge graph (s-t minimum cut, scipy's max-flow),

    E(l) = sum_i U_i(l_i) + sum_{(i,j) in edges, l_i != l_j} w_ij

with, for vertex i, the log-odds of "garment" L_i = P_i + D_i + C_i (symbols -> names):

- P_i, the template prior (``templates.py``): ``prior_logodds`` per OUT / BAND / CORE;
- D_i, how far the new scan stands out from the previous layer: with o_i the signed distance of
  scan vertex i to the previous surface posed inside scan k (``offset``, positive outside),
  D_i = clip((o_i - b_i - o_0) / s_o, -D_max, D_max): a garment stands out by its thickness plus
  air, the previous layer re-scanned lies on itself up to the drift b_i.  The drift is what the
  articulated ICP cannot undo between two scans: breathing swells the chest and belly by
  millimetres, a slightly different posture bends the torso (a t-shirt stood 3-7 mm off itself
  above new trousers' waistband on one bench subject, enough to be taken for the trousers).  It
  is measured where the new garment cannot be (the template's OUT, where the scan re-scans the
  previous layer; vertices standing out more than ``drift_outlier`` are left out as something new)
  and carried smoothly over the rest (:func:`offset_drift`);
- C_i, colour change: with c_i the scan colour (CIE Lab), c'_i the previous layer's colour at the
  same place and c_g the new garment's colour (the median over vertices the template and the offset
  agree on), C_i = clip((|c_i - c'_i| - |c_i - c_g|) / s_c, -C_max, C_max), |.| the colour
  difference with lightness down-weighted (shading varies, the hue of a cloth does not);
- U_i(garment) = softplus(-L_i), U_i(not) = softplus(L_i);
- w_ij = lambda (l_ij / mean l) exp(-beta |c_i - c_j|^2): cutting an edge costs its length, less
  across a colour change, so the boundary is short and snaps to the hem's colour edge
  (beta = 1 / (2 mean |c_i - c_j|^2), as in GrabCut).

Clean-up, and the hem: the scan's small holes (armpits, under the chin, where no camera looked)
are capped first (:func:`cap_holes`), so they take the label of what surrounds them; after the cut
a morphological opening and closing (``morphology`` rings) removes strips and cracks, the largest
garment piece is kept and the small holes in it are filled; the 0/1 labels are
smoothed over the edge graph (f <- (f + mean of the neighbours' f) / 2, a few times) and the
garment is cut out along the level set f = 1/2, splitting the triangles it crosses
(:func:`cut_along_level`).  The level set of a piecewise-linear function on a surface is a set of
disjoint simple closed curves, so each opening of the garment is one clean closed hem curve that
follows the cut smoothly instead of the triangles' staircase (:func:`hem_loops`).  Where the
scan itself is not a manifold (a few triangles in an armpit) the cut can leave pinholes: loops
shorter than ``min_hem_length`` are capped.

Confidence: the strong evidence alone (D_i + C_i > ``evidence_logodds``) against each type's
template: precision = area(evidence in CORE) / area(evidence in CORE or OUT), recall =
area(evidence in CORE) / area(CORE), score = their harmonic mean.  A garment type whose score is
low (the evidence lies where its template says it cannot be, or is missing where it must be) is
flagged, with the type that fits best.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial

from pipeline.garments.templates import CORE, OUT
from pipeline.layering import Surface


class NoNewGarment(ValueError):
    """The new scan shows nothing that was not there before."""


@dataclasses.dataclass(frozen=True)
class SegmentSettings:
    """Weights of the labelling energy (see the module docstring).

    Attributes:
        prior_logodds: P for OUT, BAND, CORE.
        offset_zero, offset_scale, offset_max: o_0, s_o (metres) and D_max.
        colour_scale, colour_max: s_c (Lab units) and C_max.
        lightness_weight: weight of L* in colour differences.
        smoothness: lambda.
        seed_offset: vertices standing out more than this (and in the template's CORE) give c_g.
        evidence_logodds: D + C above this is strong evidence (confidence, nothing-new check).
        min_hole_area: holes in the garment smaller than this are filled, islands dropped, m^2.
        min_island_area: None: only the largest piece of the labels is kept (the automatic
            labelling's stray islands go); a number: every piece at least this large is kept too
            (a reviewer's painting, where a separate piece is meant), m^2.
        min_garment_area: less strong evidence than this is "no new garment", m^2.
        max_hole_perimeter: scan holes shorter than this round are capped before the cut, metres.
        max_colour_noise: colour is no evidence when the median colour difference between
            neighbouring vertices (of the new scan or the previous layer) is larger, Lab units.
        morphology: rings of the opening and closing after the cut.
        min_hem_length: boundary loops of the cut garment shorter than this are pinholes, capped, metres.
        max_hole_area: a loop whose outside on the scan is a patch smaller than this is a hole, capped, m^2.
        lobe_gap, max_lobe_length: a loop shorter than ``max_lobe_length`` that borders the same
            outside patch as a longer loop and comes within ``lobe_gap`` of it is a lobe of that
            opening, capped, metres.
        hem_smoothing: smoothing passes of the indicator before the level-set cut.
        drift_smoothness, drift_reach, drift_max, drift_outlier: the drift b (:func:`offset_drift`):
            lambda_b, how far (metres) it carries from where it is measured, its bound and the
            offset (metres) above which a vertex is no measurement of it.
    """

    prior_logodds: tuple[float, float, float] = (-5.0, 0.0, 1.5)
    offset_zero: float = 0.0025
    offset_scale: float = 0.001
    offset_max: float = 4.0
    colour_scale: float = 6.0
    colour_max: float = 3.0
    lightness_weight: float = 0.4
    smoothness: float = 1.5
    seed_offset: float = 0.006
    evidence_logodds: float = 2.0
    min_hole_area: float = 0.004
    min_island_area: float | None = None
    min_garment_area: float = 0.02
    max_hole_perimeter: float = 0.5
    max_colour_noise: float = 15.0
    morphology: int = 2
    min_hem_length: float = 0.1
    max_hole_area: float = 0.01
    lobe_gap: float = 0.008
    max_lobe_length: float = 0.25
    hem_smoothing: int = 3
    drift_smoothness: float = 10.0
    drift_reach: float = 0.2
    drift_max: float = 0.006
    drift_outlier: float = 0.012


@dataclasses.dataclass
class GarmentCut:
    """The garment cut out of the scan along a level set.

    Attributes:
        vertices: (M, 3) the garment's vertices: scan vertices inside the cut and points on the
            scan's edges where the level set crosses them.
        faces: (G, 3) int32 triangles, outward like the scan's.
        source_a, source_b: (M,) scan vertex ids and t: (M,) the position along the edge, so any
            per-vertex attribute x of the scan gives the garment's as (1 - t) x_a + t x_b
            (a == b, t = 0 for a scan vertex kept whole).
    """

    vertices: np.ndarray
    faces: np.ndarray
    source_a: np.ndarray
    source_b: np.ndarray
    t: np.ndarray

    def interpolate(self, x: np.ndarray) -> np.ndarray:
        """(M, ...) a per-scan-vertex attribute (N, ...) carried to the garment's vertices (float)."""
        x = np.asarray(x, dtype=np.float64)
        t = self.t.reshape((-1,) + (1,) * (x.ndim - 1))
        return (1.0 - t) * x[self.source_a] + t * x[self.source_b]

    def nearest_source(self) -> np.ndarray:
        """(M,) the scan vertex each garment vertex is closest to along its edge."""
        return np.where(self.t < 0.5, self.source_a, self.source_b)


@dataclasses.dataclass
class Segmentation:
    """The new garment on scan k.

    Attributes:
        labels: (N,) bool per scan vertex: inside the cut (garment).
        face_labels: (F,) bool per scan face: its centre is inside the cut.
        garment: the :class:`GarmentCut`.
        hems: ordered vertex loops (into ``garment.vertices``) of the garment's boundary, longest first.
        offset: (N,) o_i, metres (NaN where the previous surface has no point under it).
        drift: (N,) b_i, metres (:func:`offset_drift`; zeros for a painted labelling).
        logodds: (N,) L_i before the cut; evidence: (N,) D_i + C_i.
        confidence: score of the given type (see the module docstring).
        type_scores: score of every type.
        figures: areas, hem counts, what the clean-up changed.
    """

    labels: np.ndarray
    face_labels: np.ndarray
    garment: GarmentCut
    hems: list[np.ndarray]
    offset: np.ndarray
    drift: np.ndarray
    logodds: np.ndarray
    evidence: np.ndarray
    confidence: float
    type_scores: dict[str, float]
    figures: dict


# ---- colour ----------------------------------------------------------------------------------


def srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) sRGB uint8 or 0-255 floats -> CIE L*a*b* (D65)."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    M = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = lin @ M.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)


def _colour_distance(a: np.ndarray, b: np.ndarray, lightness_weight: float) -> np.ndarray:
    d = a - b
    return np.sqrt((lightness_weight * d[..., 0]) ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)


# ---- mesh helpers ----------------------------------------------------------------------------


def _edge_keys(e: np.ndarray) -> np.ndarray:
    """(E,) int64 key of each undirected edge (a, b): min * M + max.  np.unique on these is many
    times faster than np.unique(axis=0) on the pairs (a lexicographic sort of rows)."""
    e = np.asarray(e, dtype=np.int64)
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    return lo * (int(e.max(initial=0)) + 1) + hi


def edges_of(faces: np.ndarray) -> np.ndarray:
    """(E, 2) unique undirected edges (i < j) of a triangle mesh."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    _, first = np.unique(_edge_keys(e), return_index=True)
    return np.sort(e[first], axis=1)


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(B, 2) edges used by one triangle only, in the direction their triangle runs them.

    The same as :func:`pipeline.layering.boundary_edges`, with 1-D edge keys (its
    ``np.unique(axis=0)`` takes seconds on a 120k-triangle scan).
    """
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    if len(directed) == 0:
        return directed.reshape(0, 2)
    _, inv, count = np.unique(_edge_keys(directed), return_inverse=True, return_counts=True)
    return directed[count[inv] == 1]


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) a third of the area of the faces around each vertex, m^2."""
    fa = face_areas(vertices, faces)
    a = np.zeros(len(vertices))
    for c in range(3):
        np.add.at(a, faces[:, c], fa / 3)
    return a


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    t = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def _components(n: int, edges: np.ndarray, mask: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the vertices in ``mask`` over ``edges``: (count, (n,) label, -1 outside)."""
    keep = mask[edges[:, 0]] & mask[edges[:, 1]]
    e = edges[keep]
    G = scipy.sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, comp = scipy.sparse.csgraph.connected_components(G, directed=False)
    lab = np.full(n, -1)
    if mask.any():
        _, lab[mask] = np.unique(comp[mask], return_inverse=True)
    return int(lab.max() + 1), lab


def cut_along_level(vertices: np.ndarray, faces: np.ndarray, f: np.ndarray, level: float = 0.5) -> GarmentCut:
    """The part of a mesh where the per-vertex function f > level, its triangles split along f = level.

    Each edge (a, b) the level set crosses gets a vertex at t = (level - f_a) / (f_b - f_a); a face
    with one vertex inside keeps the triangle at that corner, a face with two keeps the quad (as two
    triangles); winding is kept.  ``f`` must not equal ``level`` at any vertex.

    Args:
        vertices: (N, 3).  faces: (F, 3).  f: (N,).
    Returns:
        :class:`GarmentCut` (source ids into ``vertices``).
    """
    V, F, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), np.asarray(f, dtype=np.float64)
    inside = f > level
    n_in = inside[F].sum(1)
    kept = np.flatnonzero(inside)
    index = np.full(len(V), -1, dtype=np.int64)
    index[kept] = np.arange(len(kept))
    # crossing edges, one new vertex each
    mixed = F[(n_in == 1) | (n_in == 2)]
    e = np.concatenate([mixed[:, [0, 1]], mixed[:, [1, 2]], mixed[:, [2, 0]]])
    e = e[inside[e[:, 0]] != inside[e[:, 1]]]
    e = np.unique(np.sort(e, axis=1), axis=0)
    key = {(int(a), int(b)): len(kept) + i for i, (a, b) in enumerate(e)}
    t = (level - f[e[:, 0]]) / (f[e[:, 1]] - f[e[:, 0]])

    def cross(a, b):
        return key[(a, b) if a < b else (b, a)]

    out = [index[F[n_in == 3]]]
    tris = []
    for face in F[(n_in == 1) | (n_in == 2)]:
        face = [int(x) for x in face]
        ins = [inside[x] for x in face]
        r = ins.index(True) if sum(ins) == 1 else ins.index(False)  # the odd corner first
        a, b, c = face[r], face[(r + 1) % 3], face[(r + 2) % 3]
        if sum(ins) == 1:  # a inside
            tris.append((index[a], cross(a, b), cross(a, c)))
        else:  # a outside, b and c inside
            p, q = cross(a, b), cross(a, c)
            tris.append((p, index[b], index[c]))
            tris.append((p, index[c], q))
    if tris:
        out.append(np.array(tris, dtype=np.int64))
    G = np.concatenate(out).astype(np.int32) if out else np.zeros((0, 3), np.int32)
    a_src = np.r_[kept, e[:, 0]]
    b_src = np.r_[kept, e[:, 1]]
    tt = np.r_[np.zeros(len(kept)), t]
    pos = (1 - tt)[:, None] * V[a_src] + tt[:, None] * V[b_src]
    return GarmentCut(pos, G, a_src.astype(np.int64), b_src.astype(np.int64), tt)


def hem_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops of a triangle set as ordered vertex ids, longest first.

    Each boundary edge is followed in the direction its face runs it; at a vertex with several
    outgoing boundary edges (a pinch), the loop takes the one that turns most tightly, so a pinched
    boundary still splits into closed loops; :func:`simple_loops` tells whether every loop is simple.
    """
    b = boundary_edges(faces)
    if len(b) == 0:
        return []
    out: dict[int, list[int]] = {}
    for a, c in b:
        out.setdefault(int(a), []).append(int(c))
    used: set[tuple[int, int]] = set()
    loops = []
    for a0, c0 in b:
        a0, c0 = int(a0), int(c0)
        if (a0, c0) in used:
            continue
        loop = [a0]
        used.add((a0, c0))
        v = c0
        while v != a0:
            loop.append(v)
            nxt = [w for w in out.get(v, []) if (v, w) not in used]
            if not nxt:
                break
            w = nxt[0]
            used.add((v, w))
            v = w
        if len(loop) >= 3:
            loops.append(np.array(loop))
    loops.sort(key=len, reverse=True)
    return loops


def cap_loop(vertices: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """(L - 2, 3) triangles closing a boundary loop, by ear clipping with the shortest diagonal first.

    The loop runs its edges as their faces do; the cap runs them the other way.  A fan from one
    vertex over a loop that is not flat (a hole in an armpit) makes long slivers folded over each
    other, faces pointing into the body, so that a layer stacked over them is "inside" there (a
    long-sleeve vertex over a t-shirt's shoulder on the bench); cutting off, each time, the corner
    whose closing edge is shortest keeps the cap's triangles short and following the rim.
    """
    P = np.asarray(vertices, dtype=np.float64)
    ring = [int(x) for x in loop]
    tris = []
    while len(ring) > 3:
        r = np.asarray(ring)
        diag = np.linalg.norm(P[np.roll(r, 1)] - P[np.roll(r, -1)], axis=1)
        i = int(np.argmin(diag))
        a, b, c = ring[i - 1], ring[i], ring[(i + 1) % len(ring)]
        tris.append((c, b, a))
        del ring[i]
    tris.append((ring[2], ring[1], ring[0]))
    return np.asarray(tris, dtype=np.int64)


def cap_holes(vertices: np.ndarray, faces: np.ndarray, max_perimeter: float) -> tuple[np.ndarray, np.ndarray]:
    """Close each boundary loop shorter than ``max_perimeter`` round (:func:`cap_loop`).

    A fused scan has small holes where no camera looked (armpits, under the chin); capped, they
    take the label of what surrounds them instead of breaking a hem.  No vertex is added (a
    centroid can lie far off the surface when the loop is not flat), so the vertices are the
    input's; the faces gain the caps, appended.  Returns (vertices, faces).
    """
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    caps = []
    for loop in hem_loops(F):
        p = V[loop]
        if len(loop) < 3 or np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1).sum() > max_perimeter:
            continue
        caps.append(cap_loop(V, loop))
    if not caps:
        return V, F
    return V, np.concatenate([F, *caps])


def simple_loops(loops: list[np.ndarray]) -> bool:
    """True when no vertex appears twice in the loops (each is a simple closed curve, none touch)."""
    allv = np.concatenate(loops) if loops else np.zeros(0, int)
    return len(np.unique(allv)) == len(allv)


# ---- the cut ---------------------------------------------------------------------------------


def _softplus(x: np.ndarray) -> np.ndarray:
    return np.logaddexp(0.0, x)


def graph_cut(
    cost_fg: np.ndarray, cost_bg: np.ndarray, edges: np.ndarray, weights: np.ndarray, scale: float = 100.0
) -> np.ndarray:
    """Minimum of sum_i U_i(l_i) + sum_{edges cut} w_ij over binary labels, by an s-t minimum cut.

    Args:
        cost_fg: (N,) cost of labelling i foreground.  cost_bg: (N,) of background.  Both >= 0.
        edges: (E, 2) undirected vertex pairs.  weights: (E,) >= 0 cost of cutting each.
        scale: costs are rounded to integers after multiplying by this (the solver's capacities).
    Returns:
        (N,) bool, True = foreground (the source side of the minimum cut).
    """
    N = len(cost_fg)
    s, t = N, N + 1
    cf = np.round(np.asarray(cost_fg) * scale).astype(np.int64)
    cb = np.round(np.asarray(cost_bg) * scale).astype(np.int64)
    w = np.round(np.asarray(weights) * scale).astype(np.int64)
    # source -> i carries the cost of i going to the sink side (background), i -> sink the cost of foreground.
    rows = np.concatenate([np.full(N, s), np.arange(N), edges[:, 0], edges[:, 1]])
    cols = np.concatenate([np.arange(N), np.full(N, t), edges[:, 1], edges[:, 0]])
    cap = np.concatenate([cb, cf, w, w])
    keep = cap > 0
    C = scipy.sparse.csr_matrix((cap[keep].astype(np.int32), (rows[keep], cols[keep])), shape=(N + 2, N + 2))
    C.sum_duplicates()
    res = scipy.sparse.csgraph.maximum_flow(C, s, t, method="dinic")
    F = res.flow.tocsr()
    R = (C - F).tocsr()  # residual capacities (reverse edges appear with the flow they carry)
    R.data = np.where(R.data > 0, 1, 0).astype(np.int32)
    R.eliminate_zeros()
    reach = scipy.sparse.csgraph.breadth_first_order(R, s, directed=True, return_predecessors=False)
    fg = np.zeros(N + 2, dtype=bool)
    fg[reach] = True
    return fg[:N]


def offset_drift(
    offset: np.ndarray,
    measured: np.ndarray,
    vertices: np.ndarray,
    edges: np.ndarray,
    settings: SegmentSettings = SegmentSettings(),
) -> np.ndarray:
    """(N,) b, how far the re-scanned previous layer stands off its aligned copy, metres.

    Measured at the vertices in ``measured`` (where the new garment cannot be) whose offset is
    finite and at most ``drift_outlier`` in size, and carried smoothly over the scan: b minimises

        sum_measured (b_i - o_i)^2 + lambda_b sum_edges (b_i - b_j)^2 + mu sum_i b_i^2,

    mu = lambda_b (mean edge length / ``drift_reach``)^2, so b follows the measured drift (smoothed
    over a few edges), fades out over about ``drift_reach`` away from where it was measured and is
    0 where nothing was; clipped to +-``drift_max`` (as are the measurements).

    Args:
        offset: (N,) o_i (NaN where unknown).  measured: (N,) bool.  vertices: (N, 3).  edges: (E, 2).
    """
    import scipy.sparse.linalg

    s = settings
    n = len(offset)
    o = np.asarray(offset, dtype=np.float64)
    use = np.asarray(measured, dtype=bool) & np.isfinite(o) & (np.abs(np.nan_to_num(o)) <= s.drift_outlier)
    if not use.any():
        return np.zeros(n)
    A = scipy.sparse.coo_matrix(
        (np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n)
    ).tocsr()
    L = scipy.sparse.diags(np.asarray(A.sum(1)).ravel()) - A
    mean_edge = float(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1).mean())
    mu = s.drift_smoothness * (mean_edge / s.drift_reach) ** 2
    M = scipy.sparse.diags(use.astype(np.float64) + mu) + s.drift_smoothness * L
    rhs = np.where(use, np.clip(np.nan_to_num(o), -s.drift_max, s.drift_max), 0.0)
    return np.clip(scipy.sparse.linalg.spsolve(M.tocsc(), rhs), -s.drift_max, s.drift_max)


def offsets(scan_vertices: np.ndarray, previous: Surface) -> np.ndarray:
    """(N,) signed distance o_i of scan vertices to the previous surface (positive outside; NaN past its boundary)."""
    return previous.clearance(scan_vertices).distance


def _scores(area: np.ndarray, strong: np.ndarray, templates: dict[str, np.ndarray]) -> dict[str, float]:
    """Per type: harmonic mean of precision and recall of the strong evidence against its template
    (see the module docstring).  A template without a core (``other``) scores half its precision,
    so it never outranks a type that fits."""
    out = {}
    total = float(area[strong].sum())
    for name, tv in templates.items():
        core, outside = tv == CORE, tv == OUT
        e_core = float(area[strong & core].sum())
        e_out = float(area[strong & outside].sum())
        core_area = float(area[core].sum())
        if core_area <= 0:
            out[name] = round(0.5 * (1.0 - e_out / max(total, 1e-12)), 4)
            continue
        p = e_core / max(e_core + e_out, 1e-12)
        r = e_core / core_area
        out[name] = round(2 * p * r / max(p + r, 1e-12), 4)
    return out


def segment_garment(
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray,
    template_values: np.ndarray,
    previous: Surface,
    previous_colors_at: np.ndarray,
    garment: str,
    all_templates: dict[str, np.ndarray] | None = None,
    settings: SegmentSettings = SegmentSettings(),
) -> Segmentation:
    """Label the new garment on scan k (see the module docstring).

    Args:
        vertices: (N, 3) scan k vertices.  faces: (F, 3).  colors: (N, 3) uint8.
        template_values: (N,) the garment type's template transferred to the scan (OUT/BAND/CORE).
        previous: the previous surface posed inside scan k (``Alignment.surface``).
        previous_colors_at: (N, 3) uint8 the previous surface's colour nearest to each scan vertex.
        garment: the type named by the operator (for the figures).
        all_templates: type -> (N,) transferred template of every type, for the confidence
            scores (default: only ``garment``).
    Returns:
        :class:`Segmentation`.
    Raises:
        NoNewGarment: nothing stands out from the previous layer.
    """
    s = settings
    V0 = np.asarray(vertices, dtype=np.float64)
    F0 = np.asarray(faces, dtype=np.int64)
    n0, f0 = len(V0), len(F0)
    V, F = cap_holes(V0, F0, s.max_hole_perimeter)
    src = np.arange(n0)
    colors = np.asarray(colors)
    previous_colors_at = np.asarray(previous_colors_at)
    tv = np.asarray(template_values)
    all_templates = {k: np.asarray(v) for k, v in (all_templates or {}).items()}
    area = vertex_areas(V, F)
    E = edges_of(F)
    o = offsets(V, previous)
    drift = offset_drift(o, tv == OUT, V, E, s)
    o_rel = o - drift  # how far the scan stands out from the previous layer as re-scanned
    D = np.clip((np.nan_to_num(o_rel, nan=s.offset_zero) - s.offset_zero) / s.offset_scale, -s.offset_max, s.offset_max)
    lab = srgb_to_lab(colors)
    lab_prev = srgb_to_lab(previous_colors_at)
    d_prev = _colour_distance(lab, lab_prev, s.lightness_weight)
    # Colour is evidence only where both scans' colours are sound: a fused scan whose colours came
    # out as noise (neighbouring vertices far apart in colour everywhere) gives none.
    noise = max(float(np.median(_colour_distance(lab[E[:, 0]], lab[E[:, 1]], s.lightness_weight))),
                float(np.median(_colour_distance(lab_prev[E[:, 0]], lab_prev[E[:, 1]], s.lightness_weight))))  # fmt: skip
    colour_ok = noise < s.max_colour_noise
    seed = (tv == CORE) & (np.nan_to_num(o_rel, nan=0.0) > s.seed_offset)
    if seed.sum() < 50:
        seed = (tv != OUT) & (np.nan_to_num(o_rel, nan=0.0) > s.seed_offset)
    if colour_ok and seed.sum() >= 50:
        c_g = np.median(lab[seed], axis=0)
        d_g = _colour_distance(lab, c_g, s.lightness_weight)
        C = np.clip((d_prev - d_g) / s.colour_scale, -s.colour_max, s.colour_max)
    else:
        c_g = None
        C = np.zeros(len(V))
    evidence = D + C
    strong = evidence > s.evidence_logodds
    strong_area = float(area[strong & (tv != OUT)].sum())
    if strong_area < s.min_garment_area:
        raise NoNewGarment(
            f"no new garment found: only {strong_area * 1e4:.0f} cm^2 of the scan stands out from the previous layer "
            f"where a {garment} could be (a garment has thousands). Was a garment put on before this scan?"
        )
    P = np.asarray(s.prior_logodds)[tv]
    L = P + evidence
    length = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    dc2 = np.sum((lab[E[:, 0]] - lab[E[:, 1]]) ** 2 * np.array([s.lightness_weight**2, 1.0, 1.0]), axis=1)
    beta = 1.0 / max(2.0 * dc2.mean(), 1e-9) if colour_ok else 0.0
    w = s.smoothness * (length / length.mean()) * np.exp(-beta * dc2)
    fg = graph_cut(_softplus(-L), _softplus(L), E, w)

    inside, face_labels, cut, hems, fig = _cut(V, F, E, n0, f0, src, fg, area, s)
    templates = dict(all_templates) or {garment: tv}
    templates.setdefault(garment, tv)
    scores = _scores(area, strong, templates)
    fig |= {
        "strong_evidence_area_m2": round(strong_area, 4),
        "garment_colour_lab": None if c_g is None else np.round(c_g, 1).tolist(),
        "colour_evidence": bool(c_g is not None),
        "colour_noise": round(noise, 2),
        "cut_changed_vertices_vs_template": int((inside != (tv[:n0] == CORE)).sum()),
        "offset_drift_mm": {
            "median": round(float(np.median(drift) * 1000), 2),
            "max_abs": round(float(np.abs(drift).max() * 1000), 2),
        },
    }
    return Segmentation(
        labels=inside, face_labels=face_labels, garment=cut, hems=hems, offset=o[:n0], drift=drift[:n0], logodds=L[:n0],
        evidence=evidence[:n0], confidence=scores[garment], type_scores=scores, figures=fig,
    )  # fmt: skip


def cut_garment(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, settings: SegmentSettings = SegmentSettings()
) -> Segmentation:
    """The garment from given per-vertex labels (a reviewer's painting): the same clean-up, level-set
    cut and hems as the automatic path, without the opening and closing (the painting is kept as painted).

    Args:
        vertices: (N, 3) scan.  faces: (F, 3).  labels: (N,) bool.
    Returns:
        :class:`Segmentation` with the evidence fields empty (NaN) and confidence 1.
    """
    # A piece painted apart from the rest is kept when it is at least a hole's size: the reviewer
    # meant it (smaller ones are slips of the brush, as holes that small are filled).
    s = dataclasses.replace(
        settings,
        morphology=0,
        min_island_area=settings.min_hole_area if settings.min_island_area is None else settings.min_island_area,
    )
    V0, F0 = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    n0, f0 = len(V0), len(F0)
    V, F = cap_holes(V0, F0, s.max_hole_perimeter)
    src = np.arange(n0)
    fg = np.asarray(labels, dtype=bool)
    inside, face_labels, cut, hems, fig = _cut(V, F, edges_of(F), n0, f0, src, fg, vertex_areas(V, F), s)
    nan = np.full(n0, np.nan)
    return Segmentation(labels=inside, face_labels=face_labels, garment=cut, hems=hems, offset=nan, drift=np.zeros(n0), logodds=nan, evidence=nan,
                        confidence=1.0, type_scores={}, figures=fig)  # fmt: skip


def _cut(V, F, E, n0, f0, src, fg, area, s):
    """Clean-up, level-set cut and hems on the capped scan (see the module docstring)."""
    f, fig = _clean(V, E, fg, area, s)
    cut = cut_along_level(V, F, f)
    # Pinholes the cut leaves where the scan is not a manifold (a few triangles in an armpit) are
    # no openings: capped.  Cap centres carry the attributes of their nearest vertex.
    gf, pinches = _unpinch(cut.faces.astype(np.int64), len(cut.vertices))
    _, gf = cap_holes(cut.vertices, gf, s.min_hem_length)
    # A loop whose outside on the scan is only a small patch (the garment surrounds it) is no
    # opening either: capped.  Nor is a loop with no outside at all, one that runs along scan
    # vertices inside the garment instead of crossing the level set: a hole the scan has in an
    # armpit or the crotch, or one the un-pinching opened there; capped when it is shorter round
    # than the scan holes capped before the cut (longer: where the scan itself ends, e.g. at a
    # coat's hem, which is an opening).
    #
    # A loop that borders the same outside patch as a longer loop and comes within ``lobe_gap`` of
    # it is a lobe of that opening, not an opening of its own: where the scan is not a manifold (a
    # fused hand against a cuff) the level set branches, the un-pinching splits the one hem there
    # into a long loop and a short one beside it (a coat's cuff as 0.62 + 0.14 m on the bench, once
    # the colour edges steered the cut through such a spot).  Capped when shorter than
    # ``max_lobe_length``.  Two true openings never border one patch that close together.
    k, comp = _components(len(V), E, f <= 0.5)
    comp_area = np.bincount(comp[comp >= 0], weights=area[comp >= 0], minlength=max(k, 1))
    loops = hem_loops(gf)
    lengths = [float(np.linalg.norm(cut.vertices[h] - cut.vertices[np.roll(h, -1)], axis=1).sum()) for h in loops]
    outside_of = []
    for loop in loops:
        a, b = cut.source_a[loop], cut.source_b[loop]
        outside = np.where(f[a] <= 0.5, a, b)
        outside_of.append(set(np.unique(comp[outside][comp[outside] >= 0]).tolist()))
    hole = np.zeros(len(loops), dtype=bool)
    for i in range(len(loops)):
        c = outside_of[i]
        hole[i] = comp_area[list(c)].sum() < s.max_hole_area if c else lengths[i] < s.max_hole_perimeter
    openings = np.flatnonzero(~hole)
    lobe, gaps = lobe_loops(
        [cut.vertices[loops[i]] for i in openings], [outside_of[i] for i in openings], s.lobe_gap, s.max_lobe_length
    )
    hole[openings[lobe]] = True
    lobes = [(round(lengths[i], 3), round(float(gaps[n]) * 1000, 1)) for n, i in enumerate(openings) if lobe[n]]
    holes = [cap_loop(cut.vertices, loops[i]) for i in np.flatnonzero(hole)]
    if holes:
        gf = np.concatenate([gf, *holes])
    cut = GarmentCut(cut.vertices, gf.astype(np.int32), src[cut.source_a], src[cut.source_b], cut.t)
    fig["pinch_vertices_removed"] = pinches
    fig["holes_capped"] = len(holes) - len(lobes)
    fig["lobes_capped"] = [{"length_m": a, "gap_mm": b} for a, b in lobes]
    hems = hem_loops(cut.faces)
    fig |= {
        "garment_area_m2": round(float(face_areas(cut.vertices, cut.faces).sum()), 4),
        "hems": len(hems),
        "hem_lengths_m": [
            round(float(np.linalg.norm(cut.vertices[h] - cut.vertices[np.roll(h, -1)], axis=1).sum()), 3) for h in hems
        ],
        "hems_simple": simple_loops(hems),
        "scan_holes_capped": int(len(hem_loops(F[:f0])) - len(hem_loops(F))),
    }
    inside = f > 0.5
    return inside[:n0], f[F[:f0]].mean(1) > 0.5, cut, hems, fig


def lobe_loops(
    loops: list[np.ndarray], outside: list[set], gap: float, max_length: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which boundary loops are lobes of a longer opening, not openings of their own.

    Loop i is a lobe when it is shorter than ``max_length`` and than some loop j that borders one
    of the same outside patches (``outside[i] & outside[j]``) and comes within ``gap`` of it.  On a
    surface without handles each outside patch of a garment has one loop round it; two loops round
    one patch, touching, are one hem the un-pinching split where the scan is not a manifold.

    Args:
        loops: per loop its (L, 3) points, in order.  outside: per loop the ids of the outside
            patches it borders.  gap, max_length: metres.
    Returns:
        (n,) bool lobe, and (n,) the gap to the loop it is a lobe of, metres (inf for the others).
    """
    n = len(loops)
    length = np.array([float(np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1).sum()) for p in loops])
    lobe = np.zeros(n, dtype=bool)
    gaps = np.full(n, np.inf)
    trees = [scipy.spatial.cKDTree(p) for p in loops]
    for i in np.argsort(length):
        if length[i] >= max_length or not outside[i]:
            continue
        for j in range(n):
            if j == i or lobe[j] or length[j] <= length[i] or not (outside[i] & outside[j]):
                continue
            d = float(trees[j].query(loops[i])[0].min())
            if d < gap:
                lobe[i], gaps[i] = True, d
                break
    return lobe, gaps


def _unpinch(faces: np.ndarray, n: int, rounds: int = 30) -> tuple[np.ndarray, int]:
    """Faces without pinches: where the boundary passes a vertex more than once (the scan is not a
    manifold there, or two hems touch), the faces at that vertex go, until no such vertex is left;
    then the largest piece is kept.  Returns the faces and how many pinch vertices were removed."""
    removed = 0
    for _ in range(rounds):
        b = boundary_edges(faces)
        if len(b) == 0:
            break
        out, inn = np.bincount(b[:, 0], minlength=n), np.bincount(b[:, 1], minlength=n)
        pinch = np.flatnonzero(
            (out > 1) | (inn > 1) | (out != inn)
        )  # several loops through it, or faces turned against each other
        if len(pinch) == 0:
            break
        removed += len(pinch)
        faces = faces[~np.isin(faces, pinch).any(1)]
    if len(faces):
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        k, comp = _components(n, e, np.isin(np.arange(n), faces))
        if k > 1:
            sizes = np.bincount(comp[faces[:, 0]], minlength=k)
            faces = faces[comp[faces[:, 0]] == int(np.argmax(sizes))]
    return faces, removed


def _clean(
    V: np.ndarray, E: np.ndarray, fg: np.ndarray, area: np.ndarray, s: SegmentSettings
) -> tuple[np.ndarray, dict]:
    """0/1 labels -> the smoothed indicator f whose level set 1/2 cuts the garment out (see the module docstring)."""
    n = len(V)
    A = scipy.sparse.coo_matrix(
        (np.ones(2 * len(E)), (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(n, n)
    ).tocsr()
    deg = np.maximum(np.asarray(A.sum(1)).ravel(), 1)

    def erode(x):
        return x & ((A @ (~x).astype(np.float64)) == 0)

    def dilate(x):
        return x | ((A @ x.astype(np.float64)) > 0)

    # Morphological opening then closing, ``morphology`` rings each: strips and gaps narrower than
    # that go (a cloth strip bridging an armpit, a crack of skin colour inside a sleeve).
    fg = fg.copy()
    for op in (erode, dilate, dilate, erode):
        for _ in range(s.morphology):
            fg = op(fg)
    k, comp = _components(n, E, fg)
    dropped, islands, island_area = 0.0, 0, 0.0
    if k > 1:
        sizes = np.bincount(comp[fg], weights=area[fg], minlength=k)
        keep = sizes >= (np.inf if s.min_island_area is None else s.min_island_area)
        keep[int(np.argmax(sizes))] = True
        dropped = float(sizes[~keep].sum())
        islands, island_area = int(keep.sum()) - 1, float(sizes[keep].sum() - sizes.max())
        fg &= keep[np.maximum(comp, 0)] & (comp >= 0)
    filled = 0.0
    k, comp = _components(n, E, ~fg)
    if k > 0:
        sizes = np.bincount(comp[~fg], weights=area[~fg], minlength=k)
        small = np.flatnonzero(sizes < s.min_hole_area)
        hole = np.isin(comp, small) & ~fg
        filled = float(area[hole].sum())
        fg |= hole
    f = fg.astype(np.float64)
    for _ in range(s.hem_smoothing):
        f = 0.5 * f + 0.5 * (A @ f) / deg
    f = np.where(np.abs(f - 0.5) < 1e-6, 0.5 + 1e-6, f)  # the level set passes through no vertex
    return f, {
        "dropped_island_area_m2": round(dropped, 5),
        "filled_hole_area_m2": round(filled, 5),
        "islands_kept": islands,
        "kept_island_area_m2": round(island_area, 5),
    }
