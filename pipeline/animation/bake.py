"""Animate a dressed character from a motion and bake the result: the Animation artifact.

Per frame f (at the simulation rate, ``SimSettings.fps``; the motion is resampled to it):

1. skinning matrices A_j(f) (``pipeline.animation.skinning.skinning_matrices``) move the body and
   every layer by linear blend skinning with their own weights (Eq. 3; the layers' weights from
   ``pipeline.animation.garment_weights``): Mesh_LBS;
2. ``lbs`` mode stops there.  ``physics`` and ``blend`` step the cloth simulation
   (``pipeline.animation.cloth``) one frame while the body moves from frame f-1 to f: Mesh_physical;
3. ``blend`` mixes the two with Eq. 8 and the physics weights of Eq. 9 (``paper``) or the smooth
   per-vertex weights (``smooth``) (``pipeline.animation.blend``), cleans the result up (pushed
   out of the body and of the lower layers, stretch relaxed: blending two meshes can cross the
   body wherever either does; :meth:`pipeline.animation.cloth.ClothSim.project`), and restarts
   the simulation from it.

Before any of it the arms are raised just clear of the dressed torso (:func:`clear_arms`,
:func:`layer_clearance`): motion capture retargeted by joint angles puts the arms of a body broader
than the performer's, or one in a coat, into the chest, where no cloth can be.

Before the clip, a warm-up (not part of the output) carries the character from its scanned pose
to the clip's first pose with an ease-in-out over ``warmup`` seconds and holds it for ``settle``
seconds while the root accelerates uniformly to the clip's first-frame speed
(:func:`warmup_sequence`), so the cloth starts from its scanned rest shape and arrives at frame 0
moving with the body, not left behind by a clip that starts mid-stride.

Measured per frame (:class:`QualityMeter`, open3d, independent of the simulator's contacts): the
share of garment vertices inside the body (occupancy of the closed body) or behind a lower layer
(on its back side by the pseudonormal at the closest point, not counting closest points on that
layer's hem); edge strain |l - l_0| / l_0 over
every edge against the rest (scanned) lengths; for a coat, how far its shoulder region hangs
below where skinning would carry it (the shoulder drop).

The Animation artifact (its type, ANIM_DIR writer and reader, frame conventions) is
:mod:`pipeline.formats.animation`.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np
import warp as wp

from pipeline.animation.blend import blend, physics_weights
from pipeline.animation.cloth import ClothSim, LayerSpec, SimSettings, cloth_params
from pipeline.animation.garment_weights import edges_of, garment_weights
from pipeline.animation.sim_mesh import Embedder
from pipeline.animation.skinning import skinning_matrices, world_joint_transforms
from pipeline.body.model import BodyModel, skin_vertices
from pipeline.formats.animation import AnimatedLayer, Animation
from pipeline.formats.character import Character

MODES = ("blend", "lbs", "physics")
WEIGHTINGS = ("smooth", "paper")


# ---- motion at the simulation rate --------------------------------------------------------------
def _quat(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 4) quaternions xyzw."""
    th = np.linalg.norm(aa, axis=-1, keepdims=True)
    k = aa / np.where(th < 1e-12, 1.0, th)
    return np.concatenate([k * np.sin(th / 2), np.cos(th / 2)], axis=-1)


def _axis_angle(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions xyzw -> (..., 3) axis-angle (angle in [0, pi])."""
    q = np.where(q[..., 3:4] < 0, -q, q)
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    return q[..., :3] * np.where(s < 1e-12, 2.0, angle / np.where(s < 1e-12, 1.0, s))


def interpolate_poses(p0: np.ndarray, p1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-joint normalised quaternion interpolation from pose p0 (J, 3) to p1 (J, 3) at t (T,): (T, J, 3)."""
    q0, q1 = _quat(np.asarray(p0, dtype=np.float64)), _quat(np.asarray(p1, dtype=np.float64))
    q1 = np.where((q0 * q1).sum(-1, keepdims=True) < 0, -q1, q1)
    t = np.asarray(t, dtype=np.float64)[:, None, None]
    q = (1 - t) * q0[None] + t * q1[None]
    return _axis_angle(q / np.linalg.norm(q, axis=-1, keepdims=True))


def resample_motion(poses: np.ndarray, root: np.ndarray, fps_in: float, fps_out: float, seconds: float | None = None):
    """A motion (F, J, 3) poses and (F, 3) root path at ``fps_in`` resampled to ``fps_out``.

    Returns:
        poses (F', J, 3), root (F', 3), with F' = floor(duration fps_out) + 1 frames (duration cut
        to ``seconds`` when given).
    """
    F = len(poses)
    duration = (F - 1) / fps_in
    if seconds is not None:
        duration = min(duration, float(seconds))
    n = int(np.floor(duration * fps_out + 1e-9)) + 1
    src = np.arange(n) / fps_out * fps_in
    i0 = np.clip(np.floor(src).astype(int), 0, F - 1)
    i1 = np.clip(i0 + 1, 0, F - 1)
    a = src - i0
    q0, q1 = _quat(poses[i0]), _quat(poses[i1])
    q1 = np.where((q0 * q1).sum(-1, keepdims=True) < 0, -q1, q1)
    q = (1 - a)[:, None, None] * q0 + a[:, None, None] * q1
    out = _axis_angle(q / np.linalg.norm(q, axis=-1, keepdims=True))
    r = (1 - a)[:, None] * root[i0] + a[:, None] * root[i1]
    return out, r


def warmup_sequence(pose_from: np.ndarray, pose_to: np.ndarray, root_to: np.ndarray, fps: float, warmup: float, settle: float,
                    root_velocity: np.ndarray | None = None):  # fmt: skip
    """Poses (W, J, 3) and root path (W, 3) from the scanned pose (root at 0) to the first clip pose
    with a smoothstep ease over ``warmup`` seconds, then held for ``settle`` seconds.

    With ``root_velocity`` v_0 (3,) m/s (the clip's speed at its first frame), the held pose does
    not stand still and then jump to the clip's speed at frame 0 (an infinite acceleration that
    leaves every free garment behind, stretched from its waistband): over the settle time T the
    root accelerates uniformly from rest to v_0 and arrives at the first clip position r_0,

        r(t) = r_0 - v_0 T / 2 + v_0 t^2 / (2 T),   0 <= t <= T,

    the ease bringing it from 0 to r_0 - v_0 T / 2 first; the held frames are t = 0, dt, ..., T - dt
    (dt = 1 / fps), so the clip's frame 0 is t = T, one frame on at about v_0, not a repeat."""
    nw, ns = round(warmup * fps), round(settle * fps)
    t = np.r_[(np.arange(1, nw + 1) / max(nw, 1)), np.ones(ns)] if nw + ns else np.zeros(0)
    s = t * t * (3 - 2 * t)
    root_to = np.asarray(root_to, dtype=np.float64)
    v0 = np.zeros(3) if root_velocity is None or ns == 0 else np.asarray(root_velocity, dtype=np.float64)
    T = ns / fps
    start = root_to - 0.5 * T * v0
    root = s[:, None] * start[None]
    if ns:
        ts = np.arange(ns) / fps
        root[nw:] = start[None] + (ts * ts / (2.0 * T))[:, None] * v0[None]
    return interpolate_poses(pose_from, pose_to, s), root


# ---- arms clear of the dressed torso ------------------------------------------------------------
def _world_rotate(model: BodyModel, poses: np.ndarray, G: np.ndarray, j: int, Q: np.ndarray) -> np.ndarray:
    """Local axis-angle (F, 3) of joint j after turning it by world rotations Q (F, 3, 3) about itself."""
    from scipy.spatial.transform import Rotation

    O = model.rest_rotations[j]
    Wp = G[:, model.parents[j], :3, :3]
    Rj = O @ Rotation.from_rotvec(poses[:, j]).as_matrix() @ O.T
    Rn = np.swapaxes(Wp, -1, -2) @ Q @ Wp @ Rj
    return Rotation.from_matrix(O.T @ Rn @ O).as_rotvec()


def clear_arms(
    model: BodyModel,
    betas: np.ndarray,
    poses: np.ndarray,
    clearance: float,
    iterations: int = 3,
    max_angle: float = 0.8,
):
    """Raise each arm just enough that it clears the torso, hips and thighs by ``clearance``.

    Motion capture is retargeted by joint angles: on a body broader than the performer's (or one
    wearing a coat) arms that hung free sink into the chest and the hips, and no cloth can be
    between them.  Per frame and arm, with u_i the arm vertices (from half way down the upper arm:
    forearm, hand) and d_i their distance to the nearest torso, pelvis or thigh vertex (away from
    the armpit, which the upper arm always touches), the upper
    arm turns about its shoulder joint s by

        theta = max_i (clearance - d_i) / |u_i - s|,    axis = (u* - s) x (u* - t*) normalised,

    (u* the worst vertex, t* its nearest torso vertex: the turn moves u* straight away from the
    torso), repeated ``iterations`` times, at most ``max_angle`` in all.

    Args:
        poses: (F, J, 3) axis-angle.  clearance: metres.
    Returns:
        (F, J, 3) adjusted poses and (F,) the total angle turned per frame (radians, the larger arm).
    """
    import scipy.spatial
    from scipy.spatial.transform import Rotation

    poses = np.array(poses, dtype=np.float64, copy=True)
    F = len(poses)
    parts = np.array(model.part_names)[model.part_labels]
    rest = model.shape(betas)
    J = model.joints(betas)
    body_sel = np.isin(parts, ["torso_upper", "torso_lower", "pelvis", "thigh_l", "thigh_r"])
    turned = np.zeros(F)
    chest = model.joint_index("spine_03")
    for side, side_sign in (("l", 1.0), ("r", -1.0)):
        j = model.joint_index(f"upperarm_{side}")
        elbow = model.joint_index(f"lowerarm_{side}")
        reach = np.linalg.norm(J[elbow] - J[j])
        # The arm from half way down the upper arm, against the body away from the armpit.
        arm_sel = np.isin(parts, [f"upperarm_{side}", f"forearm_{side}", f"hand_{side}"]) & (
            np.linalg.norm(rest - J[j], axis=1) > 0.5 * reach
        )
        sel = np.flatnonzero(arm_sel | (body_sel & (np.linalg.norm(rest - J[j], axis=1) > 0.6 * reach)))
        is_arm = arm_sel[sel]
        total = np.zeros(F)
        for _ in range(iterations):
            G = model.joint_transforms(poses, J)
            A = model.skinning_matrices(G, J)
            V = skin_vertices(rest[sel], model.skin_indices[sel], model.skin_weights[sel], A)  # (F, S, 3)
            Q = np.broadcast_to(np.eye(3), (F, 3, 3)).copy()
            for f in range(F):
                arm, torso = V[f][is_arm], V[f][~is_arm]
                d, _ = scipy.spatial.cKDTree(torso).query(arm)
                s = G[f, j, :3, 3]
                lever = np.linalg.norm(arm - s, axis=1)
                need = (clearance - d) / np.maximum(lever, 1e-3)
                w = int(np.argmax(need))
                ang = min(float(need[w]), max_angle - total[f])
                if ang <= 1e-4:
                    continue
                axis = np.cross(arm[w] - s, side_sign * (G[f, chest, :3, :3] @ np.array([1.0, 0.0, 0.0])))
                n = np.linalg.norm(axis)
                if n < 1e-9:
                    continue
                Q[f] = Rotation.from_rotvec(axis / n * ang).as_matrix()
                total[f] += ang
            if not np.any(total > 0):
                break
            poses[:, j] = _world_rotate(model, poses, G, j, Q)
        turned = np.maximum(turned, total)
    return poses, turned


MIN_ARM_CLEARANCE = 0.005  # metres: the naked arm keeps this much from the torso


def layer_clearance(character: Character, model: BodyModel, layer_weights: list) -> float:
    """How far the arm must stay from the torso: how far the dressed chest stands off the body plus
    how far the dressed arm does, metres (at least ``MIN_ARM_CLEARANCE``).

    Skinned cloth keeps about its rest offset from the body it is skinned to, so an arm nearer the
    torso than the two offsets together puts the sleeves into the cloth of the chest: layer through
    layer, whatever the clean-up does.  Each offset is that of the outermost layer there: the
    largest, over the layers with more than 20 fitted vertices skinned mostly to the chest
    (spine_02, spine_03) or to the arm (upper or lower arm), of the first quartile of their rest
    distances to the body (``GarmentWeights.distance``; the closer quarter of the cloth, where it
    lies on the body rather than hangs from it)."""
    names = character.body.joint_names
    chest_ids = [names.index(n) for n in ("spine_02", "spine_03") if n in names]
    arm_ids = [i for i, n in enumerate(names) if n.startswith(("upperarm", "lowerarm"))]
    offset = {"chest": 0.0, "arm": 0.0}
    for layer, gw in zip(character.layers, layer_weights):
        dom = np.take_along_axis(gw.indices, np.argmax(gw.weights, axis=1)[:, None], 1)[:, 0]
        for part, ids in (("chest", chest_ids), ("arm", arm_ids)):
            sel = np.isin(dom, ids) & ~layer.free
            if sel.sum() > 20:
                offset[part] = max(offset[part], float(np.percentile(gw.distance[sel], 25)))
    return max(MIN_ARM_CLEARANCE, offset["chest"] + offset["arm"])


# ---- skinning (Warp) ----------------------------------------------------------------------------
@wp.kernel
def _skin(
    rest: wp.array(dtype=wp.vec3),
    idx: wp.array2d(dtype=int),
    w: wp.array2d(dtype=float),
    A: wp.array(dtype=wp.mat44),
    out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    p = rest[i]
    acc = wp.vec3()
    for k in range(idx.shape[1]):
        wk = w[i, k]
        if wk > 0.0:
            acc = acc + wk * wp.transform_point(A[idx[i, k]], p)
    out[i] = acc


class Skinner:
    """Linear blend skinning (Eq. 3) of fixed rest points in a Warp kernel:
    v'_i = sum_k w_ik A_{idx_ik} [v_i; 1].

    Args:
        rest: (N, 3) rest points.  indices: (N, I) int joints.  weights: (N, I) float, rows sum to 1.
    """

    def __init__(self, rest: np.ndarray, indices: np.ndarray, weights: np.ndarray, device=None):
        self.device = wp.get_device(device)
        self.n = len(rest)
        self.rest = wp.array(np.asarray(rest, np.float32), dtype=wp.vec3, device=self.device)
        self.idx = wp.array(np.asarray(indices, np.int32), dtype=int, device=self.device)
        self.w = wp.array(np.asarray(weights, np.float32), dtype=float, device=self.device)
        self.out = wp.zeros(self.n, dtype=wp.vec3, device=self.device)
        self.A = None

    def __call__(self, A: np.ndarray) -> np.ndarray:
        """A: (J, 3, 4) skinning matrices -> (N, 3) float64 skinned points."""
        M = np.zeros((len(A), 4, 4), np.float32)
        M[:, :3, :] = A
        M[:, 3, 3] = 1.0
        if self.A is None or self.A.shape[0] != len(M):
            self.A = wp.array(M, dtype=wp.mat44, device=self.device)
        else:
            self.A.assign(M)
        wp.launch(_skin, self.n, inputs=[self.rest, self.idx, self.w, self.A, self.out], device=self.device)
        return self.out.numpy().astype(np.float64)


# ---- quality measures (Warp) --------------------------------------------------------------------
BURIED_PROBE = 0.003  # metres
PINCH_SEAM = 0.08  # metres: body points this close at rest are one surface (a joint), not a pinch


def between_legs_edges(faces: np.ndarray, free: np.ndarray, raw_weights: np.ndarray, joint_names) -> np.ndarray:
    """Indices into ``edges_of(faces)`` of a garment's free part between the legs: the edges whose
    two ends lie closest to different legs (where skinning with the closest body point's weights
    tears a skirt apart as the legs part) and the free edges next to them.

    Args:
        faces: (M, 3).  free: (N,) bool.  raw_weights: (N, J) the closest-point weights W0.
    """
    e = edges_of(faces)
    limb = limb_groups(joint_names, np.argmax(raw_weights, axis=1)[:, None], np.ones((len(raw_weights), 1)))
    free_edge = free[e[:, 0]] & free[e[:, 1]]
    split = free_edge & (np.sort(limb[e], axis=1) == [3, 4]).all(1)
    near = np.zeros(len(free), bool)
    near[e[split].ravel()] = True
    return np.flatnonzero(free_edge & (near[e[:, 0]] | near[e[:, 1]]))


def limb_groups(joint_names, skin_indices: np.ndarray, skin_weights: np.ndarray) -> np.ndarray:
    """(V,) int limb of each body vertex by its strongest joint: 0 torso and head, 1 left arm,
    2 right arm, 3 left leg, 4 right leg."""

    def group(name: str) -> int:
        side = name.endswith("_l")
        if name.startswith(("upperarm", "lowerarm", "hand", "index", "middle", "ring", "pinky", "thumb")):
            return 1 if side else 2
        if name.startswith(("thigh", "calf", "foot", "ball")):
            return 3 if side else 4
        return 0

    table = np.array([group(n) for n in joint_names])
    dom = np.take_along_axis(np.asarray(skin_indices), np.argmax(skin_weights, axis=1)[:, None], 1)[:, 0]
    return table[dom]


class QualityMeter:
    """Penetration and edge strain of posed layers against a posed body, per frame.

    Penetration uses :class:`pipeline.layering.Surface` (open3d ray casting, independent of the
    simulator's Warp contacts): a garment vertex penetrates the body when the watertight body's
    occupancy test puts it inside and the body surface it is closest to is an outer surface.  A
    skinned body posed by motion capture sinks into itself where limbs meet (an upper arm into the
    side of the chest, a forearm into the hip): cloth caught there is inside the body whatever the
    simulation does, and the surface it is closest to is itself inside the body (the point 3 mm out
    from it along its outward face normal is still inside); such vertices are reported apart (``inside_raw``
    counts them too).  A vertex is behind a lower layer when it is within ``max_dist`` of that
    layer, over it (its closest point not on the layer's hem) and on the back side of it by the
    angle-weighted pseudonormal at its closest point (:meth:`pipeline.layering.Surface.side`).

    Args:
        layers: [(rest vertices (N, 3), faces (M, 3))] innermost first (rest lengths for the strain).
        max_dist: a vertex farther than this behind a lower layer is not counted against it (metres).
    """

    def __init__(self, body_faces: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]], max_dist: float = 0.05,
                 body_rest: np.ndarray | None = None, limbs: np.ndarray | None = None, thickness: list[float] | None = None):  # fmt: skip
        self.body_faces = np.asarray(body_faces)
        self.body_rest = None if body_rest is None else np.asarray(body_rest, dtype=np.float64)
        self.limbs = limbs
        self.stack = np.cumsum(thickness) if thickness is not None else np.zeros(len(layers))
        self.faces = [np.asarray(f) for _, f in layers]
        self.max_dist = max_dist
        self.sizes = [len(v) for v, _ in layers]
        self.starts = np.r_[0, np.cumsum(self.sizes)].astype(int)
        self.edges = [edges_of(f) for _, f in layers]
        self.rest = [
            np.linalg.norm(np.asarray(v)[e[:, 0]] - np.asarray(v)[e[:, 1]], axis=1)
            for (v, _), e in zip(layers, self.edges)
        ]

    def measure(self, body: np.ndarray, layers: list[np.ndarray]) -> dict:
        """Figures for one frame: body (V, 3), layers [(N_i, 3)].

        Returns:
            dict with ``in_body`` (N,) bool, ``inside_raw`` (N,) bool (including cloth caught where
            the body overlaps itself), ``behind_layer`` (N,) bool (all layers concatenated),
            ``strain`` [per layer (E_i,) float64 edge strains |l - l_0| / l_0].
        """
        from pipeline.layering import Surface

        n = int(self.starts[-1])
        out = {
            "in_body": np.zeros(n, bool),
            "inside_raw": np.zeros(n, bool),
            "behind_layer": np.zeros(n, bool),
            "strain": [],
        }
        if n == 0:
            return out
        X = np.concatenate(layers)
        S = Surface(body, self.body_faces, closed=True)
        q = S.closest(X)
        c = S.clearance(X, q)
        foot = q.foot
        face_n = q.face_normal / np.maximum(np.linalg.norm(q.face_normal, axis=1, keepdims=True), 1e-12)
        # Inside: the occupancy test (ray parity), or well behind the closest triangle's face.  A
        # skinned body overlaps itself (an upper arm sunk into the chest); parity counts a point in
        # both parts as outside, the face test does not.
        gap = X - foot
        gap_len = np.linalg.norm(gap, axis=1)
        inside = (c.distance < 0) | ((np.einsum("ij,ij->i", gap, face_n) < -0.5 * gap_len) & (gap_len > 1e-3))
        out["inside_raw"] = inside
        # The closest body point of an inside vertex, 3 mm out along that surface's own outward
        # (face) normal: itself inside the body where that surface is buried in another part of the
        # body (an arm sunk into the torso).  Not along the direction from the vertex to its closest
        # point: for a vertex inside the torso in front of a buried arm surface that direction runs
        # into the arm, where parity calls the probe outside, and such cloth was counted as
        # penetrating the body rather than caught where the body overlaps itself.
        idx = np.flatnonzero(inside)
        probe = foot[idx] + BURIED_PROBE * face_n[idx]
        pinched = np.zeros(n, bool)
        if len(idx):
            pinched[idx] = S.clearance(probe).distance < 0
            if self.body_rest is not None and self.limbs is not None:
                import scipy.spatial

                layer_of = np.searchsorted(self.starts, idx, side="right") - 1
                reach = 2.0 * self.stack[layer_of] + 0.002
                tree = scipy.spatial.cKDTree(body)
                _, near = tree.query(X[idx] - c.distance[idx, None] * c.normal[idx])
                for m, (b, r) in enumerate(zip(near, reach)):
                    if pinched[idx[m]]:
                        continue
                    other = np.asarray(tree.query_ball_point(body[b], r), dtype=np.int64)
                    if len(other):
                        other = other[
                            (self.limbs[other] != self.limbs[b])
                            & (np.linalg.norm(self.body_rest[other] - self.body_rest[b], axis=1) > PINCH_SEAM)
                        ]
                        pinched[idx[m]] = len(other) > 0
        out["in_body"] = inside & ~pinched
        for k in range(len(layers) - 1):
            first = int(self.starts[k + 1])
            S = Surface(layers[k], self.faces[k])
            q = S.closest(X[first:])
            c = S.clearance(X[first:], q)
            depth = c.distance.copy()
            side, _ = S.side(q, eps=1e-5)
            depth[c.covered] = np.abs(depth[c.covered]) * side[c.covered]
            out["behind_layer"][first:] |= c.covered & (depth < 0) & (depth > -self.max_dist)
        for L, e, r in zip(layers, self.edges, self.rest):
            out["strain"].append(np.abs(np.linalg.norm(L[e[:, 0]] - L[e[:, 1]], axis=1) - r) / np.maximum(r, 1e-9))
        return out


def shoulder_region(
    character: Character, model: BodyModel, layer: int, weights_indices: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """(N,) bool: the top of the shoulders of a layer: vertices whose strongest skin weight is a
    clavicle or upper arm and that lie above the upper-arm joints (rest placement)."""
    names = character.body.joint_names
    ids = [names.index(n) for n in ("clavicle_l", "clavicle_r", "upperarm_l", "upperarm_r") if n in names]
    dominant = np.take_along_axis(weights_indices, np.argmax(weights, axis=1)[:, None], 1)[:, 0]
    y_arm = min(character.body.joint_positions[names.index(n), 1] for n in ("upperarm_l", "upperarm_r") if n in names)
    v = character.layers[layer].vertices
    return np.isin(dominant, ids) & (v[:, 1] > y_arm)


# ---- the driver ---------------------------------------------------------------------------------
@dataclasses.dataclass
class Rig:
    """Everything about a character that does not change per frame: the sim meshes and how the
    render meshes follow them, weights, cloth parameters.  Weights, physics weights and specs are
    per sim layer (``sim_layers``: a layer's own mesh where it is simulated as it is)."""

    character: Character
    model: BodyModel
    layer_weights: list  # GarmentWeights per sim layer
    physics_weight: list  # (S_i,) per sim layer
    specs: list
    sim_layers: list  # pipeline.formats.character.Layer per layer: what is simulated
    embeddings: list  # pipeline.animation.sim_mesh.Embedding per layer, None: simulated as it is
    sim_mesh: list  # JSON-ready summary per layer (pipeline.animation.sim_mesh.simulation_layer)


def prepare(character: Character, model: BodyModel, weighting: str = "smooth", smooth_skin: bool = True,
            sim_mesh: str = "auto") -> Rig:  # fmt: skip
    """The sim mesh of every layer (``pipeline.animation.sim_mesh.simulation_layer`` with policy
    ``sim_mesh``: auto, remesh or off), and on it the skin weights, the physics weights and the
    cloth parameters."""
    from pipeline.animation.sim_mesh import simulation_layer

    if weighting not in WEIGHTINGS:
        raise ValueError(f"unknown weighting {weighting!r}: use {' or '.join(WEIGHTINGS)}")
    b = character.body
    lw, pw, specs = [], [], []
    made = [simulation_layer(layer, sim_mesh) for layer in character.layers]
    sim_layers = [m[0] for m in made]
    for layer in sim_layers:
        gw = garment_weights(
            layer.vertices,
            layer.faces,
            b.vertices,
            b.faces,
            b.skin_indices,
            b.skin_weights,
            model.n_joints,
            smooth=smooth_skin,
        )
        lw.append(gw)
        pw.append(physics_weights(weighting, layer.type, layer.free, gw.distance, layer.faces, layer.vertices))
        params = cloth_params(layer.type, layer.cloth)
        specs.append(LayerSpec(vertices=layer.vertices, faces=layer.faces, thickness=layer.thickness, params=params))
    return Rig(character=character, model=model, layer_weights=lw, physics_weight=pw, specs=specs, sim_layers=sim_layers,
               embeddings=[m[1] for m in made], sim_mesh=[m[2] for m in made])  # fmt: skip


def animate(
    character: Character,
    poses: np.ndarray,
    root_translation: np.ndarray,
    mode: str = "blend",
    weighting: str = "smooth",
    settings: SimSettings | None = None,
    model: BodyModel | None = None,
    warmup: float = 1.0,
    settle: float = 0.5,
    measure: bool = True,
    device: str | None = None,
    rig: Rig | None = None,
    info: dict | None = None,
    progress=None,
    cleanup: dict | None = None,
    clear_arms_by: str | float | None = "layers",
    sim_mesh: str = "auto",
) -> Animation:
    """Animate a character (see the module docstring).

    Args:
        character: the dressed character.
        poses: (F, J, 3) body-model poses at ``settings.fps`` (:func:`resample_motion`).
        root_translation: (F, 3) metres.
        mode: ``blend`` (Eq. 8), ``lbs`` (skinning only) or ``physics`` (simulation only).
        weighting: ``smooth`` (per vertex) or ``paper`` (Eq. 9) physics weights, for ``blend``.
        settings: time stepping.  warmup, settle: seconds before the clip (physics and blend).
        measure: compute the per-frame quality figures (penetration, strain, shoulder drop).
        rig: a :func:`prepare` result to reuse (weights are then not recomputed).
        progress: optional callable(frame, n_frames).
        cleanup: keyword arguments of the clean-up after blending
            (:meth:`pipeline.animation.cloth.ClothSim.project`: relax, omega, reach, rounds, skip).
        clear_arms_by: raise the arms clear of the torso (:func:`clear_arms`) by the layers' own
            offsets (``"layers"``, :func:`layer_clearance`), by a distance in metres, or not (None).
        sim_mesh: which layers get a sim mesh of their own when ``rig`` is not given
            (``pipeline.animation.sim_mesh``: ``auto``, ``remesh``, ``off``).
    Returns:
        the :class:`Animation`, with ``info["metrics"]`` and ``info["timings"]``.
    """
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}: use {', '.join(MODES)}")
    settings = settings or SimSettings()
    model = model or BodyModel.load()
    poses = np.asarray(poses, dtype=np.float64)
    root_translation = np.asarray(root_translation, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (model.n_joints, 3) or len(poses) == 0:
        raise ValueError(f"poses must be (F >= 1, {model.n_joints}, 3), got {poses.shape}")
    if root_translation.shape != (len(poses), 3):
        raise ValueError(f"root_translation must be ({len(poses)}, 3), got {root_translation.shape}")
    t_prep = time.perf_counter()
    rig = rig or prepare(character, model, weighting, sim_mesh=sim_mesh)
    # everything below simulates and measures the sim layers; the render layers follow (Eq. E)
    sim_character = dataclasses.replace(character, layers=rig.sim_layers)
    arm_turn = np.zeros(len(poses))
    arm_gap = 0.0
    if clear_arms_by is not None:
        gap = (
            layer_clearance(sim_character, model, rig.layer_weights)
            if clear_arms_by == "layers"
            else float(clear_arms_by)
        )
        poses, arm_turn = clear_arms(model, character.body.betas, poses, gap)
        arm_gap = gap
    prep_s = time.perf_counter() - t_prep
    b = character.body
    F = len(poses)
    layers = rig.sim_layers
    simulate = mode != "lbs" and len(layers) > 0
    if simulate:
        v0 = (root_translation[1] - root_translation[0]) * settings.fps if F > 1 else np.zeros(3)
        wp_, wr = warmup_sequence(b.pose, poses[0], root_translation[0], settings.fps, warmup, settle, root_velocity=v0)
        all_poses, all_root = np.concatenate([wp_, poses]), np.concatenate([wr, root_translation])
    else:
        all_poses, all_root = poses, root_translation
    W = len(all_poses) - F
    A = skinning_matrices(model, character, all_poses, all_root)  # (W + F, J, 3, 4)
    w_p = [
        np.ones(len(L.vertices)) if mode == "physics" else (np.zeros(len(L.vertices)) if mode == "lbs" else pw)
        for L, pw in zip(layers, rig.physics_weight)
    ]
    w_all = np.concatenate(w_p) if layers else np.zeros(0)
    starts = np.r_[0, np.cumsum([len(L.vertices) for L in layers])].astype(int)

    wp.init()
    body_skin = Skinner(b.vertices, b.skin_indices, b.skin_weights, device)
    layer_skin = None
    if layers:
        I = max(gw.indices.shape[1] for gw in rig.layer_weights)
        pad = [
            (
                np.pad(gw.indices, ((0, 0), (0, I - gw.indices.shape[1]))),
                np.pad(gw.weights, ((0, 0), (0, I - gw.weights.shape[1]))),
            )
            for gw in rig.layer_weights
        ]
        layer_skin = Skinner(
            np.concatenate([L.vertices for L in layers]),
            np.concatenate([p[0] for p in pad]),
            np.concatenate([p[1] for p in pad]),
            device,
        )

    def lbs_layers(f: int) -> np.ndarray:
        return layer_skin(A[f]) if layers else np.zeros((0, 3))

    def body_at(f: int) -> np.ndarray:
        return body_skin(A[f])

    T0inv = character.to_model_frame()

    def to_world(v: np.ndarray) -> np.ndarray:
        return v @ T0inv[:3, :3].T + T0inv[:3, 3]

    sim = None
    if simulate:
        # The scanned rest shape, at the scanned pose, in the world frame: where the warm-up starts.
        body0 = to_world(b.vertices)
        sim = ClothSim(rig.specs, b.faces, body0, settings, device=device)
        sim.set_state(to_world(np.concatenate([L.vertices for L in layers])))
        sim.set_targets(to_world(np.concatenate([L.vertices for L in layers])))
        sim.set_body(body0)
    meter = None
    if measure and layers:
        meter = QualityMeter(b.faces, [(L.vertices, L.faces) for L in layers], body_rest=to_world(b.vertices),
                             limbs=limb_groups(b.joint_names, b.skin_indices, b.skin_weights), thickness=[L.thickness for L in layers])  # fmt: skip

    render = character.layers
    embedded = any(e is not None for e in rig.embeddings)
    embedder = (
        Embedder([len(L.vertices) for L in layers], [L.faces for L in layers], rig.embeddings, device)
        if layers
        else None
    )
    render_starts = np.r_[0, np.cumsum([len(L.vertices) for L in render])].astype(int)
    render_meter = None
    if measure and embedded:
        render_meter = QualityMeter(b.faces, [(L.vertices, L.faces) for L in render], body_rest=to_world(b.vertices),
                                    limbs=meter.limbs, thickness=[L.thickness for L in render])  # fmt: skip
    out = np.zeros((F, render_starts[-1], 3), np.float32)
    frame_ms, lbs_ms, cpu_ms = [], [], []
    x_lbs_prev = to_world(np.concatenate([L.vertices for L in layers])) if simulate else None
    per_frame = {
        "penetrating_fraction": [],
        "in_body_fraction": [],
        "inside_raw_fraction": [],
        "behind_layer_fraction": [],
        "strain_mean": [],
        "strain_max": [],
        "strain_p50": [],
        "strain_p99": [],
        "layers": [[] for _ in layers],
        "render_penetrating_fraction": [],
        "render_strain_mean": [],
        "render_strain_max": [],
        "render_strain_p99": [],
    }
    coat = [k for k, L in enumerate(layers) if L.type == "coat"]
    shoulder = {
        k: shoulder_region(sim_character, model, k, rig.layer_weights[k].indices, rig.layer_weights[k].weights)
        for k in coat
    }
    drops = {k: [] for k in coat}
    two_part = [k for k, L in enumerate(layers) if L.free.any() and (~L.free).any()]
    seam_edges = {}
    for k in two_part:
        e = edges_of(layers[k].faces)
        seam_edges[k] = np.flatnonzero(layers[k].free[e[:, 0]] != layers[k].free[e[:, 1]])
    seam = {k: [] for k in two_part}
    legs_edges = {
        k: between_legs_edges(layers[k].faces, layers[k].free, rig.layer_weights[k].raw, b.joint_names)
        for k in two_part
    }
    legs = {k: [] for k in two_part}

    for f in range(W + F):
        t0 = time.perf_counter()
        c0 = time.process_time()
        body_f = body_at(f)
        x_lbs = lbs_layers(f)
        t_lbs = time.perf_counter() - t0
        if sim is None:
            x = x_lbs
        else:
            # In blend mode the clean-up of the last frame found the contacts where the cloth and
            # the body now are (no look-ahead): the step starts from those.
            sim.step(body_f, x_lbs, detect_first=not (mode == "blend" and f > 0))
            x_phys = sim.positions()
            if mode == "physics":
                x = x_phys
            else:
                v = w_all[:, None] * sim.velocities() + (1 - w_all[:, None]) * (x_lbs - x_lbs_prev) * settings.fps
                x = sim.project(blend(x_phys, x_lbs, w_all), **(cleanup or {}))
                sim.set_state(x, v)
        x_lbs_prev = x_lbs
        x_render = embedder(x) if layers else []
        dt = time.perf_counter() - t0
        dc = time.process_time() - c0
        if f < W:
            continue
        i = f - W
        if layers:
            out[i] = np.concatenate(x_render)
        frame_ms.append(dt * 1000)
        cpu_ms.append(dc * 1000)
        lbs_ms.append(t_lbs * 1000)
        if meter is not None:
            q = meter.measure(body_f, [x[starts[k] : starts[k + 1]] for k in range(len(layers))])
            pen = q["in_body"] | q["behind_layer"]
            per_frame["penetrating_fraction"].append(float(pen.mean()))
            per_frame["in_body_fraction"].append(float(q["in_body"].mean()))
            per_frame["inside_raw_fraction"].append(float(q["inside_raw"].mean()))
            per_frame["behind_layer_fraction"].append(float(q["behind_layer"].mean()))
            allstrain = np.concatenate(q["strain"])
            per_frame["strain_mean"].append(float(allstrain.mean()))
            per_frame["strain_max"].append(float(allstrain.max()))
            # The mean of |l - l_0| / l_0 is ruled by a few edges of near-zero rest length (a
            # scanned garment's extraction leaves some): the median and the 99th percentile say
            # what most of the cloth does.
            p50, p99 = np.percentile(allstrain, (50, 99))
            per_frame["strain_p50"].append(float(p50))
            per_frame["strain_p99"].append(float(p99))
            if render_meter is not None:
                qr = render_meter.measure(body_f, x_render)
                rs = np.concatenate(qr["strain"])
                per_frame["render_penetrating_fraction"].append(float((qr["in_body"] | qr["behind_layer"]).mean()))
                per_frame["render_strain_mean"].append(float(rs.mean()))
                per_frame["render_strain_max"].append(float(rs.max()))
                per_frame["render_strain_p99"].append(float(np.percentile(rs, 99)))
            for k in range(len(layers)):
                s = q["strain"][k]
                per_frame["layers"][k].append(
                    (float(s.mean()), float(s.max()), float(pen[starts[k] : starts[k + 1]].mean()))
                )
            for k in coat:
                sl = slice(starts[k], starts[k + 1])
                drops[k].append(
                    float(np.mean(x_lbs[sl][shoulder[k], 1] - x[sl][shoulder[k], 1])) if shoulder[k].any() else 0.0
                )
            for k in two_part:
                se = q["strain"][k][seam_edges[k]]
                seam[k].append(float(se.max()) if len(se) else 0.0)
                le = q["strain"][k][legs_edges[k]]
                legs[k].append(float(le.max()) if len(le) else 0.0)
        if progress is not None:
            progress(i + 1, F)

    if sim is not None:
        sim.close()
    anim_layers = [
        AnimatedLayer(type=L.type, faces=L.faces.astype(np.int32), positions=out[:, render_starts[k]:render_starts[k + 1]], color=L.color,
                      physics_weight=w_p[k] if e is None else e.interpolate(w_p[k], layers[k].faces))
        for k, (L, e) in enumerate(zip(render, rig.embeddings))
    ]  # fmt: skip
    body_bind = to_world(b.vertices)
    J = model.joints(b.betas)
    G0 = model.joint_transforms(b.pose, J)
    bind = G0.copy()
    bind[:, :3, :3] = G0[:, :3, :3] @ model.rest_rotations
    metrics = {}
    if meter is not None:
        metrics = {
            "penetrating_fraction_max": max(per_frame["penetrating_fraction"]),
            "penetrating_fraction_mean": float(np.mean(per_frame["penetrating_fraction"])),
            "in_body_fraction_max": max(per_frame["in_body_fraction"]),
            "inside_body_raw_fraction_max": max(per_frame["inside_raw_fraction"]),
            "behind_layer_fraction_max": max(per_frame["behind_layer_fraction"]),
            "edge_strain_mean": float(np.mean(per_frame["strain_mean"])),
            "edge_strain_max": max(per_frame["strain_max"]),
            "edge_strain_median": float(np.median(per_frame["strain_p50"])),  # over edges, then frames
            "edge_strain_p99_max": max(per_frame["strain_p99"]),  # the worst frame's 99th percentile
            "layers": [
                {"index": k + 1, "type": L.type, "edge_strain_mean": float(np.mean([r[0] for r in per_frame["layers"][k]])),
                 "edge_strain_max": float(max(r[1] for r in per_frame["layers"][k])),
                 "penetrating_fraction_max": float(max(r[2] for r in per_frame["layers"][k]))}
                for k, L in enumerate(layers)
            ],
            "per_frame": {k: per_frame[k] for k in ("penetrating_fraction", "strain_mean", "strain_max")},
        }  # fmt: skip
        if render_meter is not None:
            # the render meshes carried on the sim meshes (Eq. E): what a viewer sees
            metrics.update({"render_penetrating_fraction_max": max(per_frame["render_penetrating_fraction"]),
                            "render_edge_strain_mean": float(np.mean(per_frame["render_strain_mean"])),
                            "render_edge_strain_max": max(per_frame["render_strain_max"]),
                            "render_edge_strain_p99_max": max(per_frame["render_strain_p99"])})  # fmt: skip
        for k in coat:
            metrics["layers"][k].update({"shoulder_drop_max_m": float(max(drops[k])), "shoulder_drop_mean_m": float(np.mean(drops[k])),
                                         "shoulder_drop_last_m": float(drops[k][-1]), "shoulder_vertices": int(shoulder[k].sum())})  # fmt: skip
        for k in two_part:
            metrics["layers"][k].update({"seam_strain_max": float(max(seam[k])), "seam_strain_mean": float(np.mean(seam[k])),
                                         "between_legs_edges": int(len(legs_edges[k])), "between_legs_strain_max": float(max(legs[k])),
                                         "between_legs_strain_median": float(np.median(legs[k]))})  # fmt: skip
    timings = {
        "ms_per_frame_median": statistics.median(frame_ms), "lbs_ms_per_frame_median": statistics.median(lbs_ms),
        "cpu_ms_per_frame_median": statistics.median(cpu_ms),
        "prepare_s": prep_s, "warmup_frames": W, "cloth_vertices": int(starts[-1]), "render_vertices": int(render_starts[-1]),
        "arm_raise_max_deg": float(np.degrees(arm_turn.max())) if len(arm_turn) else 0.0,
        "arm_raise_mean_deg": float(np.degrees(arm_turn.mean())) if len(arm_turn) else 0.0, "arm_clearance_m": arm_gap,
    }  # fmt: skip
    anim_info = dict(info or {})
    anim_info.update({"character": character.name, "metrics": metrics, "timings": timings, "sim_mesh": rig.sim_mesh,
                      "settings": {**dataclasses.asdict(settings), "warmup_s": warmup, "settle_s": settle}})  # fmt: skip
    return Animation(
        fps=settings.fps, mode=mode, weighting=weighting if mode == "blend" else "-", joint_names=tuple(b.joint_names),
        parents=np.asarray(b.parents, dtype=np.int64), bind_transforms=bind,
        joint_transforms=world_joint_transforms(model, character, poses, root_translation),
        body_vertices=body_bind, body_faces=b.faces.astype(np.int32), body_skin_indices=b.skin_indices.astype(np.int32),
        body_skin_weights=b.skin_weights.astype(np.float64), body_color=np.asarray(b.colors, dtype=np.float64).mean(0) / 255.0,
        layers=anim_layers, info=anim_info,
    )  # fmt: skip


def animate_clip(character: Character, clip_path, mode: str = "blend", weighting: str = "smooth", settings: SimSettings | None = None,
                 model: BodyModel | None = None, seconds: float | None = None, mapping=None, **kwargs) -> Animation:  # fmt: skip
    """Read a BVH clip, retarget it to the character's body (``pipeline.mocap``), resample it to
    ``settings.fps`` (first ``seconds`` only when given) and :func:`animate`."""
    from pipeline.mocap import read_bvh, retarget

    settings = settings or SimSettings()
    model = model or BodyModel.load()
    clip = read_bvh(clip_path)
    motion = retarget(clip, model, betas=character.body.betas, mapping=mapping)
    poses, root = resample_motion(motion.poses, motion.root_translation, motion.fps, settings.fps, seconds)
    info = {
        "clip": str(clip_path),
        "clip_fps": motion.fps,
        "clip_frames": motion.n_frames,
        "retarget_warnings": list(motion.report.warnings),
    }
    return animate(
        character, poses, root, mode=mode, weighting=weighting, settings=settings, model=model, info=info, **kwargs
    )
