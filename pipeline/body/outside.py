"""Test bodies from outside the body model's sample, with exact ground truth (issue 18, point 5).

The fit's in-sample figures come from bodies the model itself generates, in the model's own mesh.
A real person differs in three ways, and each body made here differs in all three:

- **shape**: shape coefficients drawn far out (the first components at 2.5-3 sigma), a held-out
  anny body of an extreme build, and proportions no component spans (``reproportion``: bone
  lengths and limb girths changed by a second generator, a blended per-bone affine map);
- **mesh**: the surface is retopologised through a screened Poisson reconstruction (open3d), so no
  scan vertex is a model vertex, surfaces that touch (hands on the thighs) fuse as in a real scan,
  and the normals come from another mesh;
- **placement and pose**: any heading about +Y, the pelvis at the origin or the feet on a floor
  somewhere, arms from hanging at the sides to a T-pose, elbows and knees a little bent, the head
  turned.

Frame: metres, +Y up, right-handed.  The truth is the generating body in the model topology
(``true_vertices``) and its joints (``true_joints``, from the generator, not from the model's MVC).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from pipeline.body.model import BodyModel, load_heldout

#: The placements and poses of issue 18, point 1: name -> (arm raise above the rest A-pose (rad),
#: elbow bend (rad), knee bend (rad), head turn (rad), pelvis at the origin (else feet on a floor)).
POSES = {
    "arms_hanging_pelvis_origin": (-0.62, 0.15, 0.08, 0.0, True),
    "a_pose_feet_on_floor": (0.0, 0.1, 0.0, 0.25, False),
    "t_pose_pelvis_origin": (0.8, 0.1, 0.1, -0.2, True),
    "arms_hanging_bent_feet_on_floor": (-0.55, 0.35, 0.2, 0.3, False),
}

# Bone length and girth factors of the second generator: longer legs and forearms, a shorter
# trunk, heavier thighs and belly, thinner upper arms, a bigger head (none a PCA direction).
_PROPORTIONS = {
    "thigh": (1.08, 1.12), "calf": (1.06, 1.05), "spine_01": (0.94, 1.12), "spine_02": (0.94, 1.1),
    "spine_03": (0.97, 1.04), "upperarm": (1.02, 0.9), "lowerarm": (1.07, 0.95), "head": (1.08, 1.08),
    "neck_01": (1.15, 1.0),
}  # fmt: skip


@dataclasses.dataclass
class OutsideBody:
    """One scan of a body from outside the sample, and its truth.

    Attributes:
        vertices: (N, 3) float64 scan mesh vertices (Poisson, not the model topology), metres.
        faces: (F, 3) int64 its triangles.
        true_vertices: (V, 3) the generating body, posed and placed, in the model topology.
        true_joints: (J, 3) the generator's joints, posed and placed.
        description: how it was made (shape, pose, placement, heading).
    """

    vertices: np.ndarray
    faces: np.ndarray
    true_vertices: np.ndarray
    true_joints: np.ndarray
    description: dict


def world_axis_pose(model: BodyModel, pose: np.ndarray, joint: str, axis, angle: float) -> None:
    """Set ``pose[joint]`` (in place) to a rotation by ``angle`` (rad) about a world ``axis`` at rest."""
    j = model.joint_index(joint)
    pose[j] = model.rest_rotations[j].T @ (np.asarray(axis, dtype=np.float64) * angle)


def far_shape(model: BodyModel, seed: int, components: int = 3, sigma: tuple[float, float] = (2.5, 3.0)) -> np.ndarray:
    """(K,) shape coefficients with the first ``components`` at ``sigma`` (random signs), the rest N(0, 1) clipped at 1."""
    rng = np.random.default_rng(seed)
    b = np.clip(rng.normal(size=model.n_shape), -1.0, 1.0)
    b[:components] = rng.uniform(*sigma, components) * rng.choice([-1.0, 1.0], components)
    return b


def reproportion(model: BodyModel, rest: np.ndarray, factors: dict = _PROPORTIONS) -> tuple[np.ndarray, np.ndarray]:
    """Change bone lengths and girths of a rest body: v' = sum_k w_ik (J'_k + S_k (v_i - J_k)).

    S_k = O_k diag(g, l, g) O_k^T scales bone k by ``l`` along itself (its local Y) and ``g`` across;
    J'_c = J'_p + S_p (J_c - J_p) keeps the skeleton connected.  Bones are matched by name prefix
    (``thigh`` is ``thigh_l`` and ``thigh_r``).

    Args:
        rest: (V, 3) rest vertices in the model topology, feet on y = 0.
    Returns:
        (V, 3) new rest vertices (feet put back on y = 0) and (J, 3) their joints.
    """
    J = model.mvc @ rest
    S = np.tile(np.eye(3), (model.n_joints, 1, 1))
    for j, name in enumerate(model.joint_names):
        for prefix, (length, girth) in factors.items():
            if name == prefix or name.startswith(prefix + "_"):
                O = model.rest_rotations[j]
                S[j] = O @ np.diag([girth, length, girth]) @ O.T
    Jn = J.copy()
    for level in model._topo_levels:
        for c in level:
            p = model.parents[c]
            if p >= 0:
                Jn[c] = Jn[p] + S[p] @ (J[c] - J[p])
    w = np.zeros((len(rest), model.n_joints))
    np.add.at(w, (np.arange(len(rest))[:, None], model.skin_indices), model.skin_weights)
    per_bone = Jn[None] + np.einsum("jab,vjb->vja", S, rest[:, None, :] - J[None])  # (V, J, 3)
    v = np.einsum("vj,vja->va", w, per_bone)
    lift = -v[:, 1].min()
    return v + [0.0, lift, 0.0], Jn + [0.0, lift, 0.0]


def pose_for(model: BodyModel, arm_raise: float, elbow: float, knee: float, head_turn: float) -> np.ndarray:
    """(J, 3) pose: arms raised above the A-pose (negative: lowered toward the sides), elbows bent
    forward, knees bent (hips forward, knees back, ankles back to level), the head turned about +Y."""
    pose = np.zeros((model.n_joints, 3))
    x, y, z = np.eye(3)
    world_axis_pose(model, pose, "upperarm_l", z, arm_raise)
    world_axis_pose(model, pose, "upperarm_r", -z, arm_raise)
    world_axis_pose(model, pose, "lowerarm_l", -x, elbow)
    world_axis_pose(model, pose, "lowerarm_r", -x, elbow)
    for side in "lr":
        world_axis_pose(model, pose, f"thigh_{side}", -x, knee)
        world_axis_pose(model, pose, f"calf_{side}", x, 2 * knee)
        world_axis_pose(model, pose, f"foot_{side}", -x, knee)
    world_axis_pose(model, pose, "head", y, head_turn)
    return pose


def retopologise(
    vertices: np.ndarray, faces: np.ndarray, seed: int, depth: int = 7, samples: int = 60000
) -> tuple[np.ndarray, np.ndarray]:
    """The surface through a screened Poisson reconstruction of points sampled on it (open3d).

    Args:
        vertices: (V, 3), faces: (F, 3) the surface.  depth: octree depth (7: cells of about 1.6 cm
            on a person, about 12k vertices).
    Returns:
        (N, 3) float64 vertices and (M, 3) int64 triangles of the new mesh, low-density shell removed.
    """
    import open3d as o3d

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    pts, fi = trimesh.sample.sample_surface(mesh, samples, seed=seed)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.normals = o3d.utility.Vector3dVector(mesh.face_normals[fi])
    rec, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth, scale=1.1, n_threads=1)
    dens = np.asarray(dens)
    rec.remove_vertices_by_mask(dens < np.quantile(dens, 0.01))
    rec.remove_unreferenced_vertices()
    return np.asarray(rec.vertices, dtype=np.float64), np.asarray(rec.triangles, dtype=np.int64)


def make_outside_body(model: BodyModel, shape: str, pose: str, seed: int, depth: int = 7) -> OutsideBody:
    """A body from outside the sample, posed, placed and retopologised.

    Args:
        shape: ``far`` (coefficients at 2.5-3 sigma), ``reproportioned`` (far coefficients, then
            :func:`reproportion`) or ``heldout:N`` (an anny body not in the PCA sample).
        pose: a key of :data:`POSES`.
        seed: shape draw, heading, placement, sampling.
    """
    if pose not in POSES:
        raise ValueError(f"pose {pose!r}: one of {', '.join(POSES)}")
    rng = np.random.default_rng(seed + 1000)
    if shape == "far":
        rest = model.shape(far_shape(model, seed))
        J = model.mvc @ rest
    elif shape == "reproportioned":
        rest, J = reproportion(model, model.shape(far_shape(model, seed, components=2, sigma=(2.0, 2.5))))
    elif shape.startswith("heldout:"):
        ho = load_heldout()
        i = int(shape.split(":", 1)[1])
        rest = ho["vertices"][i].astype(np.float64)
        J = ho["joints"][i].astype(np.float64)
    else:
        raise ValueError(f"shape {shape!r}: far, reproportioned or heldout:N")
    arm, elbow, knee, head, pelvis_origin = POSES[pose]
    theta = pose_for(model, arm, elbow, knee, head)
    G = model.joint_transforms(theta, J)
    v = model.skin(rest, model.skinning_matrices(G, J))
    joints = G[:, :3, 3]
    yaw = float(rng.uniform(0, 2 * np.pi))
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    if pelvis_origin:
        t = -R @ joints[model.joint_index("pelvis")]
    else:
        t = np.array([rng.uniform(-1.5, 1.5), -v[:, 1].min(), rng.uniform(-1.5, 1.5)])
    v, joints = v @ R.T + t, joints @ R.T + t
    sv, sf = retopologise(v, model.faces, seed, depth)
    desc = {"shape": shape, "pose": pose, "heading_deg": round(float(np.degrees(yaw)), 1), "translation_m": np.round(t, 3).tolist(),
            "placement": "pelvis at the origin" if pelvis_origin else "feet on the floor", "mesh": f"Poisson depth {depth}, {len(sv)} vertices"}  # fmt: skip
    return OutsideBody(vertices=sv, faces=sf, true_vertices=v, true_joints=joints, description=desc)


def two_way_mean_mm(
    vertices: np.ndarray, faces: np.ndarray, other_vertices: np.ndarray, other_faces: np.ndarray, samples: int = 20000
) -> tuple[float, float]:
    """Mean closest-point distance from surface A to surface B and from B to A (mm), each over ``samples`` uniform surface points."""
    import open3d as o3d

    out = []
    for (va, fa), (vb, fb) in (
        ((vertices, faces), (other_vertices, other_faces)),
        ((other_vertices, other_faces), (vertices, faces)),
    ):
        pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(va, fa, process=False), samples, seed=0)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(vb, np.float32)), o3d.core.Tensor(np.asarray(fb, np.uint32)))
        out.append(float(scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy().mean() * 1000))
    return out[0], out[1]
