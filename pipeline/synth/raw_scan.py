"""Raw body scans "from another tool": a true body in a chosen posture, noisy, with holes, anywhere on the floor.

Fusion scans come from the station's own path (virtual camera -> rotation -> fusion).  Scans that
other tools wrote differ: any facing and position on the floor, arms anywhere from the A-pose to a
T-pose, a lean or twist, holes where no camera looked (soles, the top of the head, armpits), and a
different noise level.  This builds such a scan with exact ground truth, for the fit's tests and
benchmark.

Frame: metres, +Y up, feet on y = 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from pipeline.body.model import BodyModel, load_heldout


@dataclasses.dataclass
class RawScan:
    """A raw scan and its truth.

    Attributes:
        points: (N, 3) scan points.  normals: (N, 3) their outward normals.
        body: (V, 3) the true posed body in the scan frame (model topology).
        joints: (J, 3) the true posed joints in the scan frame.
        rest: (V, 3) the true rest body (model topology, A-pose, at the origin).
        betas: (K,) the true shape coefficients, or None for a held-out anny body.
        pose: (J, 3) the true pose (axis-angle in the bone frames).
        yaw: the true facing, radians about +Y (0 = facing +Z).
    """

    points: np.ndarray
    normals: np.ndarray
    body: np.ndarray
    joints: np.ndarray
    rest: np.ndarray
    betas: np.ndarray | None
    pose: np.ndarray
    yaw: float


def world_axis_pose(model: BodyModel, pose: np.ndarray, joint: str, axis, angle: float) -> None:
    """Set ``pose[joint]`` to a rotation by ``angle`` (rad) about a WORLD ``axis`` at rest."""
    j = model.joint_index(joint)
    pose[j] = model.rest_rotations[j].T @ (np.asarray(axis, dtype=np.float64) * angle)


def posture(
    model: BodyModel,
    arm_raise: float = 0.0,
    lean: float = 0.0,
    twist: float = 0.0,
    stance: float = 0.06,
    elbow: float = 0.0,
) -> np.ndarray:
    """(J, 3) pose: upper arms raised ``arm_raise`` rad above the rest A-pose (about 0.8 is a T-pose),
    spine lean forward and twist, legs apart by ``stance`` rad each, elbows bent by ``elbow`` rad."""
    pose = np.zeros((model.n_joints, 3))
    z, x, y = np.eye(3)[2], np.eye(3)[0], np.eye(3)[1]
    world_axis_pose(model, pose, "upperarm_l", z, arm_raise)
    world_axis_pose(model, pose, "upperarm_r", -z, arm_raise)
    world_axis_pose(model, pose, "lowerarm_l", -x, elbow)
    world_axis_pose(model, pose, "lowerarm_r", -x, elbow)
    world_axis_pose(model, pose, "thigh_l", z, stance)
    world_axis_pose(model, pose, "thigh_r", -z, stance)
    world_axis_pose(model, pose, "calf_l", -z, stance)
    world_axis_pose(model, pose, "calf_r", z, stance)
    world_axis_pose(model, pose, "spine_01", x, lean)
    world_axis_pose(model, pose, "spine_02", y, twist)
    return pose


def make_raw_scan(
    seed: int,
    model: BodyModel,
    body: str = "random",
    arm_raise: float = 0.1,
    lean: float = 0.0,
    twist: float = 0.0,
    noise: float = 0.002,
    holes: bool = True,
    yaw: float | None = None,
    samples: int = 40000,
) -> RawScan:
    """A raw scan of one body.

    Args:
        seed: shape (for ``random``), yaw and position, noise.
        body: ``random`` (betas ~ N(0, I) clipped at 2.5), ``mean`` or ``heldout:N``.
        arm_raise, lean, twist: see :func:`posture`, radians.
        noise: standard deviation of the displacement along the normal, metres.
        holes: remove the soles, the top of the head and the armpits.
        yaw: facing about +Y, radians (random when None).
        samples: scan points, drawn uniformly over the surface.
    """
    rng = np.random.default_rng(seed)
    betas = None
    if body == "random":
        betas = np.clip(rng.normal(0.0, 1.0, model.n_shape), -2.5, 2.5)
        rest = model.shape(betas)
    elif body == "mean":
        betas = np.zeros(model.n_shape)
        rest = model.template.copy()
    elif body.startswith("heldout:"):
        rest = load_heldout()["vertices"][int(body.split(":", 1)[1])].astype(np.float64)
    else:
        raise ValueError(f"body {body!r}: use random, mean or heldout:N")
    pose = posture(model, arm_raise, lean, twist)
    J = model.mvc @ rest
    G = model.joint_transforms(pose, J)
    verts = model.skin(rest, model.skinning_matrices(G, J))
    joints = G[:, :3, 3]
    yaw = rng.uniform(0, 2 * np.pi) if yaw is None else yaw
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    t = np.array([rng.uniform(-0.3, 0.3), -verts[:, 1].min(), rng.uniform(-0.3, 0.3)])
    body_v = verts @ R.T + t
    joints_w = joints @ R.T + t
    mesh = trimesh.Trimesh(body_v, model.faces, process=False)
    keep = np.ones(len(model.faces), dtype=bool)
    if holes:
        fn = mesh.face_normals
        fc = mesh.triangles_center
        keep &= ~((fc[:, 1] < 0.02) & (fn[:, 1] < -0.5))  # soles
        keep &= ~(fc[:, 1] > body_v[:, 1].max() - 0.03)  # crown
        for side in ("upperarm_l", "upperarm_r"):
            a = joints_w[model.joint_index(side)]
            keep &= ~((np.linalg.norm(fc - a, axis=1) < 0.06) & (fc[:, 1] < a[1]))  # armpit
    scan = trimesh.Trimesh(body_v, model.faces[keep], process=False)
    # Resampled, so no scan point sits on a model vertex: another tool's sampling of the surface.
    points, face = trimesh.sample.sample_surface(scan, samples, seed=seed)
    normals = scan.face_normals[face]
    points = points + rng.normal(0.0, noise, len(points))[:, None] * normals
    return RawScan(
        points=points, normals=normals, body=body_v, joints=joints_w, rest=rest, betas=betas, pose=pose, yaw=float(yaw)
    )
