"""Synthetic garments over a posed body: open triangle meshes with hems, nested without
interpenetration.

A garment has up to two parts (paper Sec. 7.1 makes the same split for skirts):

- a *fitted* part, the body's own triangles over the garment's region, each vertex placed over the
  outermost surface already worn there (the body, or a lower layer):  x = s(v) + (tau + gap(v)) n_s(v),
  with s(v) that surface's point for body vertex v, n_s(v) its smoothed normal, tau this garment's
  thickness and gap(v) its looseness (less where cloth rests on up-facing surfaces such as the
  shoulders, with a low-frequency fold pattern); creases are then bridged as a tensioned cloth would;
- a *free* part for skirts, dresses and coats: a flared surface hung from the fitted part's bottom
  hem, one column per hem vertex, that clears the legs and every lower layer at each height
  instead of following the legs.

Every garment is finally pushed out of the body and all lower layers with Eq. 7
(:func:`pipeline.layering.push_out`), so each layer clears the one below by its thickness.

Units: metres.  Axes: +Y up, +Z front.  Meshes are the cloth's outer surface, faces outward.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.ndimage
import scipy.sparse
import scipy.spatial
import trimesh

from pipeline.body.model import BodyModel
from pipeline.layering import Surface, boundary_loops, push_out


@dataclasses.dataclass(frozen=True)
class GarmentType:
    """What a kind of garment covers and how it sits.

    Attributes:
        name: catalogue name (``tshirt``, ``coat``, ...).
        torso: covers the torso from the neckline down.
        sleeve: fraction of the arm from the shoulder (0) to the wrist (1) the sleeve reaches;
            0 = sleeveless.
        waist: a bottom starting at the waist (trousers, shorts, skirt).
        leg: fraction of the leg from the hip (0) to the ankle (1) a trouser leg reaches; 0 = none.
        free_to: for a flared free part, how far down it hangs as a fraction of the leg; 0 = none.
        flare: how fast the free part widens, metres of radius per metre of drop.
        thickness: tau, metres.
        looseness: mean air gap over what is below, metres.
        outer: worn over everything (nothing may go on after it).
    """

    name: str
    torso: bool = False
    sleeve: float = 0.0
    waist: bool = False
    leg: float = 0.0
    free_to: float = 0.0
    flare: float = 0.0
    thickness: float = 0.002
    looseness: float = 0.008
    outer: bool = False

    @property
    def has_free_part(self) -> bool:
        return self.free_to > 0


CATALOGUE: dict[str, GarmentType] = {
    g.name: g
    for g in [
        GarmentType("tshirt", torso=True, sleeve=0.22, thickness=0.0015, looseness=0.010),
        GarmentType("longsleeve", torso=True, sleeve=0.90, thickness=0.002, looseness=0.010),
        GarmentType("shorts", waist=True, leg=0.40, thickness=0.0025, looseness=0.010),
        GarmentType("trousers", waist=True, leg=0.94, thickness=0.0025, looseness=0.009),
        GarmentType("skirt", waist=True, free_to=0.55, flare=0.28, thickness=0.002, looseness=0.008),
        GarmentType("dress", torso=True, free_to=0.62, flare=0.30, thickness=0.002, looseness=0.010),
        GarmentType("coat", torso=True, sleeve=0.95, free_to=0.35, flare=0.16, thickness=0.005,
                    looseness=0.016, outer=True),
    ]
}  # fmt: skip

# Flared garments cannot go under garments that follow the legs.
_FITTED_LEGS = {"shorts", "trousers"}
_FLARED = {"skirt", "dress"}


def check_order(names: list[str]) -> list[GarmentType]:
    """Validate an ordered garment stack (innermost first) and return its types.

    Raises:
        ValueError: an unknown garment, or an order that cannot be worn (a coat that is not the
            outermost layer, trousers over a skirt, ...), with the reason.
    """
    types = []
    for i, name in enumerate(names):
        key = name.strip().lower()
        if key not in CATALOGUE:
            raise ValueError(f"unknown garment {name!r}; choose from: {', '.join(CATALOGUE)}")
        g = CATALOGUE[key]
        for below in types:
            if below.outer:
                raise ValueError(
                    f"a {g.name} cannot go over a {below.name}: the {below.name} is an outer layer, put it last"
                )
            if g.name in _FITTED_LEGS and below.name in _FLARED:
                raise ValueError(
                    f"{g.name} cannot go over a {below.name}: its legs would have to pass inside the flared {below.name}"
                )
            if g.name in _FITTED_LEGS and below.name in _FITTED_LEGS:
                # Two fitted leg layers meet in the crotch within millimetres; the generator cannot
                # keep them apart there, so it does not offer it.
                raise ValueError(f"{g.name} over {below.name}: only one pair of shorts or trousers per subject")
        types.append(g)
    return types


# ---- body features ---------------------------------------------------------------------------


@dataclasses.dataclass
class BodyFrame:
    """A posed body with what the garment generator needs.

    Attributes:
        vertices: (V, 3) posed vertices.  faces: (F, 3).
        normals: (V, 3) smoothed outward vertex normals (smoothing keeps offsets from folding in
            concave places such as the armpits and the crotch).
        arm_t, leg_t: (V,) position along the arm (shoulder 0 .. wrist 1) and the leg (hip 0 ..
            ankle 1) for arm and leg vertices, NaN elsewhere.
        y_waist, y_hip, y_crotch: heights of the natural waist, the hip joints and the crotch, metres.
        axis_xz: (2,) x, z of the vertical axis through the pelvis.
        leg_length: hip to ankle, metres.
        parts: (V,) part label names per vertex.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    arm_t: np.ndarray
    leg_t: np.ndarray
    y_waist: float
    y_hip: float
    y_crotch: float
    axis_xz: np.ndarray
    leg_length: float
    parts: np.ndarray


def _segment_param(points, a, b):
    ab = b - a
    return ((points - a) @ ab) / max(float(ab @ ab), 1e-12)


def _adjacency(mesh: trimesh.Trimesh) -> scipy.sparse.csr_matrix:
    """(V, V) symmetric 0/1 vertex adjacency of a mesh's edges."""
    e = mesh.edges_unique
    n = len(mesh.vertices)
    return scipy.sparse.coo_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)
    ).tocsr()


def smooth_normals(vertices: np.ndarray, faces: np.ndarray, iterations: int = 8) -> np.ndarray:
    """(V, 3) vertex normals averaged over neighbours ``iterations`` times, unit length."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    n = np.array(mesh.vertex_normals, dtype=np.float64)
    A = _adjacency(mesh) + scipy.sparse.identity(len(vertices), format="csr")
    for _ in range(iterations):
        n = A @ n
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return n


def body_frame(model: BodyModel, vertices: np.ndarray, joints: np.ndarray) -> BodyFrame:
    """Features of a posed body in model topology: vertices (V, 3), joint positions (J, 3)."""
    J = {name: joints[i] for i, name in enumerate(model.joint_names)}
    parts = np.array(model.part_names)[model.part_labels]
    arm_t = np.full(len(vertices), np.nan)
    leg_t = np.full(len(vertices), np.nan)

    def limb(out, root, mid, end, upper, lower):
        """Position along a two-bone limb, 0 at ``root`` to 1 at ``end``, by arc length."""
        a, b, c = J[root], J[mid], J[end]
        l1, l2 = np.linalg.norm(b - a), np.linalg.norm(c - b)
        up = parts == upper
        lo = np.isin(parts, lower)
        out[up] = np.clip(_segment_param(vertices[up], a, b), 0, 1) * l1 / (l1 + l2)
        out[lo] = (l1 + _segment_param(vertices[lo], b, c) * l2) / (l1 + l2)

    for side in "lr":
        limb(
            arm_t,
            f"upperarm_{side}",
            f"lowerarm_{side}",
            f"hand_{side}",
            f"upperarm_{side}",
            [f"forearm_{side}", f"hand_{side}"],
        )
        limb(leg_t, f"thigh_{side}", f"calf_{side}", f"foot_{side}", f"thigh_{side}", [f"shin_{side}", f"foot_{side}"])
    y_hip = float((J["thigh_l"][1] + J["thigh_r"][1]) / 2)
    leg_length = float(
        np.mean(
            [
                np.linalg.norm(J[f"thigh_{s}"] - J[f"calf_{s}"]) + np.linalg.norm(J[f"calf_{s}"] - J[f"foot_{s}"])
                for s in "lr"
            ]
        )
    )
    # Crotch: the highest point between the legs (|x| small) below the hip joints.
    between = (
        (np.abs(vertices[:, 0] - J["pelvis"][0]) < 0.03)
        & (vertices[:, 1] < y_hip)
        & np.isin(parts, ["pelvis", "thigh_l", "thigh_r"])
    )
    y_crotch = float(vertices[between, 1].min()) if between.any() else y_hip - 0.08
    return BodyFrame(
        vertices=vertices,
        faces=model.faces,
        normals=smooth_normals(vertices, model.faces),
        arm_t=arm_t,
        leg_t=leg_t,
        y_waist=float(J["spine_02"][1]),
        y_hip=y_hip,
        y_crotch=y_crotch,
        axis_xz=np.array([J["pelvis"][0], J["pelvis"][2]]),
        leg_length=leg_length,
        parts=parts,
    )


# ---- garment construction ---------------------------------------------------------------------


@dataclasses.dataclass
class Garment:
    """One garment layer on one posed body.

    Attributes:
        type: its :class:`GarmentType`.
        vertices: (N, 3) outer cloth surface.  faces: (M, 3) outward.
        free: (N,) bool, True on the free (flared) part, False on the part that follows the body.
        covers: (V,) bool over body vertices: which body points the garment covers.
        color: (3,) float RGB in [0, 1].
    """

    type: GarmentType
    vertices: np.ndarray
    faces: np.ndarray
    free: np.ndarray
    covers: np.ndarray
    color: np.ndarray


@dataclasses.dataclass
class OuterSurface:
    """The outermost surface worn over each body vertex: the body itself, or the last garment there.

    Attributes:
        position: (V, 3) point of that surface for each body vertex.
        normal: (V, 3) its smoothed outward unit normal.
    """

    position: np.ndarray
    normal: np.ndarray

    @classmethod
    def of_body(cls, body: "BodyFrame") -> "OuterSurface":
        return cls(body.vertices.copy(), body.normals.copy())


def _region(g: GarmentType, b: BodyFrame) -> np.ndarray:
    """(V,) bool body vertices under the garment's fitted part."""
    p, y = b.parts, b.vertices[:, 1]
    sel = np.zeros(len(p), dtype=bool)
    torso_parts = np.isin(p, ["torso_upper", "torso_lower"])
    hips = np.isin(p, ["pelvis", "thigh_l", "thigh_r"])
    if g.torso:
        if g.has_free_part:
            # Fitted down to a hem above the crotch, where the free part takes over.
            bottom = b.y_hip + 0.03
        else:
            bottom = b.y_hip + 0.04
        sel |= torso_parts | (hips & (y > bottom))
        if g.sleeve > 0:
            sel |= np.nan_to_num(b.arm_t, nan=2.0) < g.sleeve
    if g.waist:
        below_waist = y < b.y_waist + 0.01
        if g.has_free_part:
            sel |= (torso_parts | hips) & below_waist & (y > b.y_hip + 0.03)
        else:
            sel |= (torso_parts & below_waist) | (np.isin(p, ["pelvis"]) & below_waist)
            sel |= np.nan_to_num(b.leg_t, nan=2.0) < g.leg
    return sel


def _submesh(faces: np.ndarray, sel: np.ndarray):
    """Faces with all three vertices selected, largest connected piece; returns (vertex ids, faces)."""
    fmask = sel[faces].all(1)
    f = faces[fmask]
    comps = trimesh.graph.connected_components(
        trimesh.Trimesh(np.zeros((sel.size, 3)), f, process=False).face_adjacency, min_len=1
    )
    if len(comps) > 1:
        biggest = max(comps, key=len)
        f = f[np.sort(biggest)]
    ids = np.unique(f)
    remap = np.full(sel.size, -1)
    remap[ids] = np.arange(len(ids))
    return ids, remap[f]


def _fold_pattern(points: np.ndarray, rng: np.random.Generator, n: int = 6) -> np.ndarray:
    """(N,) smooth pattern in [0, 1]: a sum of random plane waves, wavelength 12-30 cm."""
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = 2 * np.pi / rng.uniform(0.12, 0.30, n)
    phase = rng.uniform(0, 2 * np.pi, n)
    s = np.sin(points @ (dirs * k[:, None]).T + phase).mean(1)
    return (s - s.min()) / max(s.max() - s.min(), 1e-9)


def _free_part(
    hem_xyz: np.ndarray,
    y_end: float,
    flare: float,
    axis_xz: np.ndarray,
    obstacles: np.ndarray,
    clearance: float,
    rng: np.random.Generator,
    ring_spacing: float = 0.02,
):
    """A flared surface hung from an ordered hem loop down to height ``y_end``.

    Args:
        hem_xyz: (C, 3) the fitted part's bottom hem, in loop order.
        y_end: hem height of the free part, metres.
        flare: radius gained per metre of drop.
        axis_xz: (2,) vertical axis the garment flares about.
        obstacles: (P, 3) points it must clear (legs and lower layers).
        clearance: distance it keeps from the obstacles, metres.
    Returns:
        (R, C, 3) ring vertices; ring 0 is the hem loop itself.
    """
    y0 = hem_xyz[:, 1]
    drop = max(float(y0.mean() - y_end), ring_spacing)
    R = max(2, int(np.ceil(drop / ring_spacing)) + 1)
    s = np.linspace(0.0, 1.0, R)[:, None]  # 0 at the hem loop, 1 at the free hem
    y = y0[None, :] * (1 - s) + y_end * s  # (R, C)
    rel = hem_xyz[:, [0, 2]] - axis_xz
    r0 = np.linalg.norm(rel, axis=1)
    ang = np.arctan2(rel[:, 1], rel[:, 0])
    direction = rel / np.maximum(r0[:, None], 1e-9)

    # Obstacle radius per (height, angle) bin, dilated over neighbouring bins.
    n_ang, dy = 180, 0.01
    o_rel = obstacles[:, [0, 2]] - axis_xz
    o_r = np.linalg.norm(o_rel, axis=1)
    o_a = np.arctan2(o_rel[:, 1], o_rel[:, 0])
    y_lo = min(y_end, float(y0.min())) - 0.05
    n_y = int(np.ceil((float(y0.max()) + 0.05 - y_lo) / dy)) + 1
    grid = np.zeros((n_y, n_ang))
    iy = np.clip(((obstacles[:, 1] - y_lo) / dy).astype(int), 0, n_y - 1)
    ia = ((o_a + np.pi) / (2 * np.pi) * n_ang).astype(int) % n_ang
    np.maximum.at(grid, (iy, ia), o_r)
    grid = scipy.ndimage.maximum_filter(grid, size=(5, 9), mode=("nearest", "wrap"))
    gy = np.clip(((y - y_lo) / dy).astype(int), 0, n_y - 1)
    ga = ((ang + np.pi) / (2 * np.pi) * n_ang).astype(int) % n_ang
    r_obs = grid[gy, np.broadcast_to(ga, gy.shape)] + clearance

    wobble = 1.0 + 0.25 * np.sin(ang[None, :] * rng.integers(5, 9) + rng.uniform(0, 2 * np.pi)) * s
    r = r0[None, :] + flare * (y0[None, :] - y) * wobble
    r = np.maximum(r, r_obs)
    r = np.maximum.accumulate(r, axis=0)  # a drape only widens going down
    # Smooth around each ring (circular) so columns over a leg do not stick out alone.
    r[1:] = scipy.ndimage.uniform_filter1d(r[1:], size=7, axis=1, mode="wrap")
    r = np.maximum(r, r_obs)
    r[0] = r0
    xz = axis_xz + r[..., None] * direction[None, :, :]
    return np.stack([xz[..., 0], y, xz[..., 1]], axis=-1)


def bridge_creases(vertices: np.ndarray, faces: np.ndarray, iterations: int = 40) -> np.ndarray:
    """Let cloth span concave creases (armpits, crotch, small of the back) instead of following them.

    Umbrella smoothing that only ever moves a vertex outwards: where the mean of its neighbours lies
    outside the surface (a concave spot) the vertex moves to it; convex places and hems stay put.
    A tensioned cloth does the same, and it keeps nested offsets from folding into each other.
    (N, 3) -> (N, 3).
    """
    v = np.array(vertices, dtype=np.float64)
    N = len(v)
    A = _adjacency(trimesh.Trimesh(v, faces, process=False))
    deg = np.asarray(A.sum(1)).ravel()
    hem = np.zeros(N, dtype=bool)
    hem[np.unique(np.concatenate(boundary_loops(faces)))] = True
    for _ in range(iterations):
        normals = trimesh.Trimesh(v, faces, process=False).vertex_normals
        delta = (A @ v) / np.maximum(deg, 1)[:, None] - v
        outward = np.einsum("ij,ij->i", delta, normals)
        move = (outward > 0) & ~hem
        v[move] += delta[move]
    return v


def _relax_stragglers(vertices, faces, inner: list[Surface], thickness: float, rounds: int = 6) -> np.ndarray:
    """Vertices that push-out could not free (caught where several layers meet in an armpit) move to
    the mean of their neighbours, which did clear, and are pushed out again."""
    v = vertices
    mesh = trimesh.Trimesh(v, faces, process=False)
    neighbours = mesh.vertex_neighbors
    for _ in range(rounds):
        bad = np.zeros(len(v), dtype=bool)
        for surface in inner:
            c = surface.clearance(v)
            bad |= c.covered & (c.distance < thickness - 1e-4)
        if not bad.any():
            break
        v = v.copy()
        for i in np.flatnonzero(bad):
            v[i] = v[neighbours[i]].mean(0)
        v, _ = push_out(v, inner, thickness, max_iterations=20)
    return v


def _grid_faces(R: int, C: int, offset: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(R - 1), np.arange(C), indexing="ij")
    a = offset + i * C + j
    b = offset + i * C + (j + 1) % C
    c = offset + (i + 1) * C + j
    d = offset + (i + 1) * C + (j + 1) % C
    return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])


def make_garment(
    g: GarmentType,
    body: BodyFrame,
    below: list[Garment],
    outer: OuterSurface,
    rng: np.random.Generator,
    color: np.ndarray,
) -> tuple[Garment, OuterSurface]:
    """Build garment ``g`` over ``body`` and the garments ``below`` it (innermost first).

    ``outer`` is the outermost surface before this garment; the one after it is returned too.
    """
    V = len(body.vertices)
    sel = _region(g, body)
    ids, faces = _submesh(body.faces, sel)
    if len(ids) == 0:
        raise ValueError(f"{g.name}: its region is empty on this body")
    n = outer.normal[ids]
    fold = _fold_pattern(body.vertices[ids], rng)
    # Cloth rests on up-facing surfaces (shoulders, the top of the buttocks): less air there.
    rest = 1.0 - 0.75 * np.clip(n[:, 1], 0.0, 1.0)
    gap = g.looseness * rest * (0.6 + 0.8 * fold)
    verts = outer.position[ids] + (g.thickness + gap)[:, None] * n
    covers = np.zeros(V, dtype=bool)
    covers[ids] = True
    free = np.zeros(len(verts), dtype=bool)

    if g.has_free_part:
        loops = boundary_loops(faces)

        # The bottom hem: the loop around the body axis (not a cuff or the neckline) lowest down.
        def score(loop):
            c = verts[loop].mean(0)
            around_axis = np.linalg.norm(c[[0, 2]] - body.axis_xz) < 0.08
            return (around_axis, -c[1])

        hem = max(loops, key=score)
        hem_xyz = verts[hem]
        y_end = body.y_hip - g.free_to * body.leg_length
        covered_parts = np.isin(body.parts, ["pelvis", "thigh_l", "thigh_r", "shin_l", "shin_r", "torso_lower"])
        obstacles_mask = covered_parts & (body.vertices[:, 1] > y_end - 0.05)
        obstacles = [outer.position[obstacles_mask]]
        for lower in below:
            obstacles.append(lower.vertices[lower.vertices[:, 1] > y_end - 0.05])
        rings = _free_part(hem_xyz, y_end, g.flare, body.axis_xz, np.concatenate(obstacles), g.thickness + 0.004, rng)
        Rn, C = rings.shape[:2]
        new = rings[1:].reshape(-1, 3)
        index = np.concatenate([hem, len(verts) + np.arange(len(new))])  # ring vertex -> garment vertex
        gf = index[_grid_faces(Rn, C, 0)]
        verts = np.concatenate([verts, new])
        # Outward winding: face normals must point away from the axis.
        tri = verts[gf]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        radial = tri.mean(1)[:, [0, 2]] - body.axis_xz
        if np.einsum("ij,ij->i", fn[:, [0, 2]], radial).sum() < 0:
            gf = gf[:, [0, 2, 1]]
        faces = np.concatenate([faces, gf])
        free = np.concatenate([free, np.ones(len(new), dtype=bool)])
        under = covered_parts & (body.vertices[:, 1] >= y_end) & (body.vertices[:, 1] <= hem_xyz[:, 1].max())
        under &= ~covers
        covers |= under

    verts = bridge_creases(verts, faces)
    # Eq. 7: whatever still sits inside the body or a lower layer is pushed out.
    inner = [Surface(body.vertices, body.faces, closed=True)] + [Surface(b.vertices, b.faces) for b in below]
    verts, _ = push_out(verts, inner, g.thickness)
    verts = _relax_stragglers(verts, faces, inner, g.thickness)

    # The next layer goes over this one: its fitted part, and for body points under the free part
    # the nearest free-part vertex.
    position, normal = outer.position.copy(), outer.normal.copy()
    garment_normals = smooth_normals(verts, faces, iterations=4)
    position[ids], normal[ids] = verts[: len(ids)], garment_normals[: len(ids)]
    if free.any():
        hanging = covers.copy()
        hanging[ids] = False
        if hanging.any():
            nearest = scipy.spatial.cKDTree(verts[free]).query(body.vertices[hanging])[1]
            position[hanging] = verts[free][nearest]
            normal[hanging] = garment_normals[free][nearest]
    garment = Garment(type=g, vertices=verts, faces=faces.astype(np.int32), free=free, covers=covers, color=color)
    return garment, OuterSurface(position, normal)
