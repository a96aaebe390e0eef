"""Body measurements after ISO 8559-1 on a body mesh in the statistical model's topology.

Input: a body in the model's topology (every fitted body and every true virtual body is one), posed
near the model's A-pose, in the station's frame (metres, +Y up, floor at y = 0, facing about +Z;
any position on the floor and any turn about the vertical are allowed), and its joint positions.

Girths are taken as a tape measure takes them: a plane section of the mesh, restricted to the
body part the tape goes round (by the model's part labels, and for a limb to the one loop around
its axis), measured as the perimeter of the 2-D convex hull of the section (a tape bridges
hollows).  Levels are found by searching (largest or smallest girth in a band); every band, offset
and radius is a fraction of stature, so a body scaled by k gives every figure times k.

Standard posture
----------------
ISO 8559-1 measures a subject standing erect.  A scanned (or fitted) body leans a little, and
linear blend skinning drags the chest wall and the shoulder with the upper arm: spreading the arms
by 0.15 rad changes the chest girth by up to 12 mm and the shoulder width and arm length by 15 mm,
a lean of 0.03 rad moves the head vertex by 3 mm and the chest girth by 3 mm, a shrug of 0.05 rad
widens the shoulders by 7 mm.  So the body is first brought to the standard posture, the mean
body's rest A-pose of the upper body: each chain below is turned about its root joint by the
rotation that takes its bone to the mean body's direction in a reference frame, every vertex by its
skin weight on the chain (the rotation skinning would apply, to first order), in this order:

- trunk (``spine_01`` and all above it) about ``spine_01``, bone ``spine_01`` -> ``neck_01``, in the
  hip frame (lateral: the hip joints' horizontal line; +Y up);
- neck (``neck_01``, ``head``), bone ``neck_01`` -> ``head``, in the trunk frame (lateral:
  ``clavicle_r`` -> ``clavicle_l``; up: ``spine_03`` -> ``neck_01``);
- each clavicle, bone to the shoulder joint, in the trunk frame;
- each arm (``upperarm_*`` and below) about the shoulder joint, bone to the elbow, in the trunk
  frame; and its twist about that bone from the elbow plane (upper arm, forearm: the elbow is bent
  about 40 degrees in the A-pose), read in full when the elbow is bent 20 degrees or more, not at
  all below 10.

The legs stay as scanned: the station's stance is fixed, hip girth depends on it as a tape's does
(legs 0.03 rad further apart: +5 mm), and bringing the thighs of a heavy body to the mean body's
direction would push them into each other.  On the mean body in its rest pose nothing moves.  A
body of another shape has bones a degree or two away from the mean directions (up to about 10 on
extreme builds), so its standard posture is turned by that much from its own rest pose: the same
turn in every pose of that body, which is what makes the figures agree across poses (and the same
turn for two bodies in the same posture, so they compare as they would as scanned); on random model
bodies in their rest pose the figures differ from the same definitions applied to that rest pose by
up to 5 mm (chest girth up to 10 mm).  Inside leg is measured on the body as scanned; everything
else on the standard posture.  ``Measurements.posture`` records the angle each chain was turned.

Definitions ("H" is stature; the quoted names are ISO 8559-1:2017's, the operational definitions on
a mesh are this module's):

- stature ("body height"): the vertex of the head (highest head vertex) above the floor y = 0,
  measured vertically, trunk and head upright (standard posture).
- neck girth ("neck girth"): girth of the neck perpendicular to the neck axis (``neck_01`` ->
  ``head``) just below the laryngeal prominence: the smallest such girth between 10 % and 90 % of the
  way up the axis, of the loop round the axis only.
- chest girth ("chest girth"; "bust girth" on a bust): horizontal girth at the fullest part of the
  chest, under the armpits, arms excluded: the largest girth of ``torso_upper`` + ``torso_lower``
  between the waist level and the armpit level (the lowest point of the faces that join an upper
  arm to the torso; below it the torso's outline is whole, and its hull bridges the hollows a tape
  bridges).
- waist girth ("waist girth"): horizontal girth at the natural waistline between the lowest rib and
  the iliac crest: the smallest girth of ``torso_upper`` + ``torso_lower`` + ``pelvis`` between the
  heights of the ``spine_01`` and ``spine_03`` joints (the lumbar spine: 0.56-0.61 H to 0.64-0.69 H).
- hip girth ("hip girth"): horizontal girth at the greatest buttock prominence, round both thighs,
  hands excluded: the largest girth of ``torso_lower`` + ``pelvis`` + ``thigh_l`` + ``thigh_r`` between
  the crotch and the waist level.
- thigh girth ("thigh girth"), left leg: girth perpendicular to the thigh axis (``thigh_l`` ->
  ``calf_l``) just below the gluteal fold, where the axis is 0.02 H below the crotch; left thigh loop.
- upper arm girth ("upper arm girth"), left arm: girth perpendicular to the upper-arm axis
  (``upperarm_l`` -> ``lowerarm_l``) midway between the acromion and the elbow (their projections on
  the axis); the upper-arm loop.
- shoulder width ("shoulder width", biacromial): straight distance between the left and right
  acromion.  The acromion is the most lateral top point of the shoulder: in the trunk's coronal
  plane through the shoulder joint, the point of the shoulder contour furthest in the direction 55
  degrees above the lateral axis (between the normals of the shoulder's top, about 73 degrees, and
  of the upper arm's outer side, about 35 degrees, in the A-pose: the corner of the shoulder); a
  soft maximum over the contour resampled every 1 mm, so that it moves continuously with the mesh
  rather than jumping from vertex to vertex.
- arm length ("arm length"), left arm: acromion to elbow (``lowerarm_l`` joint) plus elbow to wrist
  (``hand_l`` joint), straight segments along the arm.
- inside leg ("inside leg length", crotch height): the crotch, the lowest point of the pelvis
  surface in the mid-sagittal plane (through the midpoint of the hip joints, normal to the line
  between them), above the floor, measured vertically.
"""

from __future__ import annotations

import dataclasses
import math
import weakref

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError

from pipeline.body.model import BodyModel
from pipeline.geometry import rodrigues

# Bands, offsets and radii as fractions of stature H (so that measurements scale with the body).
NECK_BAND = (0.10, 0.90)  # fractions of the neck_01 -> head axis
THIGH_BELOW_CROTCH = 0.02
ACROMION_ELEVATION = math.radians(55.0)
ACROMION_RADIUS = 0.06  # shoulder contour considered: within this distance of the shoulder joint
ACROMION_SOFTNESS = 0.0015  # temperature of the soft maximum
ACROMION_RESAMPLE = 0.0006  # contour resampling step (1 mm on a 1.7 m body)
SEARCH_STEP = 0.006  # grid step of the level searches (1 cm)
SEARCH_TOL = 1e-4  # level tolerance of the refinement (0.2 mm)

NAMES = (
    "stature",
    "neck_girth",
    "chest_girth",
    "waist_girth",
    "hip_girth",
    "thigh_girth",
    "upper_arm_girth",
    "shoulder_width",
    "arm_length",
    "inside_leg",
)


@dataclasses.dataclass(frozen=True)
class Measurements:
    """ISO 8559-1 body measurements, metres (definitions in the module docstring).

    Attributes:
        stature, neck_girth, chest_girth, waist_girth, hip_girth, thigh_girth (left leg),
        upper_arm_girth (left arm), shoulder_width, arm_length (left arm), inside_leg: metres.
        landmarks: name -> (3,) point, metres, in the input frame: ``head_vertex``, ``crotch``,
            ``acromion_l``, ``acromion_r``, ``elbow_l``, ``wrist_l``.
        planes: name -> (origin (3,), unit normal (3,)) of each girth's section plane (``neck``,
            ``chest``, ``waist``, ``hip``, ``thigh``, ``upper_arm``), in the standard posture.
        posture: name -> angle (rad) each chain was turned to reach the standard posture
            (``trunk``, ``neck``, ``clavicle_l``, ``clavicle_r``, ``arm_l``, ``arm_r``).
    """

    stature: float
    neck_girth: float
    chest_girth: float
    waist_girth: float
    hip_girth: float
    thigh_girth: float
    upper_arm_girth: float
    shoulder_width: float
    arm_length: float
    inside_leg: float
    landmarks: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)
    planes: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)
    posture: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def values(self) -> dict[str, float]:
        """Measurement name -> metres."""
        return {n: float(getattr(self, n)) for n in NAMES}

    def to_dict(self) -> dict:
        """JSON-ready: ``<name>_mm`` in millimetres rounded to 0.1, plus ``landmarks`` (name ->
        [x, y, z] metres), ``planes`` (name -> {"origin": metres, "normal": unit}) and ``posture``
        (name -> radians)."""
        out: dict = {f"{n}_mm": round(1000.0 * v, 1) for n, v in self.values().items()}
        out["landmarks"] = {k: [round(float(c), 5) for c in p] for k, p in self.landmarks.items()}
        out["planes"] = {
            k: {"origin": [round(float(c), 5) for c in o], "normal": [round(float(c), 6) for c in n]}
            for k, (o, n) in self.planes.items()
        }
        out["posture"] = {k: round(float(a), 5) for k, a in self.posture.items()}
        return out


# ---- per-model precomputation --------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Group:
    """The faces of some body parts, on their own vertex subset: ``verts`` (n,) global indices,
    ``faces`` (F_g, 3) local indices."""

    verts: np.ndarray
    faces: np.ndarray


@dataclasses.dataclass(frozen=True)
class _Chain:
    """A joint chain the standard posture turns: ``root`` joint, ``joints`` (k,) indices of the root
    and its descendants, ``weight`` (V,) total skin weight of each vertex on them, ``moving`` (m,)
    vertices with non-zero weight."""

    root: int
    joints: np.ndarray
    weight: np.ndarray
    moving: np.ndarray


@dataclasses.dataclass(frozen=True)
class _Rig:
    """What the measurements need from the model, computed once per model."""

    joint: dict  # name -> index
    groups: dict  # name -> _Group
    chains: dict  # chain name (see _BONE) -> _Chain
    standard: dict  # chain name -> (3,) standard bone direction in its reference frame's coordinates
    head_vertices: np.ndarray  # (Vh,)
    seam: dict  # "l"/"r" -> vertices of the faces joining upper arm and torso


_RIGS: "weakref.WeakKeyDictionary[BodyModel, _Rig]" = weakref.WeakKeyDictionary()

_BONE = {  # chain -> (root joint, the joint its bone points to), in the order they are turned
    "trunk": ("spine_01", "neck_01"),
    "neck": ("neck_01", "head"),
    "clavicle_l": ("clavicle_l", "upperarm_l"),
    "clavicle_r": ("clavicle_r", "upperarm_r"),
    "arm_l": ("upperarm_l", "lowerarm_l"),
    "arm_r": ("upperarm_r", "lowerarm_r"),
}
_FOREARM = {"arm_l": ("lowerarm_l", "hand_l"), "arm_r": ("lowerarm_r", "hand_r")}
# Elbow flexion (angle between upper arm and forearm) below which the arm's twist is not read from
# the elbow plane, and above which it fully is; the rest A-pose has about 40 degrees.
TWIST_FLEXION = (math.radians(10.0), math.radians(20.0))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _hip_frame(J: np.ndarray, idx: dict) -> np.ndarray:
    """(3, 3) columns: lateral (right -> left hip joint, horizontal), +Y up, front."""
    x = J[idx["thigh_l"]] - J[idx["thigh_r"]]
    x = _unit(np.array([x[0], 0.0, x[2]]))
    y = np.array([0.0, 1.0, 0.0])
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _trunk_frame(J: np.ndarray, idx: dict) -> np.ndarray:
    """(3, 3) columns: lateral (right -> left clavicle joint), up (spine_03 -> neck_01), front.
    All three joints are children of ``spine_03``: the frame turns with the upper trunk only."""
    x = _unit(J[idx["clavicle_l"]] - J[idx["clavicle_r"]])
    y = J[idx["neck_01"]] - J[idx["spine_03"]]
    y = _unit(y - (y @ x) * x)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _reference_frame(chain: str, J: np.ndarray, idx: dict) -> np.ndarray:
    return _hip_frame(J, idx) if chain == "trunk" else _trunk_frame(J, idx)


def _rest_directions(J0: np.ndarray, idx: dict) -> dict:
    """Chain name -> (3,) bone direction of rest joints ``J0`` (J, 3) in its reference frame's
    coordinates, and for each arm ``<name>_elbow`` -> the elbow plane's normal (for its twist)."""
    standard = {
        name: _reference_frame(name, J0, idx).T @ _unit(J0[idx[tip]] - J0[idx[root]])
        for name, (root, tip) in _BONE.items()
    }
    for name, (elbow, wrist) in _FOREARM.items():
        root, _ = _BONE[name]
        n = np.cross(J0[idx[elbow]] - J0[idx[root]], J0[idx[wrist]] - J0[idx[elbow]])
        standard[name + "_elbow"] = _trunk_frame(J0, idx).T @ _unit(n)
    return standard


def _rig(model: BodyModel) -> _Rig:
    rig = _RIGS.get(model)
    if rig is not None:
        return rig
    idx = {n: i for i, n in enumerate(model.joint_names)}
    F = model.faces

    def group(*parts, below: float | None = None):
        keep = model.part_mask(*parts)
        if below is not None:  # only the part of the head below this height on the mean body
            keep &= ~model.part_mask("head") | (model.template[:, 1] < below)
        faces = F[keep[F].all(axis=1)]
        verts, local = np.unique(faces, return_inverse=True)
        return _Group(verts, local.reshape(-1, 3))

    groups = {
        "waist": group("torso_upper", "torso_lower", "pelvis"),
        "chest": group("torso_upper", "torso_lower"),
        "hip": group("torso_lower", "pelvis", "thigh_l", "thigh_r"),
        # the head's lower part only (jaw, chin, back of the skull): the neck's sections can reach it
        "neck": group("neck", "head", "torso_upper", below=float(model.joints()[idx["head"], 1]) + 0.05),
        "crotch": group("pelvis"),
        "thigh_l": group("thigh_l"),
        "thigh_l_pelvis": group("thigh_l", "pelvis"),
        "upperarm_l": group("upperarm_l"),
        "shoulder_l": group("torso_upper", "upperarm_l", "neck"),
        "shoulder_r": group("torso_upper", "upperarm_r", "neck"),
    }
    chains = {}
    for name, (root, _) in _BONE.items():
        members = {idx[root]}
        for j in range(model.n_joints):  # parents come before children
            if model.parents[j] in members:
                members.add(j)
        joints = np.array(sorted(members))
        weight = (np.isin(model.skin_indices, joints) * model.skin_weights).sum(axis=1)
        chains[name] = _Chain(idx[root], joints, weight, np.flatnonzero(weight > 0))
    standard = _rest_directions(model.joints(), idx)
    torso = model.part_mask("torso_upper")
    seam = {}
    for s in "lr":
        arm = model.part_mask(f"upperarm_{s}")
        seam[s] = np.unique(F[arm[F].any(axis=1) & torso[F].any(axis=1)])
    rig = _Rig(
        joint=idx,
        groups=groups,
        chains=chains,
        standard=standard,
        head_vertices=np.flatnonzero(model.part_mask("head")),
        seam=seam,
    )
    _RIGS[model] = rig
    return rig


# ---- standard posture ----------------------------------------------------------------------------


def _swing(u: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 3) smallest rotation taking unit vector ``u`` to unit vector ``target``."""
    axis = np.cross(u, target)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3)
    return rodrigues(axis / s * math.atan2(s, float(u @ target)))


def _elbow_twist(J, idx, name, P, normal_std, axis) -> np.ndarray:
    """(3, 3) rotation about ``axis`` (the standard upper-arm direction) that turns the elbow plane
    (upper arm, forearm) of the already swung arm to its standard orientation ``normal_std``.  Read
    in full when the elbow is bent by TWIST_FLEXION[1] or more, not at all below TWIST_FLEXION[0]."""
    elbow, wrist = _FOREARM[name]
    u = _unit(J[idx[elbow]] - P)
    f = _unit(J[idx[wrist]] - J[idx[elbow]])
    n = np.cross(u, f)
    sin_flex = float(np.linalg.norm(n))
    lo, hi = math.sin(TWIST_FLEXION[0]), math.sin(TWIST_FLEXION[1])
    trust = min(1.0, max(0.0, (sin_flex - lo) / (hi - lo)))
    if trust == 0.0:
        return np.eye(3)
    n = _swing(u, axis) @ (n / sin_flex)
    a = n - (n @ axis) * axis
    b = normal_std - (normal_std @ axis) * axis
    psi = math.atan2(float(np.cross(a, b) @ axis), float(a @ b))
    return rodrigues(axis * psi * trust)


def _turn(V_in: np.ndarray, J_in: np.ndarray, rig: _Rig, standard: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    """Turn every chain of :data:`_BONE` to the ``standard`` directions (see :func:`standard_posture`)."""
    idx = rig.joint
    V = np.array(V_in, dtype=np.float64)
    J = np.array(J_in, dtype=np.float64)
    turned = {}
    for name, (root, tip) in _BONE.items():  # trunk first: the other frames follow it
        chain = rig.chains[name]
        P = J[chain.root].copy()
        frame = _reference_frame(name, J, idx)
        target = frame @ standard[name]
        R = _swing(_unit(J[idx[tip]] - P), target)
        if name in _FOREARM:
            R = _elbow_twist(J, idx, name, P, frame @ standard[name + "_elbow"], target) @ R
        turned[name] = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
        mv = chain.moving
        V[mv] += chain.weight[mv, None] * ((V[mv] - P) @ (R - np.eye(3)).T)
        J[chain.joints] = P + (J[chain.joints] - P) @ R.T
    return V, J, turned


def standard_posture(vertices: np.ndarray, joints: np.ndarray, model: BodyModel) -> tuple[np.ndarray, np.ndarray, dict]:
    """Bring a body to the standard posture (see the module docstring).

    Args:
        vertices: (V, 3) posed body in model topology.  joints: (J, 3) its joint positions.
        model: the body model.
    Returns:
        vertices (V, 3) and joints (J, 3) in the standard posture, and chain name -> angle turned (rad).
    """
    rig = _rig(model)
    return _turn(vertices, joints, rig, rig.standard)


# ---- plane sections and tape girths --------------------------------------------------------------


@dataclasses.dataclass
class Section:
    """A plane section of a triangle set.

    Attributes:
        points: (N, 2, 3) segment end points.
        edges: (N, 2, 2) vertex index pairs of the crossed edges (indices into the cut vertices).
        t: (N, 2) position of each end point along its edge, 0 at ``edges[..., 0]``.
        component: (N,) label of the connected loop each segment belongs to (None if not asked).
    """

    points: np.ndarray
    edges: np.ndarray
    t: np.ndarray
    component: np.ndarray | None


def _cut(vertices: np.ndarray, faces: np.ndarray, d: np.ndarray, loops: bool) -> Section:
    """Section of ``faces`` at the zero level of ``d`` (V,), the signed distance of each vertex."""
    pos = d[faces] > 0
    npos = pos.sum(axis=1)
    hit = (npos == 1) | (npos == 2)
    fc, pc = faces[hit], pos[hit]
    # the vertex alone on its side of the plane: both of its edges cross
    lone = np.where(npos[hit] == 1, np.argmax(pc, axis=1), np.argmin(pc, axis=1))
    r = np.arange(len(fc))
    a = fc[r, lone]
    others = np.stack([fc[r, (lone + 1) % 3], fc[r, (lone + 2) % 3]], axis=1)  # (N, 2)
    da = d[a][:, None]
    t = da / (da - d[others])  # the two ends are on opposite sides: no zero denominator
    pa = vertices[a][:, None, :]
    points = pa + t[..., None] * (vertices[others] - pa)
    edges = np.stack([np.broadcast_to(a[:, None], others.shape), others], axis=2)
    component = None
    if loops:
        n = len(fc)
        if n:
            key = np.sort(edges, axis=2)
            key = key[..., 0].astype(np.int64) * len(vertices) + key[..., 1]
            uniq, inv = np.unique(key.ravel(), return_inverse=True)
            inv = inv.reshape(n, 2)
            graph = coo_matrix((np.ones(n), (inv[:, 0], inv[:, 1])), shape=(len(uniq), len(uniq)))
            component = connected_components(graph, directed=False)[1][inv[:, 0]]
        else:
            component = np.zeros(0, dtype=np.int64)
    return Section(points, edges, t, component)


def section(
    vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, normal: np.ndarray, loops: bool = True
) -> Section:
    """Plane section of a triangle set, segments grouped into connected loops.

    Args:
        vertices: (V, 3).  faces: (F, 3) the triangles to cut.
        origin: (3,) a point of the plane.  normal: (3,) its unit normal.
        loops: also label the connected loops.
    Returns:
        :class:`Section` with N segments (N = 0 when the plane misses the faces).
    """
    return _cut(vertices, faces, (vertices - origin) @ normal, loops)


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal in-plane axes for a unit normal."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(np.cross(normal, helper))
    return np.stack([e1, np.cross(normal, e1)])


def hull_perimeter(points_2d: np.ndarray) -> float:
    """Perimeter of the convex hull of (N, 2) points; NaN for fewer than 3 or collinear points."""
    if len(points_2d) < 3:
        return float("nan")
    try:
        return float(ConvexHull(points_2d).area)  # in 2-D, ``area`` is the perimeter
    except QhullError:
        return float("nan")


def _inside_hull(points_2d: np.ndarray, c: np.ndarray) -> bool:
    if len(points_2d) < 3:
        return False
    try:
        eq = ConvexHull(points_2d).equations
    except QhullError:
        return False
    return bool(np.all(eq[:, :2] @ c + eq[:, 2] <= 0.0))


def tape_girth(
    vertices: np.ndarray,
    faces: np.ndarray,
    origin: np.ndarray,
    normal: np.ndarray,
    around: np.ndarray | None = None,
    exclude: np.ndarray | None = None,
) -> float:
    """Girth of a plane section as a tape takes it: convex-hull perimeter of the section.

    Args:
        vertices: (V, 3).  faces: (F, 3) the triangles the tape goes round.
        origin: (3,) a point of the plane.  normal: (3,) unit normal.
        around: optional (3,) point in the plane: keep only the loop(s) whose hull contains it.
        exclude: optional (3,) point: with ``around``, NaN if a kept loop's hull contains this too
            (the loop runs round more than the one limb).
    Returns:
        metres; NaN when the plane misses the faces (or no loop contains ``around``).
    """
    sec = section(vertices, faces, origin, normal, loops=around is not None)
    if len(sec.points) < 2:
        return float("nan")
    basis = plane_basis(normal)
    p2 = (sec.points - origin) @ basis.T  # (N, 2, 2)
    if around is not None:
        c = (around - origin) @ basis.T
        x = None if exclude is None else (exclude - origin) @ basis.T
        keep = np.zeros(len(p2), dtype=bool)
        for k in np.unique(sec.component):
            m = sec.component == k
            if _inside_hull(p2[m].reshape(-1, 2), c):
                if x is not None and _inside_hull(p2[m].reshape(-1, 2), x):
                    return float("nan")
                keep |= m
        p2 = p2[keep]
    return hull_perimeter(p2.reshape(-1, 2))


def _level_girth(vertices: np.ndarray, faces: np.ndarray, y: float) -> float:
    """Horizontal tape girth at height ``y`` (the fast path of :func:`tape_girth` for +Y normals)."""
    sec = _cut(vertices, faces, vertices[:, 1] - y, loops=False)
    return hull_perimeter(sec.points[..., [0, 2]].reshape(-1, 2))


def _extremum(f, lo: float, hi: float, step: float, tol: float, maximum: bool) -> tuple[float, float]:
    """Where ``f`` is largest (or smallest) on [lo, hi]: a grid, then a bounded refinement between
    the best grid point's neighbours.  Returns (argument, value)."""
    sign = -1.0 if maximum else 1.0
    n = max(3, int(math.ceil((hi - lo) / step)) + 1)
    xs = np.linspace(lo, hi, n)
    vals = np.array([f(x) for x in xs])
    score = np.where(np.isfinite(vals), sign * vals, np.inf)
    i = int(np.argmin(score))
    if not np.isfinite(score[i]):
        raise ValueError("no section of the body in a search band; is this an upright body in the model's topology?")

    def g(x):
        v = f(x)
        return sign * v if np.isfinite(v) else np.inf

    res = minimize_scalar(
        g, bounds=(xs[max(i - 1, 0)], xs[min(i + 1, n - 1)]), method="bounded", options={"xatol": tol}
    )
    if np.isfinite(res.fun) and res.fun < score[i]:
        return float(res.x), float(sign * res.fun)
    return float(xs[i]), float(vals[i])


# ---- landmarks -----------------------------------------------------------------------------------


def _acromion(
    V: np.ndarray, V_in: np.ndarray, g: _Group, S: np.ndarray, lateral, up, front, H
) -> tuple[np.ndarray, np.ndarray]:
    """Acromion on the standard-posture mesh ``V``, and the same surface point on the input mesh."""
    Vg = V[g.verts]
    sec = section(Vg, g.faces, S, front, loops=False)
    rel = sec.points - S  # (N, 2, 3)
    near = (np.linalg.norm(rel, axis=2) < ACROMION_RADIUS * H).all(axis=1) & ((rel @ up) > 0).all(axis=1)
    if not near.any():
        raise ValueError(
            "no shoulder contour near the shoulder joint; is this a body in the model's topology near the A-pose?"
        )
    # resample the contour every ~1 mm so that the soft maximum is smooth along it
    seg = sec.points[near]
    n = np.maximum(1, np.ceil(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1) / (ACROMION_RESAMPLE * H))).astype(int)
    which = np.repeat(np.arange(len(seg)), n)
    frac = (np.arange(which.size) - np.repeat(np.cumsum(n) - n, n) + 0.5) / np.repeat(n, n)
    pts = seg[which, 0] + frac[:, None] * (seg[which, 1] - seg[which, 0])
    direction = math.cos(ACROMION_ELEVATION) * lateral + math.sin(ACROMION_ELEVATION) * up
    h = pts @ direction
    w = np.exp((h - h.max()) / (ACROMION_SOFTNESS * H))
    w /= w.sum()
    # the same weights on the same edge points of the input mesh
    e, t = g.verts[sec.edges[near]], sec.t[near]
    ends = V_in[e[..., 0]] + t[..., None] * (V_in[e[..., 1]] - V_in[e[..., 0]])  # (n, 2, 3)
    pts_in = ends[which, 0] + frac[:, None] * (ends[which, 1] - ends[which, 0])
    return w @ pts, w @ pts_in


def _crotch(V: np.ndarray, g: _Group, J: np.ndarray, idx: dict) -> np.ndarray:
    """Lowest point of the pelvis surface in the mid-sagittal plane between the hip joints."""
    hip_l, hip_r = J[idx["thigh_l"]], J[idx["thigh_r"]]
    across = hip_l - hip_r
    across = _unit(np.array([across[0], 0.0, across[2]]))
    sec = section(V[g.verts], g.faces, (hip_l + hip_r) / 2, across, loops=False)
    if len(sec.points) == 0:
        raise ValueError("no pelvis surface between the hip joints; is this a body in the model's topology?")
    p = sec.points.reshape(-1, 3)
    return p[np.argmin(p[:, 1])]


def _check(vertices, joints, model: BodyModel) -> tuple[np.ndarray, np.ndarray]:
    V = np.asarray(vertices, dtype=np.float64)
    J = np.asarray(joints, dtype=np.float64)
    if V.shape != (model.n_vertices, 3):
        raise ValueError(
            f"vertices must be ({model.n_vertices}, 3), a body in the model's topology; got shape {V.shape}"
        )
    if J.shape != (model.n_joints, 3):
        raise ValueError(f"joints must be ({model.n_joints}, 3), one per rig joint; got shape {J.shape}")
    if not np.all(np.isfinite(V)):
        raise ValueError(
            f"vertices contain NaN or inf ({int((~np.isfinite(V)).any(axis=1).sum())} of {len(V)} vertices)"
        )
    if not np.all(np.isfinite(J)):
        raise ValueError(f"joints contain NaN or inf ({int((~np.isfinite(J)).any(axis=1).sum())} of {len(J)} joints)")
    top = float(V[:, 1].max())
    if not 0.5 < top < 3.0:
        raise ValueError(f"the body's top is at y = {top:.3f}; expected metres, +Y up, feet on y = 0")
    return V, J


# ---- the measurements ----------------------------------------------------------------------------


def measure(vertices: np.ndarray, joints: np.ndarray, model: BodyModel) -> Measurements:
    """ISO 8559-1 measurements of one body (definitions in the module docstring).

    Args:
        vertices: (V, 3) float body vertices in the model's topology, metres, +Y up, floor y = 0.
        joints: (J, 3) float joint positions of that body, in the rig's order.
        model: the :class:`BodyModel` whose topology, part labels and skin weights the body shares.
    Returns:
        :class:`Measurements`.
    Raises:
        ValueError: wrong vertex or joint count, NaN or inf, or a body that is not upright in metres.
    """
    V_in, J_in = _check(vertices, joints, model)
    rig = _rig(model)
    idx, G = rig.joint, rig.groups
    V, J, turned = standard_posture(V_in, J_in, model)
    up_w = np.array([0.0, 1.0, 0.0])
    landmarks: dict[str, np.ndarray] = {}
    planes: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    # Stature: the vertex of the head above the floor (the trunk upright).
    top = rig.head_vertices[np.argmax(V[rig.head_vertices, 1])]
    H = float(V[top, 1])
    landmarks["head_vertex"] = V_in[top].copy()
    step, tol = SEARCH_STEP * H, SEARCH_TOL * H

    # Inside leg on the body as scanned; the crotch of the standard posture bounds the hip search.
    landmarks["crotch"] = _crotch(V_in, G["crotch"], J_in, idx)
    inside_leg = float(landmarks["crotch"][1])
    y_crotch = float(_crotch(V, G["crotch"], J, idx)[1])

    # Horizontal girths of the trunk.
    centre = (J[idx["thigh_l"]] + J[idx["thigh_r"]]) / 2
    level = lambda y: np.array([centre[0], y, centre[2]])  # noqa: E731 - a point of the level plane

    def level_girth(name):
        g = G[name]
        Vg = V[g.verts]
        return lambda y: _level_girth(Vg, g.faces, y)

    y_waist, waist = _extremum(
        level_girth("waist"), J[idx["spine_01"], 1], J[idx["spine_03"], 1], step, tol, maximum=False
    )
    y_hip, hip = _extremum(level_girth("hip"), y_crotch, y_waist, step, tol, maximum=True)
    y_armpit = float(min(V[rig.seam[s], 1].min() for s in "lr"))  # below it the torso outline is whole
    if y_armpit <= y_waist + step:
        raise ValueError(
            f"armpits (y = {y_armpit:.3f}) at or below the waist (y = {y_waist:.3f}); is the body upright in an A-pose?"
        )
    y_chest, chest = _extremum(level_girth("chest"), y_waist, y_armpit, step, tol, maximum=True)
    for name, y in (("waist", y_waist), ("hip", y_hip), ("chest", y_chest)):
        planes[name] = (level(y), up_w.copy())

    # Neck: the smallest girth perpendicular to the neck axis.
    n0 = J[idx["neck_01"]]
    neck_axis = J[idx["head"]] - n0
    neck_len = float(np.linalg.norm(neck_axis))
    neck_axis = neck_axis / neck_len
    Vn, gn = V[G["neck"].verts], G["neck"].faces
    s_neck, neck = _extremum(
        lambda s: tape_girth(Vn, gn, n0 + s * neck_axis, neck_axis, around=n0 + s * neck_axis),
        NECK_BAND[0] * neck_len,
        NECK_BAND[1] * neck_len,
        step,
        tol,
        maximum=False,
    )
    planes["neck"] = (n0 + s_neck * neck_axis, neck_axis)

    # Acromions (in the trunk frame of the standard posture) and shoulder width.
    T = _trunk_frame(J, idx)
    acromion = {}
    for s, sign in (("l", 1.0), ("r", -1.0)):
        S = J[idx[f"upperarm_{s}"]]
        acromion[s], landmarks[f"acromion_{s}"] = _acromion(
            V, V_in, G[f"shoulder_{s}"], S, sign * T[:, 0], T[:, 1], T[:, 2], H
        )
    shoulder_width = float(np.linalg.norm(acromion["l"] - acromion["r"]))

    # Left arm: length and upper-arm girth midway between acromion and elbow.
    S, E, W = J[idx["upperarm_l"]], J[idx["lowerarm_l"]], J[idx["hand_l"]]
    arm_length = float(np.linalg.norm(E - acromion["l"]) + np.linalg.norm(W - E))
    landmarks["elbow_l"] = J_in[idx["lowerarm_l"]].copy()
    landmarks["wrist_l"] = J_in[idx["hand_l"]].copy()
    ua = E - S
    ua_len = float(np.linalg.norm(ua))
    ua = ua / ua_len
    p_arm = S + ((acromion["l"] - S) @ ua + ua_len) / 2 * ua
    g = G["upperarm_l"]
    upper_arm = tape_girth(V[g.verts], g.faces, p_arm, ua, around=p_arm)
    planes["upper_arm"] = (p_arm, ua)

    # Left thigh just below the gluteal fold.
    K = J[idx["thigh_l"]]
    th = _unit(J[idx["calf_l"]] - K)
    p_thigh = K + ((y_crotch - THIGH_BELOW_CROTCH * H) - K[1]) / th[1] * th
    # the loop may run over the pelvis label on the inner side; never round both legs
    K_r = J[idx["thigh_r"]]
    th_r = _unit(J[idx["calf_r"]] - K_r)
    other = K_r + ((p_thigh[1] - K_r[1]) / th_r[1]) * th_r  # the right thigh's axis at that height
    thigh = float("nan")
    for name in ("thigh_l_pelvis", "thigh_l"):
        g = G[name]
        thigh = tape_girth(V[g.verts], g.faces, p_thigh, th, around=p_thigh, exclude=other)
        if np.isfinite(thigh):
            break
    planes["thigh"] = (p_thigh, th)

    values = dict(
        stature=H,
        neck_girth=neck,
        chest_girth=chest,
        waist_girth=waist,
        hip_girth=hip,
        thigh_girth=thigh,
        upper_arm_girth=upper_arm,
        shoulder_width=shoulder_width,
        arm_length=arm_length,
        inside_leg=inside_leg,
    )
    bad = [k for k, v in values.items() if not np.isfinite(v)]
    if bad:
        raise ValueError(
            f"could not measure {', '.join(bad)}: no loop round the limb axis; is this a body in the model's topology near the A-pose?"
        )
    return Measurements(**values, landmarks=landmarks, planes=planes, posture=turned)
