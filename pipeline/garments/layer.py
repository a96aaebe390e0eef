"""Layering extracted garments on the character (Hu et al. 2017, Sec. 6.3 Eq. 7, and Sec. 7.1).

Each garment is cut from its own scan, in the pose the person stood in for that scan.  It is
skinned with weights from the body model aligned to that scan (closest triangle, harmonic fill
where that is ambiguous: ``pipeline.body.rig.transfer_weights``) and re-posed to the character's
rest placement, the naked scan's (``skinned.py``).  There, small differences between the scans
(breathing, a slightly different posture that skinning does not undo exactly) leave parts of a
garment inside the body or inside a lower layer.  Eq. 7 pushes each such vertex out,

    v' = v + k d n,    d = tau - d(v)

along the unit gradient n of the signed distance d(v) to the surface it is inside (the body or a
lower layer), until it clears that surface by the layer's thickness tau, k >= 1 a safety factor
(:func:`pipeline.layering.push_out`); every other vertex keeps its place, so the garment keeps its
scanned shape.  Layers are stacked innermost first, each pushed out of the body and all layers
already stacked.  "Inside" is judged near each surface only (:class:`GuardedSurface`).  Where two
inner surfaces leave a gap narrower than tau (a sleeve against the hip), no v' clears both by tau;
such a vertex is pushed by the same rule to clear each by a fraction of tau instead (outside both,
counted as short of the thickness, not as inside).

Free part (paper Sec. 7.1): a skirt, dress or coat is split into the upper part, which stays near
the body and follows it by skinning, and the lower part that hangs free (cloth simulation drives
it in the animation): the vertices below the hip joints whose nearest body point is on the pelvis,
the legs or the lower torso (not an arm: a coat's cuffs hang as low as its hem).
"""

from __future__ import annotations

import numpy as np

from pipeline.body.model import BodyModel
from pipeline.body.rig import RiggedBody
from pipeline.formats.character import Character, Layer
from pipeline.garments.skinned import GarmentLayer
from pipeline.layering import Surface, push_out
from pipeline.progress import Progress, Work

_GAP_CLEARANCE = 0.0003  # metres: what a vertex caught in a gap narrower than its thickness keeps from each side
FREE_PARTS = ("pelvis", "thigh_l", "thigh_r", "shin_l", "shin_r", "foot_l", "foot_r", "torso_lower")


class GuardedSurface(Surface):
    """A :class:`pipeline.layering.Surface` whose signed distance is trusted only near it.

    The sign of d(v) comes from the normal at the closest point, which is right near the surface
    and can be wrong far from it (a coat's hem behind the knees finds its closest body point on
    the inside of a thigh, facing the other leg).  Points farther than ``band`` are not over the
    surface (NaN, as past its hem).  With ``rays`` (for a nearly closed surface: the scanned body)
    a point is inside only when the ray parity agrees (majority of 5 directions; the closest-point
    sign alone flips at sharp convex edges); otherwise its distance counts as outside, and its
    gradient turns with the sign (away from the surface, the way out for a point outside: left
    as it was, Eq. 7 would push a point just outside by the ray test, short of the thickness,
    into the body).

    The side of a point comes from the pseudo-normal where its closest point lies (see
    :meth:`clearance`), and where the surface folds over itself there, from the local winding
    number (:meth:`local_winding`).  A garment cut from a fused scan has such folds (slivers of
    hole caps, crumples in an armpit); by one face's normal a point outside a fold can be
    "inside", and Eq. 7 then pushes it the wrong way.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, band: float = 0.04, rays: bool = False):
        super().__init__(vertices, faces)
        self.band = band
        self.rays = rays
        self._winding_tree = None

    def clearance(self, points: np.ndarray, closest=None):
        import open3d.core as o3c

        q = self.closest(points) if closest is None else closest
        c = super().clearance(points, q)
        d = c.distance.copy()
        grad = c.normal.copy()
        # The side from the pseudo-normal of where the closest point lies (Surface.side): one
        # face's normal at an edge or a vertex gives the wrong side wherever that face is a sliver
        # folded over (a hole's cap, a fused scan's fold): a coat vertex 18 mm outside a t-shirt's
        # shoulder blade counted "inside" it so.
        side, folded = self.side(q)
        length = np.linalg.norm(q.points.astype(np.float64) - q.foot, axis=1)
        far = length > 1e-7
        # Where the faces at that vertex or edge themselves face opposite ways (the surface is
        # folded over there), no normal tells the side: the local winding number of the faces
        # around decides (the sheets of a fold cancel in it).
        folded &= far & (length <= self.band)
        if folded.any():
            side[folded] = np.where(self.local_winding(q.points[folded]) > 0, -1.0, 1.0)
        turn = far & (side != np.sign(np.nan_to_num(d, nan=0.0))) & np.isfinite(d) & (d != 0)
        d[turn] *= -1.0
        grad[turn] *= -1.0
        d[np.abs(np.nan_to_num(d, nan=0.0)) > self.band] = np.nan
        if self.rays:
            neg = np.flatnonzero(np.nan_to_num(d, nan=1.0) < 0)
            if len(neg):
                occ = self._scene.compute_occupancy(o3c.Tensor(q.points[neg]), nsamples=5).numpy()
                flip = neg[occ < 0.5]
                d[flip] *= -1.0
                grad[flip] *= -1.0
        c.distance = d
        c.normal = grad
        return c

    def local_winding(self, points: np.ndarray, faces: int = 32) -> np.ndarray:
        """(N,) winding number of the ``faces`` faces nearest to each point (about +1/2 just
        behind a surface, -1/2 just in front of it)."""
        import scipy.spatial

        tri = self.vertices.astype(np.float64)[self.faces.astype(np.int64)]
        if self._winding_tree is None:
            self._winding_tree = scipy.spatial.cKDTree(tri.mean(1))
        p = np.asarray(points, dtype=np.float64)
        _, nn = self._winding_tree.query(p, k=min(faces, len(tri)))
        t = tri[nn.reshape(len(p), -1)] - p[:, None, None, :]
        a, b, c = t[..., 0, :], t[..., 1, :], t[..., 2, :]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("nki,nki->nk", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("nki,nki->nk", a, b) * lc
            + np.einsum("nki,nki->nk", a, c) * lb
            + np.einsum("nki,nki->nk", b, c) * la
        )
        return (2.0 * np.arctan2(num, den)).sum(1) / (4.0 * np.pi)  # solid angles (Van Oosterom and Strackee)

    def hits(self, origins: np.ndarray, directions: np.ndarray, reach: float) -> list[np.ndarray]:
        """Per ray (origin, unit direction), the distances (ascending) at which it crosses the surface within ``reach``."""
        import open3d.core as o3c

        rays = o3c.Tensor(np.c_[origins, directions].astype(np.float32))
        ans = self._scene.list_intersections(rays)
        splits, t = ans["ray_splits"].numpy(), ans["t_hit"].numpy()
        out = []
        for i in range(len(origins)):
            ti = np.sort(t[splits[i] : splits[i + 1]])
            out.append(ti[(ti > 0) & (ti <= reach)])
        return out


def split_free(
    model: BodyModel,
    rest_vertices: np.ndarray,
    body_model_vertices: np.ndarray,
    body_joints: np.ndarray,
    margin: float = 0.02,
) -> np.ndarray:
    """(N,) bool, the free lower part of a skirt, dress or coat in the rest placement.

    Args:
        rest_vertices: (N, 3) the garment in the rest placement.
        body_model_vertices: (V, 3) the body model in the rest placement (model topology).
        body_joints: (J, 3) its joint positions.
        margin: the free part starts this far above the hip joints, metres.
    """
    import scipy.spatial

    y_hip = 0.5 * (body_joints[model.joint_index("thigh_l"), 1] + body_joints[model.joint_index("thigh_r"), 1])
    _, nearest = scipy.spatial.cKDTree(body_model_vertices).query(rest_vertices, workers=2)
    near_legs = np.isin(np.asarray(model.part_names)[model.part_labels[nearest]], FREE_PARTS)
    return (rest_vertices[:, 1] < y_hip + margin) & near_legs


def penetrations(vertices: np.ndarray, inner: list[Surface], thickness: float = 0.0) -> dict:
    """How many of ``vertices`` (N, 3) lie inside any inner surface, and how many clear it by less than ``thickness``."""
    return _penetration_figures([s.clearance(vertices) for s in inner], thickness)


def _penetration_figures(clearances: list, thickness: float) -> dict:
    """:func:`penetrations` from the clearances of the vertices over each inner surface."""
    n = len(clearances[0].distance) if clearances else 0
    inside = np.zeros(n, dtype=bool)
    short = np.zeros(n, dtype=bool)
    worst = np.inf
    for c in clearances:
        ok = c.covered
        inside |= ok & (np.nan_to_num(c.distance, nan=1.0) < 0)
        short |= ok & (np.nan_to_num(c.distance, nan=1.0) < thickness - 1e-4)
        if ok.any():
            worst = min(worst, float(np.nanmin(c.distance)))
    return {
        "inside": int(inside.sum()),
        "short_of_thickness": int(short.sum()),
        "min_clearance_mm": None if not np.isfinite(worst) else round(worst * 1000, 3),
    }


def _inside(vertices: np.ndarray, inner: list[Surface]) -> np.ndarray:
    """(N,) bool: inside any inner surface."""
    inside = np.zeros(len(vertices), dtype=bool)
    for s in inner:
        c = s.clearance(vertices)
        inside |= c.covered & (np.nan_to_num(c.distance, nan=1.0) < 0)
    return inside


def _escape(
    vertices: np.ndarray,
    outward: np.ndarray,
    inner: list[GuardedSurface],
    thickness: float,
    candidates: np.ndarray | None = None,
) -> np.ndarray:
    """Vertices still inside after Eq. 7 and the relaxation, moved out through everything in front of them.

    Where a lower layer is crumpled (an armpit, where Eq. 7 pushed it out through a bridge the
    scan made between the arm and the torso), its sheets face every way: the closest one can face
    inwards, so pushing a vertex out of it takes it behind the next, and the vertex stays "inside"
    (one coat vertex on the bench so).  Such a vertex goes along a ray, its garment's outward
    normal before layering or the gradient of the surface it is inside, past the last crossing
    of any inner surface within that surface's band, plus the thickness; the first ray whose end
    is inside nothing is taken.  When that end is inside something (the last crossing entered a
    closed surface: the body behind a lower layer's sleeve in an armpit), the nearer places along
    the ray are tried, past each crossing by the thickness or midway to the next crossing.  A
    vertex no place frees stays (and is counted).  Only the
    ``candidates`` (ids; default all) are looked at.
    """
    v = np.array(vertices, dtype=np.float64, copy=True)
    cand = np.arange(len(v)) if candidates is None else np.asarray(candidates, dtype=np.int64)
    ids = cand[_inside(v[cand], inner)] if len(cand) else cand
    for i in ids:
        p = v[i : i + 1]
        directions = [outward[i]]
        for s in inner:
            c = s.clearance(p)
            if c.covered[0] and c.distance[0] < 0:
                directions.append(c.normal[0])
        for u in directions:
            n = float(np.linalg.norm(u))
            if not np.isfinite(n) or n < 1e-9:
                continue
            q = _free_along(p, u / n, inner, thickness)
            if q is not None:
                v[i] = q
                break
    return v


def _free_along(p: np.ndarray, u: np.ndarray, inner: list[GuardedSurface], thickness: float) -> np.ndarray | None:
    """The first place along the ray p (1, 3) + t u (t > 0) that is inside no inner surface, (3,),
    or None.  Past the last crossing of any surface first; when that is inside something (the last
    crossing entered a closed surface, the body behind a sleeve in an armpit), the nearer places:
    past each crossing by the thickness, or midway to the next one."""
    crossings = np.sort(np.concatenate([[0.0]] + [s.hits(p, u[None], s.band)[0] for s in inner]))
    ends = [crossings[-1] + thickness]
    for a, b in zip(crossings[:-1], crossings[1:]):
        ends += [a + thickness, 0.5 * (a + b)] if a + thickness < b else [0.5 * (a + b)]
    for t in ends:
        q = p + t * u
        if t > 0 and not _inside(q, inner)[0]:
            return q[0]
    return None


def _relax(vertices: np.ndarray, faces: np.ndarray, inner: list[Surface], thickness: float, rounds: int = 6,
           candidates: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Vertices Eq. 7 could not free (caught between two surfaces, in an armpit or a fold) move to the
    mean of their neighbours, which did clear, and are pushed out again.  Only the ``candidates``
    (ids; default all) can be short: the others did not move, and the surfaces do not."""
    import scipy.sparse

    v = np.array(vertices, dtype=np.float64, copy=True)
    cand = np.arange(len(v)) if candidates is None else np.asarray(candidates, dtype=np.int64)
    if len(cand) == 0:
        return v
    F = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = scipy.sparse.coo_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(len(v), len(v))
    ).tocsr()
    A.data[:] = 1.0  # one per neighbour, however many faces share the edge
    deg = np.asarray(A.sum(1)).ravel()

    def failing(limit: float) -> np.ndarray:
        bad = np.zeros(len(cand), dtype=bool)
        for s in inner:
            c = s.clearance(v[cand])
            bad |= c.covered & (np.nan_to_num(c.distance, nan=1.0) < limit)
        return cand[bad]

    for _ in range(rounds):
        ids = failing(thickness - 1e-4)
        if not len(ids):
            break
        has = deg[ids] > 0
        ids_n = ids[has]
        v[ids_n] = (A[ids_n] @ v) / deg[ids_n, None]  # the mean of the neighbours (as they were)
        v[ids], _ = push_out(v[ids], inner, thickness, max_iterations=20)  # the others clear already
    # Where the gap between two inner surfaces is narrower than the thickness (a sleeve against the
    # hip), no place clears both by tau: such a vertex is pushed to clear them by a fraction of it,
    # just outside both (reported as short of the thickness, not inside).
    for _ in range(rounds):
        ids = failing(0.0)
        if not len(ids):
            break
        v[ids], _ = push_out(v[ids], inner, min(thickness, _GAP_CLEARANCE), max_iterations=20)
    return v


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    import trimesh

    return np.asarray(trimesh.Trimesh(vertices, faces, process=False).vertex_normals, dtype=np.float64)


def _mean_color(colors: np.ndarray) -> np.ndarray:
    """(3,) sRGB in [0, 1]: the mean of (N, 3) uint8 scan colours (grey for none)."""
    if not len(colors):
        return np.array([0.6, 0.6, 0.6])
    return np.asarray(colors, dtype=np.float64).mean(0) / 255.0


def stack_layers(body: RiggedBody, layers: list[GarmentLayer], k: float = 1.2,
                 progress: Progress | None = None) -> tuple[Character, list[dict]]:  # fmt: skip
    """Stack garment layers on the rigged body with Eq. 7, innermost first.

    Args:
        body: the rigged naked scan (the rest placement).
        layers: garment layers in the rest placement, innermost first (``index`` 1, 2, ...).
        k: Eq. 7's safety factor.
        progress: ``progress(fraction, message)`` after each layer (pipeline.progress); layer i
            is checked against i inner surfaces, and counts i units of the n (n + 1) / 2 in all.
    Returns:
        The dressed :class:`pipeline.formats.character.Character` (each layer's vertices layered, its
        scan colours and the skin weights it was extracted with kept) and per layer: vertices moved,
        and the penetration figures before and after (against the body and every lower layer).
    Raises:
        ValueError: layers out of order.
    """
    idx = [g.index for g in layers]
    if idx != sorted(idx) or len(set(idx)) != len(idx):
        raise ValueError(f"layers must be given innermost first with distinct indices, got {idx}")
    inner: list[GuardedSurface] = [GuardedSurface(body.vertices, body.faces, rays=True)]
    layered, report = [], []
    work = Work(progress, max(len(layers) * (len(layers) + 1) / 2, 1))
    for g in layers:
        # One closest-point query per inner surface for all the layer's vertices: the figures
        # before, and which vertices are near enough to be short.  Only those can move (Eq. 7, the
        # relaxation, the escape), so only they are queried again: the surfaces do not move, and
        # a vertex that did not move keeps its clearance.
        first = [surface.clearance(g.vertices) for surface in inner]
        before = _penetration_figures(first, g.thickness)
        near = np.zeros(len(g.vertices), dtype=bool)
        for c in first:
            near |= c.covered & (np.nan_to_num(c.distance, nan=1.0) < g.thickness + 0.005)
        v = np.array(g.vertices, dtype=np.float64, copy=True)
        moved = 0
        ids = np.flatnonzero(near)
        after_c = first
        stages = {}
        if len(ids):
            pushed, moved = push_out(v[ids], inner, g.thickness, k=k)
            v[ids] = pushed
            stages["inside_after_eq7"] = int(_inside(v[ids], inner).sum())
            v = _relax(v, g.faces, inner, g.thickness, candidates=ids)
            stages["inside_after_relax"] = int(_inside(v[ids], inner).sum())
            v = _escape(v, _vertex_normals(g.vertices, g.faces), inner, g.thickness, candidates=ids)
            after_c = []
            for surface, c in zip(inner, first):
                c2 = surface.clearance(v[ids])
                d, n = c.distance.copy(), c.normal.copy()
                d[ids], n[ids] = c2.distance, c2.normal
                after_c.append(type(c)(d, n))
        after = _penetration_figures(after_c, g.thickness)
        # Where a vertex is left inside: which surface (0 the body, j lower layer j), by how much.
        left = [{"vertex": int(i), "surface": j, "inside_mm": round(float(-c.distance[i]) * 1000, 3)}
                for j, c in enumerate(after_c) for i in np.flatnonzero(c.covered & (np.nan_to_num(c.distance, nan=1.0) < 0))[:20]]  # fmt: skip
        report.append({"index": g.index, "type": g.type, "moved": int(moved), "before": before, "after": after, **stages, "left_inside": left,
                       "max_push_mm": round(float(np.linalg.norm(v - g.vertices, axis=1).max() * 1000), 2)})  # fmt: skip
        layered.append(v)
        work.advance(
            len(inner),
            f"layer {g.index} ({g.type}) stacked over {len(inner)} surface(s): {int(moved):,} vertices pushed out",
        )
        inner.append(GuardedSurface(v, g.faces))
    dressed = [
        Layer(type=g.type, vertices=v, faces=g.faces, thickness=g.thickness, free=g.free, color=_mean_color(g.colors),
              vertex_colors=g.colors, skin_indices=g.skin_indices, skin_weights=g.skin_weights)
        for g, v in zip(layers, layered)
    ]  # fmt: skip
    character = Character(body=body, layers=dressed)
    return character, report
