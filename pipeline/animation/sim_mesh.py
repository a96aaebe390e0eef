"""The simulation mesh of a garment and its render mesh carried on it (the embedding).

A garment as a scan gives it (fused, cut out, re-posed: ``pipeline.garments.extract``) is dense
and irregular: a scanned t-shirt has some 20,000 vertices and edges from 5 mm down to microns,
triangles with angles near 0.  Edge strain |l - l_0| / l_0 over an edge of near-zero rest length
means nothing, and a position-based solver spends its sweeps on such elements and still leaves
them wrong.  As production cloth tools do, the cloth is therefore simulated on a mesh of its own
and the render mesh follows it:

- :func:`remesh`: an isotropic remesh of the garment at a target edge length L (per garment type,
  :data:`TARGET_EDGE`, 14-20 mm), by the incremental method of Botsch and Kobbelt ("A remeshing
  approach to multiresolution modeling", 2004), repeated: split every edge longer than 4/3 L,
  collapse every edge shorter than 4/5 L (unless that makes an edge longer than 4/3 L, folds a
  triangle or breaks the mesh's topology: the link condition), flip edges where that brings the
  valences nearer 6 (4 on a boundary), move every vertex tangentially towards the centroid of its
  neighbours and project it back onto the garment.  Boundary loops (hems, the waistband, the neck)
  stay open and each boundary vertex stays on its own loop: boundary vertices are projected onto
  the original loop's polyline, never onto the surface, an edge between two boundary vertices that
  is not itself a boundary edge is never collapsed, and a collapse of an inner vertex into the
  boundary keeps the boundary vertex where it is.  A last pass collapses what is still short,
  flips for the larger smallest angle (Delaunay-like, between nearly coplanar triangles only) and
  smooths again.
- :func:`embed`: each render vertex r is bound to the sim triangle t = (a, b, c) nearest it (whose
  normal agrees with r's), at barycentric coordinates w of its closest point p there, and its
  offset from p in the frame (t1, t2, n) at p: n the normalised interpolated vertex normal,
  t1 the edge x_b - x_a made orthogonal to n, t2 = n x t1,

      r = p(w) + o_1 t1 + o_2 t2 + o_3 n,       p(w) = w_a x_a + w_b x_b + w_c x_c       (Eq. E)

  o_3 is the offset along the sim surface's normal (a millimetre or two: the sim mesh lies on the
  garment); o_1, o_2 are zero but where r lies beyond the sim mesh's edge (a hem a little
  longer than its remeshed loop).  Eq. E holds exactly at rest.
- :class:`Embedder`: Eq. E for deformed sim positions, in Warp kernels (CPU here, CUDA where there
  is one): area-weighted vertex normals of the sim mesh, then every render vertex.
- :func:`simulation_layer`: a character's layer and its sim mesh (a new
  :class:`pipeline.formats.character.Layer` with the free part carried over) and the render
  mesh's embedding; a garment that is already a sim mesh (no edge under ``MIN_EDGE_FRACTION`` of
  its target, not far denser than it: the generator's exact garments) is simulated as it is.

Units: metres.  Faces outward; orientation is kept by every operation.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import open3d as o3d
import scipy.spatial
import warp as wp

from pipeline.geometry import vertex_normals

# Target edge length of the sim mesh per garment type, metres (the issue: 10-20 mm).  Fitted tops
# fold at the elbows and armpits; a coat is stiff and large (its vertex count rules the frame time).
TARGET_EDGE = {
    "tshirt": 0.014,
    "longsleeve": 0.014,
    "shorts": 0.015,
    "trousers": 0.017,
    "skirt": 0.016,
    "dress": 0.016,
    "coat": 0.019,
    "other": 0.016,
}
MIN_EDGE_FRACTION = 0.05  # an edge shorter than this share of the target is degenerate (a scan's)
DENSE_FRACTION = 0.5  # a median edge under this share of the target: far denser than the simulation needs
HOLE_PERIMETER = 8.0  # a boundary loop shorter than this many target edges is a hole (closed), not a hem
TAUBIN_ROUNDS = 10  # smoothing of the surface the remesher projects onto (the scan's crumples)
WELD_FRACTION = 0.05  # sim vertices nearer than this share of the target are one
CORNER_DEG = 40.0  # a hem turning by more than this at a vertex has a corner there
REPAIR_ANGLE = 20.0  # degrees: a triangle with a smaller angle left after the passes is repaired
MIN_PIECE_FRACTION = 0.02  # a separate piece with less than this share of the garment's area is a speck


def target_edge(garment_type: str) -> float:
    """The sim mesh's target edge length for a garment type, metres (``other`` for unknown types)."""
    return TARGET_EDGE.get(garment_type, TARGET_EDGE["other"])


# ---- quality ------------------------------------------------------------------------------------
def edges_and_lengths(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges (E, 2) of a triangle mesh and their lengths (E,), metres."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    v = np.asarray(vertices, dtype=np.float64)
    return e, np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)


def triangle_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) interior angles of each triangle, degrees (0 for a degenerate corner)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    out = np.zeros(f.shape)
    for k in range(3):
        a, b, c = v[f[:, k]], v[f[:, (k + 1) % 3]], v[f[:, (k + 2) % 3]]
        u, w = b - a, c - a
        nu, nw = np.linalg.norm(u, axis=1), np.linalg.norm(w, axis=1)
        ok = (nu > 1e-15) & (nw > 1e-15)
        cos = np.einsum("ij,ij->i", u, w) / np.where(ok, nu * nw, 1.0)
        out[:, k] = np.where(ok, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), 0.0)
    return out


def mesh_quality(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Element quality of a triangle mesh: ``min_angle_deg`` (the smallest interior angle),
    ``angle_p1_deg`` (1st percentile of the triangles' smallest angles), ``min_edge_m``,
    ``median_edge_m``, ``max_edge_m``, ``vertices``, ``triangles``, ``boundary_loops``."""
    from pipeline.layering import boundary_loops

    _, length = edges_and_lengths(vertices, faces)
    ang = triangle_angles(vertices, faces).min(1)
    return {
        "vertices": int(len(vertices)),
        "triangles": int(len(faces)),
        "min_angle_deg": float(ang.min()),
        "angle_p1_deg": float(np.percentile(ang, 1)),
        "min_edge_m": float(length.min()),
        "median_edge_m": float(np.median(length)),
        "max_edge_m": float(length.max()),
        "boundary_loops": len(boundary_loops(faces)),
    }


def needs_remesh(vertices: np.ndarray, faces: np.ndarray, target: float) -> bool:
    """Whether a garment mesh is not fit to simulate as it is: an edge shorter than
    ``MIN_EDGE_FRACTION`` of ``target`` (degenerate: a scan's extraction leaves edges of microns;
    the generator's shortest is 1.4 mm against a target of 14-19 mm), or a median edge under
    ``DENSE_FRACTION`` of it (a fused scan's 4-6 mm: several times the vertices the cloth needs)."""
    _, length = edges_and_lengths(vertices, faces)
    return bool(length.min() < MIN_EDGE_FRACTION * target or np.median(length) < DENSE_FRACTION * target)


# ---- clean input --------------------------------------------------------------------------------
def clean_mesh(vertices: np.ndarray, faces: np.ndarray, hole_perimeter: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A manifold copy of a garment mesh to remesh: faces with a repeated corner or repeated
    faces dropped, at most two faces per edge (the larger ones kept), vertices where two fans of
    faces meet (bow-ties) split into one per fan, separate pieces with under
    ``MIN_PIECE_FRACTION`` of the area dropped, and boundary loops shorter than
    ``hole_perimeter`` metres closed (holes, not hems).  Returns (V', 3) vertices and (F', 3) faces."""
    import scipy.sparse
    import scipy.sparse.csgraph

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    # the garment's own boundary (whatever its faces' orientation): loops away from it were made here
    e_all = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    e_u, e_c = np.unique(e_all[:, 0] * len(v) + e_all[:, 1], return_counts=True)
    rim = v[np.unique(np.stack([e_u[e_c == 1] // len(v), e_u[e_c == 1] % len(v)], 1))]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    # at most two faces per edge: the largest faces claim their edges first
    half = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    key = half[:, 0] * len(v) + half[:, 1]
    uniq, inv, count = np.unique(key, return_inverse=True, return_counts=True)
    if (count > 2).any():
        keep = np.ones(len(f), bool)
        claimed = np.zeros(len(uniq), np.int64)
        edge_of = inv.reshape(3, -1).T  # (F, 3) edge ids per face
        for i in np.argsort(-area):
            if (claimed[edge_of[i]] >= 2).any():
                keep[i] = False
            else:
                claimed[edge_of[i]] += 1
        f, area = f[keep], area[keep]
        half = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        key = half[:, 0] * len(v) + half[:, 1]
        uniq, inv, count = np.unique(key, return_inverse=True, return_counts=True)
    f, area = _orient(f, area, half, inv, count)
    half = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    key = half[:, 0] * len(v) + half[:, 1]
    uniq, inv, count = np.unique(key, return_inverse=True, return_counts=True)
    # bow-ties (a vertex on more than two boundary edges: two fans meet there): each fan but the
    # first gets a copy of the vertex
    bnd = half[count[inv] == 1]
    suspects = np.flatnonzero(np.bincount(bnd.ravel(), minlength=len(v)) > 2)
    new_v = [v]
    n = len(v)
    if len(suspects):
        vf: dict[int, list[int]] = {int(a): [] for a in suspects}
        for i, tri in enumerate(f.tolist()):
            for a in tri:
                if a in vf:
                    vf[a].append(i)
    for a in suspects.tolist():
        fans = vf[a]
        parent = {i: i for i in fans}

        def find(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        by_other: dict[int, int] = {}
        for i in fans:
            for b in f[i].tolist():
                if b == a:
                    continue
                if b in by_other:
                    parent[find(i)] = find(by_other[b])
                else:
                    by_other[b] = i
        roots = sorted({find(i) for i in fans})
        for r in roots[1:]:
            for i in fans:
                if find(i) == r:
                    f[i][f[i] == a] = n
            new_v.append(v[a][None])
            n += 1
    v = np.concatenate(new_v)
    # specks
    g = scipy.sparse.coo_matrix(
        (np.ones(3 * len(f)), (np.repeat(np.arange(len(f)), 3), f.ravel())), shape=(len(f), len(v))
    ).tocsr()
    _, comp = scipy.sparse.csgraph.connected_components(g @ g.T, directed=False)
    piece_area = np.bincount(comp, weights=area)
    f = f[piece_area[comp] >= MIN_PIECE_FRACTION * area.sum()]
    used_v = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used_v] = np.arange(len(used_v))
    v, f = v[used_v], remap[f]
    return _fill_holes(v, f, hole_perimeter, rim) if hole_perimeter > 0 else (v, f)


def _orient(f: np.ndarray, area: np.ndarray, half: np.ndarray, inv: np.ndarray, count: np.ndarray):
    """Faces turned so that every two sharing an edge run it in opposite directions (a fused scan's
    extraction has patches turned the other way), each connected piece keeping the orientation of
    most of its area; where no orientation agrees (a fold the scan closed into a twist) one of the
    two faces on a disagreeing edge is dropped.  ``half``, ``inv``, ``count``: the sorted half-edges
    of the faces (3F, 2, edge k of face i at row k F + i), their undirected edge ids and counts."""
    import scipy.sparse
    import scipy.sparse.csgraph

    nf = len(f)
    inv = inv.ravel()
    face = np.tile(np.arange(nf), 3)
    forward = np.concatenate([f[:, 0] < f[:, 1], f[:, 1] < f[:, 2], f[:, 2] < f[:, 0]])  # runs its edge low -> high
    two = np.flatnonzero(count[inv] == 2)
    order = two[np.argsort(inv[two], kind="stable")]
    a, b = order[0::2], order[1::2]  # the two half-edges of each inner edge
    fa, fb = face[a], face[b]
    flip = (forward[a] == forward[b]).astype(np.int8)  # the same direction in both: one must turn
    g = scipy.sparse.coo_matrix((np.ones(len(fa)), (fa, fb)), shape=(nf, nf)).tocsr()
    g = g + g.T
    rel = scipy.sparse.coo_matrix((flip.astype(np.float64) + 1.0, (fa, fb)), shape=(nf, nf)).tocsr()
    rel = rel + rel.T
    parity = np.zeros(nf, np.int8)
    seen = np.zeros(nf, bool)
    for root in range(nf):
        if seen[root]:
            continue
        nodes, pred = scipy.sparse.csgraph.breadth_first_order(g, root, directed=False, return_predecessors=True)
        seen[nodes] = True
        for n in nodes[1:]:
            parity[n] = parity[pred[n]] ^ (int(rel[pred[n], n]) - 1)
        # keep the orientation of most of the piece's area
        if area[nodes[parity[nodes] == 1]].sum() > area[nodes[parity[nodes] == 0]].sum():
            parity[nodes] ^= 1
    f = f.copy()
    f[parity == 1] = f[parity == 1][:, ::-1]
    bad = (parity[fa] ^ parity[fb]) != flip
    keep = np.ones(nf, bool)
    keep[np.where(area[fa[bad]] < area[fb[bad]], fa[bad], fb[bad])] = False
    return f[keep], area[keep]


def _fill_holes(v: np.ndarray, f: np.ndarray, max_perimeter: float, rim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Holes closed by a fan from a vertex at their centroid: boundary loops shorter than
    ``max_perimeter`` (holes in the scan), and loops that are not on the garment's own boundary
    ``rim`` (R, 3) (openings left by dropping faces off a non-manifold or twisted edge)."""
    from pipeline.layering import boundary_loops

    new_v, new_f = [v], [f]
    n = len(v)
    tree = scipy.spatial.cKDTree(rim) if len(rim) else None
    for lp in boundary_loops(f):
        pts = v[lp]
        own = tree is not None and np.mean(tree.query(pts)[0] < 1e-9) > 0.5
        if own and np.linalg.norm(pts - np.roll(pts, -1, axis=0), axis=1).sum() >= max_perimeter:
            continue
        new_v.append(pts.mean(0)[None])
        # the loop runs the way its boundary edges do in their faces (a -> b): the fan's faces run b -> a
        new_f.append(np.stack([np.roll(lp, -1), lp, np.full(len(lp), n)], 1))
        n += 1
    return np.concatenate(new_v), np.concatenate(new_f)


# ---- the remesher -------------------------------------------------------------------------------
def _closest_on_segments(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M, 3) closest points of points p (M, 3) on segments a-b (M, 3)."""
    d = b - a
    t = np.einsum("ij,ij->i", p - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-30)
    return a + np.clip(t, 0.0, 1.0)[:, None] * d


def taubin_smooth(
    vertices: np.ndarray, faces: np.ndarray, fixed: np.ndarray, rounds: int, lam: float = 0.5, mu: float = -0.53
) -> np.ndarray:
    """Taubin's lambda/mu smoothing ("A signal processing approach to fair surface design", 1995):
    ``rounds`` pairs of x <- x + lam (c - x), x <- x + mu (c - x), c the mean of each vertex's
    neighbours, the ``fixed`` (N,) bool vertices left in place.  It irons out the scan's
    millimetre crumples (folds over themselves that no collapse can undo) and keeps the shape:
    the two steps shrink and inflate back.  Returns (N, 3)."""
    import scipy.sparse

    x = np.asarray(vertices, dtype=np.float64).copy()
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    A = scipy.sparse.coo_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(len(x), len(x))
    ).tocsr()
    A.data[:] = 1.0
    deg = np.asarray(A.sum(1)).ravel()
    move = (~np.asarray(fixed, dtype=bool) & (deg > 0))[:, None]
    for _ in range(rounds):
        for k in (lam, mu):
            c = (A @ x) / np.maximum(deg, 1.0)[:, None]
            x = np.where(move, x + k * (c - x), x)
    return x


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(u, v):
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _dot(u, v) -> float:
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _tri_normal(x0, x1, x2):
    """Twice the area times the unit normal of triangle (x0, x1, x2) (plain floats: the remesher's
    per-element tests are too small for numpy's overhead)."""
    return _cross(_sub(x1, x0), _sub(x2, x0))


def _min_angle(x0, x1, x2) -> float:
    """The smallest interior angle of a triangle, degrees (0 when degenerate)."""
    best = 180.0
    for a, b, c in ((x0, x1, x2), (x1, x2, x0), (x2, x0, x1)):
        u, w = _sub(b, a), _sub(c, a)
        nu, nw = math.sqrt(_dot(u, u)), math.sqrt(_dot(w, w))
        if nu < 1e-15 or nw < 1e-15:
            return 0.0
        best = min(best, math.degrees(math.acos(max(-1.0, min(1.0, _dot(u, w) / (nu * nw))))))
    return best


class _Remesher:
    """Incremental isotropic remeshing (module docstring) over faces as lists and vertex-face sets."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, target: float):
        from pipeline.layering import boundary_loops

        self.L = float(target)
        self.high, self.low = 4.0 / 3.0 * self.L, 4.0 / 5.0 * self.L
        self.X = [tuple(p) for p in np.asarray(vertices, dtype=np.float64).tolist()]
        self.F: list[list[int] | None] = [list(map(int, t)) for t in np.asarray(faces)]
        self.vf: list[set[int]] = [set() for _ in self.X]
        for i, t in enumerate(self.F):
            for a in t:
                self.vf[a].add(i)
        self.alive = [True] * len(self.X)
        self.loop = [-1] * len(self.X)
        self.polylines = []
        self.corner = [False] * len(self.X)
        for k, lp in enumerate(boundary_loops(np.asarray(faces))):
            for a in lp:
                self.loop[int(a)] = k
            pts = np.asarray(vertices, dtype=np.float64)[lp]
            # corners of a hem (turning by more than CORNER_DEG) stay where they are
            d0, d1 = pts - np.roll(pts, 1, axis=0), np.roll(pts, -1, axis=0) - pts
            cos = np.einsum("ij,ij->i", d0, d1) / np.maximum(
                np.linalg.norm(d0, axis=1) * np.linalg.norm(d1, axis=1), 1e-30
            )
            for a in lp[cos < np.cos(np.radians(CORNER_DEG))]:
                self.corner[int(a)] = True
            self.polylines.append((pts, np.roll(pts, -1, axis=0)))
        mesh = o3d.t.geometry.TriangleMesh()
        reference = taubin_smooth(vertices, faces, np.array([x >= 0 for x in self.loop]), TAUBIN_ROUNDS)
        mesh.vertex.positions = o3d.core.Tensor(reference.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(np.asarray(faces, dtype=np.int32))
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(mesh)

    # ---- queries ----
    def _edges(self) -> np.ndarray:
        f = np.array([t for t in self.F if t is not None], dtype=np.int64)
        h = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        n = len(self.X)
        key = np.unique(np.minimum(h[:, 0], h[:, 1]) * n + np.maximum(h[:, 0], h[:, 1]))
        return np.stack([key // n, key % n], 1)

    def _neighbours(self, a: int) -> set[int]:
        s: set[int] = set()
        for i in self.vf[a]:
            s.update(self.F[i])
        s.discard(a)
        return s

    def _normal(self, t):
        return _tri_normal(self.X[t[0]], self.X[t[1]], self.X[t[2]])

    @staticmethod
    def _third(t: list[int], a: int, b: int) -> int:
        return next(c for c in t if c != a and c != b)

    # ---- operations ----
    def split(self, a: int, b: int) -> None:
        """A vertex m at the middle of edge a-b; each face (u, w, c) on it becomes (u, m, c), (m, w, c)."""
        shared = self.vf[a] & self.vf[b]
        m = len(self.X)
        xa, xb = self.X[a], self.X[b]
        self.X.append((0.5 * (xa[0] + xb[0]), 0.5 * (xa[1] + xb[1]), 0.5 * (xa[2] + xb[2])))
        self.vf.append(set())
        self.alive.append(True)
        self.loop.append(self.loop[a] if len(shared) == 1 else -1)
        self.corner.append(False)
        for i in shared:
            t = self.F[i]
            k = t.index(a)
            u, w = (a, b) if t[(k + 1) % 3] == b else (b, a)
            c = self._third(t, a, b)
            self.F[i] = [u, m, c]
            self.vf[w].discard(i)
            self.vf[m].add(i)
            j = len(self.F)
            self.F.append([m, w, c])
            for x in (m, w, c):
                self.vf[x].add(j)

    def collapse(
        self, a: int, b: int, check_length: bool = True, limit: float | None = None, relaxed: bool = False
    ) -> bool:
        """Collapse edge a-b if that keeps the mesh manifold, the boundary in place, no triangle
        folded and (``check_length``) every new edge under ``limit`` (default 4/3 L).  ``relaxed``:
        a triangle may turn by any angle as long as it faces the way its neighbourhood does (for
        the crumpled spots of a scan, where the neighbourhood's own triangles disagree)."""
        shared = self.vf[a] & self.vf[b]
        if len(shared) not in (1, 2):
            return False
        ba, bb = self.loop[a] >= 0, self.loop[b] >= 0
        if ba and bb and len(shared) == 2:
            return False  # an inner edge between two boundary vertices: the collapse would pinch the garment
        if self.corner[a] and self.corner[b]:
            return False
        if (bb and not ba) or self.corner[b]:
            a, b = b, a
            ba, bb = bb, ba
        if len(shared) == 1:
            t = self.F[next(iter(shared))]
            c = self._third(t, a, b)
            if len(self.vf[a] & self.vf[c]) == 1 and len(self.vf[b] & self.vf[c]) == 1:
                return False  # a lone triangle, or an ear whose three edges are all boundary
        opp = {self._third(self.F[i], a, b) for i in shared}
        na, nb = self._neighbours(a), self._neighbours(b)
        if (na & nb) != opp:
            return False  # the link condition
        xa, xb = self.X[a], self.X[b]
        p = (
            xa
            if ((ba and not bb) or self.corner[a])
            else (0.5 * (xa[0] + xb[0]), 0.5 * (xa[1] + xb[1]), 0.5 * (xa[2] + xb[2]))
        )
        if check_length:
            lim2 = (self.high if limit is None else limit) ** 2
            for n in (na | nb) - {a, b}:
                d = _sub(self.X[n], p)
                if _dot(d, d) > lim2:
                    return False
        ring = (self.vf[a] | self.vf[b]) - shared
        region = [0.0, 0.0, 0.0]
        for i in self.vf[a] | self.vf[b]:
            n = self._normal(self.F[i])
            region[0] += n[0]
            region[1] += n[1]
            region[2] += n[2]
        rl = math.sqrt(_dot(region, region))
        tiny = 1e-4 * self.L * self.L
        for i in ring:
            t = self.F[i]
            old = self._normal(t)
            x0, x1, x2 = (p if x in (a, b) else self.X[x] for x in t)
            new = _tri_normal(x0, x1, x2)
            nl, ol = math.sqrt(_dot(new, new)), math.sqrt(_dot(old, old))
            if nl < tiny and not (relaxed and ol < tiny):
                return False  # a new degenerate triangle (relaxed: unless it was one already)
            if not relaxed and ol > tiny and _dot(new, old) < 0.2 * nl * ol:
                return False
            if rl > 0 and _dot(new, region) < (0.0 if relaxed else 0.3) * nl * rl:
                return False
        for i in shared:
            for x in self.F[i]:
                self.vf[x].discard(i)
            self.F[i] = None
        for i in list(self.vf[b]):
            self.F[i] = [a if x == b else x for x in self.F[i]]
            self.vf[a].add(i)
        self.vf[b] = set()
        self.alive[b] = False
        self.X[a] = p
        return True

    def flip(self, a: int, b: int, valence: np.ndarray, mode: str) -> bool:
        """Flip inner edge a-b to c-d when that brings the valences nearer their targets
        (``mode`` "valence") or raises the smaller of the two triangles' smallest angles ("angle"),
        between nearly coplanar triangles, creating no folded or degenerate triangle."""
        shared = list(self.vf[a] & self.vf[b])
        if len(shared) != 2:
            return False
        f1, f2 = shared
        t1 = self.F[f1]
        k = t1.index(a)
        if t1[(k + 1) % 3] != b:
            f1, f2 = f2, f1
            t1 = self.F[f1]
        c = self._third(t1, a, b)
        d = self._third(self.F[f2], a, b)
        if c == d:
            return False
        ta = 4 if self.loop[a] >= 0 else 6
        tb = 4 if self.loop[b] >= 0 else 6
        if valence[a] - 1 < ta - 2 or valence[b] - 1 < tb - 2:
            return False
        if mode == "valence":
            tc = 4 if self.loop[c] >= 0 else 6
            td = 4 if self.loop[d] >= 0 else 6
            before = (valence[a] - ta) ** 2 + (valence[b] - tb) ** 2 + (valence[c] - tc) ** 2 + (valence[d] - td) ** 2
            after = (
                (valence[a] - 1 - ta) ** 2
                + (valence[b] - 1 - tb) ** 2
                + (valence[c] + 1 - tc) ** 2
                + (valence[d] + 1 - td) ** 2
            )
            if after >= before:
                return False
        if d in self._neighbours(c):
            return False
        n1, n2 = self._normal(t1), self._normal(self.F[f2])
        l1, l2 = math.sqrt(_dot(n1, n1)), math.sqrt(_dot(n2, n2))
        if l1 < 1e-12 or l2 < 1e-12 or _dot(n1, n2) < 0.9 * l1 * l2:
            return False
        ref = (n1[0] / l1 + n2[0] / l2, n1[1] / l1 + n2[1] / l2, n1[2] / l1 + n2[2] / l2)
        rl = math.sqrt(_dot(ref, ref))
        for m in (self._normal([c, a, d]), self._normal([d, b, c])):
            ml = math.sqrt(_dot(m, m))
            if ml < 1e-4 * self.L * self.L or _dot(m, ref) < 0.5 * ml * rl:
                return False
        if mode == "angle":
            xa, xb, xc, xd = (self.X[i] for i in (a, b, c, d))
            old = min(_min_angle(xa, xb, xc), _min_angle(xb, xa, xd))
            new = min(_min_angle(xc, xa, xd), _min_angle(xd, xb, xc))
            if new <= old + 1.0:
                return False
        self.F[f1] = [c, a, d]
        self.F[f2] = [d, b, c]
        self.vf[b].discard(f1)
        self.vf[d].add(f1)
        self.vf[a].discard(f2)
        self.vf[c].add(f2)
        valence[a] -= 1
        valence[b] -= 1
        valence[c] += 1
        valence[d] += 1
        return True

    # ---- passes ----
    def split_long(self) -> int:
        e = self._edges()
        X = np.array(self.X)
        length = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
        n = 0
        for k in np.argsort(-length):
            if length[k] <= self.high:
                break
            self.split(int(e[k, 0]), int(e[k, 1]))
            n += 1
        return n

    def collapse_short(self, below: float, limit: float | None = None, relaxed: bool = False) -> int:
        e = self._edges()
        X = np.array(self.X)
        length = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
        n = 0
        for k in np.argsort(length):
            if length[k] >= below:
                break
            a, b = int(e[k, 0]), int(e[k, 1])
            if not (self.alive[a] and self.alive[b]) or not (self.vf[a] & self.vf[b]):
                continue
            d = _sub(self.X[a], self.X[b])
            if _dot(d, d) >= below * below:
                continue
            n += self.collapse(a, b, limit=limit, relaxed=relaxed)
        return n

    def flip_all(self, mode: str) -> int:
        e = self._edges()
        valence = np.bincount(e.ravel(), minlength=len(self.X))
        n = 0
        for a, b in e.tolist():
            n += self.flip(a, b, valence, mode)
        return n

    def excise(self, min_angle: float) -> int:
        """Replace the neighbourhood of each cluster of triangles with an angle under
        ``min_angle`` degrees (the crumpled spots of a scan, folded over in a few millimetres, where
        the link condition and the fold tests refuse every collapse) by a fan from one new vertex:
        the faces touching the bad triangles' corners, when they form a disc away from the
        boundary (one simple boundary loop).  The passes after it even the fan out.  Returns how
        many patches were replaced."""
        import scipy.sparse
        import scipy.sparse.csgraph

        ids, X, f = self._compact()
        bad = triangle_angles(X, f).min(1) < min_angle
        if not bad.any():
            return 0
        corner = np.zeros(len(X), bool)
        corner[f[bad].ravel()] = True
        patch = np.flatnonzero(corner[f].any(1))
        # patches: faces joined through shared vertices
        g = scipy.sparse.coo_matrix(
            (np.ones(3 * len(patch)), (np.repeat(np.arange(len(patch)), 3), f[patch].ravel())),
            shape=(len(patch), len(X)),
        ).tocsr()
        k, comp = scipy.sparse.csgraph.connected_components(g @ g.T, directed=False)
        live = [i for i, t in enumerate(self.F) if t is not None]  # compact face row -> face id
        n = 0
        for c in range(k):
            rows = patch[comp == c]
            faces = [live[r] for r in rows]
            tris = [self.F[i] for i in faces]
            directed = [(t[m], t[(m + 1) % 3]) for t in tris for m in range(3)]
            undirected = {}
            for a, b in directed:
                key = (min(a, b), max(a, b))
                undirected[key] = undirected.get(key, 0) + 1
            rim = [(a, b) for a, b in directed if undirected[(min(a, b), max(a, b))] == 1]
            nxt = dict(rim)
            verts = {x for t in tris for x in t}
            if len(nxt) != len(rim) or any(self.loop[x] >= 0 for x in verts):
                continue  # the rim touches itself, or the patch reaches the garment's boundary
            start = rim[0][0]
            loop, x = [start], nxt[start]
            while x != start and len(loop) <= len(rim):
                loop.append(x)
                x = nxt.get(x, start)
            if len(loop) != len(rim) or len(loop) < 3:
                continue  # not one simple loop: not a disc
            inner = verts - set(loop)
            for i in faces:
                for x in self.F[i]:
                    self.vf[x].discard(i)
                self.F[i] = None
            for x in inner:
                self.alive[x] = False
            m = len(self.X)
            pts = np.array([self.X[x] for x in loop])
            self.X.append(tuple(pts.mean(0).tolist()))
            self.vf.append(set())
            self.alive.append(True)
            self.loop.append(-1)
            self.corner.append(False)
            for a, b in rim:
                j = len(self.F)
                self.F.append([a, b, m])
                for x in (a, b, m):
                    self.vf[x].add(j)
            n += 1
        return n

    def repair(self, min_angle: float) -> int:
        """Collapse an edge of each triangle whose smallest angle is under ``min_angle`` degrees
        (its shortest edge that may go, with :meth:`collapse`'s relaxed test and new edges up to
        1.8 L), or else a corner with three neighbours only (such a vertex blocks the collapse of
        its triangle's edges by the link condition).  Returns how many collapses."""

        def sq(a: int, b: int) -> float:
            d = _sub(self.X[a], self.X[b])
            return _dot(d, d)

        ids, X, f = self._compact()
        bad = np.flatnonzero(triangle_angles(X, f).min(1) < min_angle)
        n = 0
        for tri in ids[f[bad]].tolist():
            if not all(self.alive[x] for x in tri):
                continue
            done = False
            for a, b in sorted(((tri[k], tri[(k + 1) % 3]) for k in range(3)), key=lambda e: sq(*e)):
                if self.vf[a] & self.vf[b] and self.collapse(a, b, limit=1.8 * self.L, relaxed=True):
                    done = True
                    break
            for x in [] if done else tri:
                nb = self._neighbours(x)
                if self.loop[x] >= 0 or len(nb) != 3:
                    continue
                for y in sorted(nb, key=lambda y: sq(x, y)):
                    if self.loop[y] < 0 and self.collapse(y, x, limit=1.8 * self.L, relaxed=True):
                        done = True
                        break
                if done:
                    break
            n += done
        return n

    def _compact(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(alive vertex ids (V',), their positions (V', 3), faces (F', 3) in the compact numbering)."""
        ids = np.flatnonzero(np.array(self.alive))
        remap = np.full(len(self.X), -1)
        remap[ids] = np.arange(len(ids))
        f = remap[np.array([t for t in self.F if t is not None], dtype=np.int64)]
        return ids, np.array(self.X)[ids], f

    def smooth_and_project(self, step: float = 0.5, project: bool = True) -> None:
        """Tangential relaxation towards the neighbours' centroid; inner vertices projected onto
        the garment, boundary vertices moved along their loop and projected onto its polyline
        (without ``project``: inner vertices relaxed in their tangent planes only, boundary
        vertices left where they are)."""
        ids, X, f = self._compact()
        e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
        loop = np.array(self.loop)[ids]
        bnd = loop >= 0
        # inner vertices: all neighbours; boundary vertices: their neighbours on the same loop
        # joined by a boundary edge (the two along the hem)
        half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        key = np.sort(half, axis=1)
        uniq, count = np.unique(key, axis=0, return_counts=True)
        bedge = uniq[count == 1]
        n = len(X)
        acc, cnt = np.zeros((n, 3)), np.zeros(n)
        inner_e = e[~(bnd[e[:, 0]] & bnd[e[:, 1]])]
        for s, t in ((0, 1), (1, 0)):
            sel = ~bnd[inner_e[:, s]]
            np.add.at(acc, inner_e[sel, s], X[inner_e[sel, t]])
            np.add.at(cnt, inner_e[sel, s], 1.0)
            np.add.at(acc, bedge[:, s], X[bedge[:, t]])
            np.add.at(cnt, bedge[:, s], 1.0)
        target = acc / np.maximum(cnt, 1.0)[:, None]
        nrm = vertex_normals(X, f)
        d = target - X
        d_inner = d - np.einsum("ij,ij->i", d, nrm)[:, None] * nrm
        Y = X + step * np.where(bnd[:, None], d, d_inner)
        moved = (cnt > 0) & (project | ~bnd) & ~np.array(self.corner)[ids]
        Y[~moved] = X[~moved]
        if not project:
            for i, y in zip(ids.tolist(), Y.tolist()):
                self.X[i] = tuple(y)
            return
        # project
        inner = np.flatnonzero(~bnd)
        if len(inner):
            ans = self.scene.compute_closest_points(o3d.core.Tensor(Y[inner].astype(np.float32)))
            Y[inner] = ans["points"].numpy().astype(np.float64)
        for k, (p0, p1) in enumerate(self.polylines):
            sel = np.flatnonzero(loop == k)
            if not len(sel):
                continue
            # nearest few segments by their midpoints, then the exact closest point on them
            tree = scipy.spatial.cKDTree(0.5 * (p0 + p1))
            _, cand = tree.query(Y[sel], k=min(8, len(p0)))
            cand = cand.reshape(len(sel), -1)
            best = np.zeros((len(sel), 3))
            bestd = np.full(len(sel), np.inf)
            for j in range(cand.shape[1]):
                q = _closest_on_segments(Y[sel], p0[cand[:, j]], p1[cand[:, j]])
                dq = np.linalg.norm(q - Y[sel], axis=1)
                better = dq < bestd
                best[better], bestd[better] = q[better], dq[better]
            Y[sel] = best
        for i, y in zip(ids.tolist(), Y.tolist()):
            self.X[i] = tuple(y)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        _, X, f = self._compact()
        return X, f.astype(np.int32)


def remesh(
    vertices: np.ndarray, faces: np.ndarray, target: float, iterations: int = 6
) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remesh of an open garment mesh at edge length ``target`` (module docstring).

    Args:
        vertices: (N, 3) metres.  faces: (M, 3) int, outward.  target: L, metres.
        iterations: rounds of split / collapse / flip / smooth.
    Returns:
        (S, 3) float64 vertices on the garment's surface, (T, 3) int32 faces, outward; every
        boundary loop of the (cleaned, :func:`clean_mesh`) input is a boundary loop of the result.
    Raises:
        ValueError: a target that is not a positive length, or nothing left to remesh.
    """
    if not (np.isfinite(target) and target > 0):
        raise ValueError(f"the target edge length must be a positive number of metres, got {target}")
    v, f = clean_mesh(vertices, faces, hole_perimeter=HOLE_PERIMETER * target)
    if len(f) == 0:
        raise ValueError("the garment has no faces to remesh")
    r = _Remesher(v, f, target)
    for _ in range(iterations):
        r.split_long()
        r.collapse_short(r.low)
        r.flip_all("valence")
        r.smooth_and_project()
    # the crumpled spots of a scan the passes above leave: what is still short collapsed (a
    # slightly longer edge allowed), flips for angles, then each spot still bad cut out and
    # fanned (:meth:`_Remesher.excise`) and evened out again
    for _ in range(3):
        r.collapse_short(0.5 * r.L, limit=1.6 * r.L)
        r.flip_all("angle")
        if not r.excise(REPAIR_ANGLE):
            break
        r.split_long()
        r.collapse_short(r.low)
        r.flip_all("valence")
        r.smooth_and_project()
    # last, without projecting (two vertices projected onto one spot of a fold make a sliver)
    r.smooth_and_project(project=False)
    for _ in range(3):
        if not (r.collapse_short(0.3 * r.L, limit=1.8 * r.L, relaxed=True) + r.repair(REPAIR_ANGLE / 2)):
            break
    r.flip_all("angle")
    return _weld(*r.result(), WELD_FRACTION * target)


def _weld(v: np.ndarray, f: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices nearer each other than ``radius`` merged into one (at their mean), the faces that
    become degenerate or repeated dropped: the last remnants of a scan's crumpled spots (a pocket
    folded shut, whose link condition no collapse can pass) carry no zero-length edge into the
    simulation.  The faces dropped have next to no area."""
    import scipy.sparse
    import scipy.sparse.csgraph

    pairs = scipy.spatial.cKDTree(v).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return v, f
    g = scipy.sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(v), len(v)))
    k, comp = scipy.sparse.csgraph.connected_components(g, directed=False)
    merged = np.zeros((k, 3))
    np.add.at(merged, comp, v)
    merged /= np.bincount(comp, minlength=k)[:, None]
    f = comp[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]
    used = np.unique(f)
    remap = np.full(k, -1)
    remap[used] = np.arange(len(used))
    return merged[used], remap[f].astype(np.int32)


# ---- the embedding ------------------------------------------------------------------------------
def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(M, 3) barycentric weights (w_a, w_b, w_c) of the closest points of p (M, 3) on triangles
    (a, b, c) (each (M, 3)), by the Voronoi regions of the triangle's corners, edges and face
    (Ericson, Real-Time Collision Detection, 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    den = np.where(np.abs(va + vb + vc) > 1e-30, va + vb + vc, 1e-30)
    w = np.stack([1.0 - (vb + vc) / den, vb / den, vc / den], 1)  # inside the face
    eps = 1e-30

    def put(mask, wa, wb, wc):
        w[mask] = np.stack([wa, wb, wc], 1)[mask]

    # edges (checked before the corners, which take precedence)
    t = d1 / np.where(np.abs(d1 - d3) > eps, d1 - d3, eps)
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0), 1 - t, t, 0 * t)
    t = d2 / np.where(np.abs(d2 - d6) > eps, d2 - d6, eps)
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0), 1 - t, 0 * t, t)
    t = (d4 - d3) / np.where(np.abs((d4 - d3) + (d5 - d6)) > eps, (d4 - d3) + (d5 - d6), eps)
    put((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), 0 * t, 1 - t, t)
    one, zero = np.ones(len(p)), np.zeros(len(p))
    put((d1 <= 0) & (d2 <= 0), one, zero, zero)
    put((d3 >= 0) & (d4 <= d3), zero, one, zero)
    put((d6 >= 0) & (d5 <= d6), zero, zero, one)
    return w


def _frames(X: np.ndarray, faces: np.ndarray, vn: np.ndarray, tri: np.ndarray, w: np.ndarray):
    """Eq. E's point p, unit normal n and tangents t1, t2 at weights w (M, 3) on triangles tri (M,)."""
    f = faces[tri]
    p = np.einsum("mk,mkc->mc", w, X[f])
    n = np.einsum("mk,mkc->mc", w, vn[f])
    nl = np.linalg.norm(n, axis=1)
    fn = np.cross(X[f[:, 1]] - X[f[:, 0]], X[f[:, 2]] - X[f[:, 0]])
    n = np.where(nl[:, None] > 1e-9, n, fn)  # the corners' normals cancel: the face's own
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    e = X[f[:, 1]] - X[f[:, 0]]
    t1 = e - np.einsum("ij,ij->i", e, n)[:, None] * n
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-30)
    return p, n, t1, np.cross(n, t1)


@dataclasses.dataclass
class Embedding:
    """Render vertices bound to a sim mesh (Eq. E).

    Attributes:
        triangle: (N,) int32 sim triangle per render vertex.  weights: (N, 3) float64 barycentric
        weights of its closest point there.  offset: (N, 3) float64 (o_1, o_2, o_3) in the frame
        (t1, t2, n), metres; o_3 along the sim surface's normal.
    """

    triangle: np.ndarray
    weights: np.ndarray
    offset: np.ndarray

    def apply(self, sim_vertices: np.ndarray, sim_faces: np.ndarray) -> np.ndarray:
        """(N, 3) render vertices for sim vertices (S, 3) by Eq. E, in numpy (the reference for
        :class:`Embedder`)."""
        X = np.asarray(sim_vertices, dtype=np.float64)
        f = np.asarray(sim_faces, dtype=np.int64)
        p, n, t1, t2 = _frames(X, f, vertex_normals(X, f), self.triangle, self.weights)
        o = self.offset
        return p + o[:, :1] * t1 + o[:, 1:2] * t2 + o[:, 2:3] * n

    def interpolate(self, values: np.ndarray, sim_faces: np.ndarray) -> np.ndarray:
        """Per-sim-vertex values (S, ...) at the render vertices (N, ...), barycentrically."""
        v = np.asarray(values)
        corners = v[np.asarray(sim_faces)[self.triangle]]  # (N, 3, ...)
        return np.einsum("nk,nk...->n...", self.weights, corners)


def embed(render_vertices: np.ndarray, render_faces: np.ndarray, sim_vertices: np.ndarray, sim_faces: np.ndarray,
          candidates: int = 16) -> Embedding:  # fmt: skip
    """Bind each render vertex to the sim mesh (Eq. E).

    The triangle is the nearest one whose normal agrees with the render vertex's (dot > 0): where a
    sleeve lies against the torso the nearest triangle may be on the other sheet.  Searched among
    the triangles round the ``candidates`` nearest sim vertices (the nearest overall when none agrees).

    Args:
        render_vertices: (N, 3).  render_faces: (M, 3).  sim_vertices: (S, 3).  sim_faces: (T, 3).
    """
    R = np.asarray(render_vertices, dtype=np.float64)
    X = np.asarray(sim_vertices, dtype=np.float64)
    f = np.asarray(sim_faces, dtype=np.int64)
    rn = vertex_normals(R, np.asarray(render_faces))
    fn = np.cross(X[f[:, 1]] - X[f[:, 0]], X[f[:, 2]] - X[f[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
    # candidate triangles: those round the nearest sim vertices
    vf_ptr = np.r_[0, np.cumsum(np.bincount(f.ravel(), minlength=len(X)))]
    vf_idx = np.argsort(f.ravel(), kind="stable") // 3
    _, near = scipy.spatial.cKDTree(X).query(R, k=min(candidates, len(X)))
    near = near.reshape(len(R), -1)
    best_t = np.zeros(len(R), np.int64)
    best_w = np.zeros((len(R), 3))
    best_d = np.full(len(R), np.inf)
    any_t = np.zeros(len(R), np.int64)
    any_w = np.zeros((len(R), 3))
    any_d = np.full(len(R), np.inf)
    deg = np.diff(vf_ptr)
    for j in range(near.shape[1]):
        s = near[:, j]
        for k in range(int(deg[s].max())):
            has = deg[s] > k
            rows = np.flatnonzero(has)
            t = vf_idx[vf_ptr[s[rows]] + k]
            w = closest_on_triangles(R[rows], X[f[t, 0]], X[f[t, 1]], X[f[t, 2]])
            q = np.einsum("mk,mkc->mc", w, X[f[t]])
            d = np.linalg.norm(R[rows] - q, axis=1)
            agree = np.einsum("ij,ij->i", rn[rows], fn[t]) > 0
            better = agree & (d < best_d[rows])
            best_t[rows[better]], best_w[rows[better]], best_d[rows[better]] = t[better], w[better], d[better]
            better = d < any_d[rows]
            any_t[rows[better]], any_w[rows[better]], any_d[rows[better]] = t[better], w[better], d[better]
    none = ~np.isfinite(best_d)
    best_t[none], best_w[none] = any_t[none], any_w[none]
    p, n, t1, t2 = _frames(X, f, vertex_normals(X, f), best_t, best_w)
    d = R - p
    offset = np.stack([np.einsum("ij,ij->i", d, t1), np.einsum("ij,ij->i", d, t2), np.einsum("ij,ij->i", d, n)], 1)
    return Embedding(triangle=best_t.astype(np.int32), weights=best_w, offset=offset)


@wp.kernel
def _accumulate_normals(x: wp.array(dtype=wp.vec3), faces: wp.array(dtype=int), vn: wp.array(dtype=wp.vec3)):
    t = wp.tid()
    a = faces[3 * t + 0]
    b = faces[3 * t + 1]
    c = faces[3 * t + 2]
    n = wp.cross(x[b] - x[a], x[c] - x[a])  # |n| = twice the area: area-weighted
    wp.atomic_add(vn, a, n)
    wp.atomic_add(vn, b, n)
    wp.atomic_add(vn, c, n)


@wp.kernel
def _normalise(vn: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    n = vn[i]
    length = wp.length(n)
    if length > 1.0e-20:
        vn[i] = n / length
    else:
        vn[i] = wp.vec3(0.0, 1.0, 0.0)


@wp.kernel
def _embed_points(x: wp.array(dtype=wp.vec3), faces: wp.array(dtype=int), vn: wp.array(dtype=wp.vec3), tri: wp.array(dtype=int),
                  w: wp.array(dtype=wp.vec3), offset: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):  # fmt: skip
    """Eq. E for render vertex tid."""
    i = wp.tid()
    t = tri[i]
    a = faces[3 * t + 0]
    b = faces[3 * t + 1]
    c = faces[3 * t + 2]
    wi = w[i]
    p = x[a] * wi[0] + x[b] * wi[1] + x[c] * wi[2]
    n = vn[a] * wi[0] + vn[b] * wi[1] + vn[c] * wi[2]
    if wp.length(n) > 1.0e-9:
        n = wp.normalize(n)
    else:
        n = wp.normalize(wp.cross(x[b] - x[a], x[c] - x[a]))
    e = x[b] - x[a]
    t1 = wp.normalize(e - wp.dot(e, n) * n)
    t2 = wp.cross(n, t1)
    o = offset[i]
    out[i] = p + o[0] * t1 + o[1] * t2 + o[2] * n


class Embedder:
    """Render vertices of several layers from their sim meshes' positions (Eq. E) in Warp kernels.

    Args:
        sim_sizes: per layer the number of sim vertices.  sim_faces: per layer (T_i, 3) faces of
            its sim mesh (indices local to the layer).  embeddings: per layer its
            :class:`Embedding`, or None for a layer simulated as it is (its render vertices are
            its sim vertices).
    """

    def __init__(
        self, sim_sizes: list[int], sim_faces: list[np.ndarray], embeddings: list[Embedding | None], device=None
    ):
        self.device = wp.get_device(device)
        self.sim_starts = np.r_[0, np.cumsum(sim_sizes)].astype(int)
        self.embedded = [k for k, e in enumerate(embeddings) if e is not None]
        self.render_sizes = [int(sim_sizes[k]) if e is None else len(e.triangle) for k, e in enumerate(embeddings)]
        dev = self.device
        self.out = None
        if not self.embedded:
            return
        faces, tri, w, off, face_start = [], [], [], [], 0
        for k in self.embedded:
            f, e = np.asarray(sim_faces[k], np.int64), embeddings[k]
            faces.append(f + self.sim_starts[k])
            tri.append(e.triangle.astype(np.int64) + face_start)
            w.append(e.weights)
            off.append(e.offset)
            face_start += len(f)
        F = np.concatenate(faces)
        self.n_faces = len(F)
        self.faces = wp.array(F.ravel().astype(np.int32), dtype=int, device=dev)
        self.tri = wp.array(np.concatenate(tri).astype(np.int32), dtype=int, device=dev)
        self.w = wp.array(np.concatenate(w).astype(np.float32), dtype=wp.vec3, device=dev)
        self.offset = wp.array(np.concatenate(off).astype(np.float32), dtype=wp.vec3, device=dev)
        self.x = wp.zeros(int(self.sim_starts[-1]), dtype=wp.vec3, device=dev)
        self.vn = wp.zeros(int(self.sim_starts[-1]), dtype=wp.vec3, device=dev)
        self.out = wp.zeros(len(self.tri), dtype=wp.vec3, device=dev)
        self.out_starts = np.r_[0, np.cumsum([len(embeddings[k].triangle) for k in self.embedded])].astype(int)

    def __call__(self, sim_positions: np.ndarray) -> list[np.ndarray]:
        """(S, 3) sim positions of every layer (concatenated, innermost first) -> per layer its
        (N_i, 3) render positions."""
        sim_positions = np.asarray(sim_positions)
        layers = [sim_positions[a:b] for a, b in zip(self.sim_starts[:-1], self.sim_starts[1:])]
        if self.out is None:
            return layers
        self.x.assign(sim_positions.astype(np.float32))
        self.vn.zero_()
        wp.launch(_accumulate_normals, self.n_faces, inputs=[self.x, self.faces, self.vn], device=self.device)
        wp.launch(_normalise, len(self.vn), inputs=[self.vn], device=self.device)
        wp.launch(_embed_points, len(self.out), inputs=[self.x, self.faces, self.vn, self.tri, self.w, self.offset, self.out],
                  device=self.device)  # fmt: skip
        out = self.out.numpy().astype(np.float64)
        for j, k in enumerate(self.embedded):
            layers[k] = out[self.out_starts[j] : self.out_starts[j + 1]]
        return layers


# ---- a character's layer ------------------------------------------------------------------------
SIM_MESH_POLICIES = ("auto", "remesh", "off")


def simulation_layer(layer, policy: str = "auto", target: float | None = None):
    """The layer to simulate for a character's garment layer, and how its render mesh follows it.

    Args:
        layer: a :class:`pipeline.formats.character.Layer` (the render mesh).
        policy: ``auto`` (remesh when :func:`needs_remesh`), ``remesh`` (always) or ``off`` (never).
        target: edge length, metres (default :func:`target_edge` of the layer's type).
    Returns:
        (sim layer, :class:`Embedding` or None when the layer is simulated as it is, a JSON-ready
        summary: render and sim vertex counts, target, quality of both meshes).  The sim layer has
        the render layer's type, thickness, colour and cloth overrides; its free part is that of
        the nearest render vertex.
    Raises:
        ValueError: an unknown policy.
    """
    from pipeline.formats.character import Layer

    if policy not in SIM_MESH_POLICIES:
        raise ValueError(f"unknown sim mesh policy {policy!r}: use {', '.join(SIM_MESH_POLICIES)}")
    L = target_edge(layer.type) if target is None else float(target)
    info = {"type": layer.type, "render_vertices": int(len(layer.vertices)), "target_edge_m": L,
            "render_quality": mesh_quality(layer.vertices, layer.faces)}  # fmt: skip
    if policy == "off" or (policy == "auto" and not needs_remesh(layer.vertices, layer.faces, L)):
        return layer, None, info | {"remeshed": False, "sim_vertices": int(len(layer.vertices))}
    V, F = remesh(layer.vertices, layer.faces, L)
    emb = embed(layer.vertices, layer.faces, V, F)
    _, near = scipy.spatial.cKDTree(layer.vertices).query(V)
    sim = Layer(type=layer.type, vertices=V, faces=F, thickness=layer.thickness, free=None if layer.free is None else layer.free[near],
                color=layer.color, cloth=dict(layer.cloth))  # fmt: skip
    info |= {"remeshed": True, "sim_vertices": int(len(V)), "sim_quality": mesh_quality(V, F),
             "embedding_offset_max_m": float(np.abs(emb.offset[:, 2]).max()),
             "embedding_offset_p99_m": float(np.percentile(np.abs(emb.offset[:, 2]), 99))}  # fmt: skip
    return sim, emb, info
