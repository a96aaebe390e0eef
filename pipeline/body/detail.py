"""The fitted model followed by a per-vertex displacement toward the scan (issue 18, point 2).

Fifteen shape components cannot follow every person: the fit's residual is the part of the body
they do not span.  As the paper rigs the scan's own geometry, the fitted surface here takes the
scan's geometry too, vertex by vertex, along its normal:

    d* = argmin_d  sum_i w_i (d_i - r_i)^2 + lambda sum_{(i,k) in edges} (d_i - d_k)^2
    v'_i = v_i + d*_i n_i

with v_i, n_i the fitted vertex and its normal, r_i the mean of n_i . (y - v_i) over the scan
points y among its nearest that face the same way and lie within ``max_match`` (w_i = 1; holes,
where none does, get w_i = 0 and take the displacement of their surroundings through the
smoothness term).  Solved as one sparse linear system (W + lambda L) d = W r, L the graph
Laplacian of the model mesh.

The displaced surface is brought back to the rest pose through each vertex's blended skinning
rotation, and the joints are re-placed on it with the model's mean value coordinates (Eq. 1):
J = Lambda T_detailed, then posed with the fitted joint angles.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import scipy.spatial

from pipeline.body.fit import FitResult
from pipeline.body.model import BodyModel


@dataclasses.dataclass
class DetailedBody:
    """The fitted model with the scan's detail.

    Attributes:
        vertices: (V, 3) displaced surface in the scan frame (model topology), metres.
        rest_vertices: (V, 3) the same in the rest pose, at the model's origin.
        joints: (J, 3) joints re-placed on the displaced rest surface (MVC), posed as the fit.
        displacement: (V,) d* along the fitted normals, metres.
        matched: (V,) bool, vertices with scan data (the rest were filled by smoothness).
    """

    vertices: np.ndarray
    rest_vertices: np.ndarray
    joints: np.ndarray
    displacement: np.ndarray
    matched: np.ndarray


def _laplacian(faces: np.ndarray, n: int) -> scipy.sparse.csr_matrix:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = scipy.sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    return scipy.sparse.diags(np.asarray(A.sum(1)).ravel()) - A


def displace_to_scan(
    model: BodyModel,
    fit: FitResult,
    points: np.ndarray,
    normals: np.ndarray,
    smoothness: float = 2.0,
    max_match: float = 0.05,
    max_normal_angle: float = 60.0,
    k: int = 6,
) -> DetailedBody:
    """Displace the fitted surface toward the scan (see the module docstring).

    Args:
        fit: the fit of this scan (``fit_body``).
        points: (N, 3) the scan, metres, the fit's frame.  normals: (N, 3) its outward unit normals.
        smoothness: lambda, per edge (larger: smoother displacement).
    Returns:
        :class:`DetailedBody`.
    """
    import trimesh

    v = fit.vertices
    nv = np.asarray(trimesh.Trimesh(v, model.faces, process=False).vertex_normals)
    d, idx = scipy.spatial.cKDTree(points).query(v, k=k, distance_upper_bound=max_match, workers=2)
    ok = np.isfinite(d)
    safe = np.where(ok, idx, 0)
    ok &= np.einsum("vc,vkc->vk", nv, normals[safe]) > np.cos(np.radians(max_normal_angle))
    r = np.einsum("vc,vkc->vk", nv, points[safe] - v[:, None])
    cnt = ok.sum(1)
    matched = cnt > 0
    r_mean = np.where(matched, (r * ok).sum(1) / np.maximum(cnt, 1), 0.0)
    W = scipy.sparse.diags(matched.astype(np.float64))
    L = _laplacian(model.faces, len(v))
    # A tiny diagonal keeps the system definite on components with no data at all.
    disp = scipy.sparse.linalg.spsolve(
        (W + smoothness * L + 1e-9 * scipy.sparse.identity(len(v))).tocsc(), matched * r_mean
    )
    posed = v + disp[:, None] * nv
    # Back to the rest pose: the inverse of each vertex's blended rotation (global placement, then skinning).
    rest = model.shape(fit.betas)
    J0 = model.joints(fit.betas)
    G = model.joint_transforms(fit.pose, J0)
    A = model.skinning_matrices(G, J0)
    blend = np.einsum("vi,vicd->vcd", model.skin_weights, A[model.skin_indices][..., :3])  # (V, 3, 3)
    world = disp[:, None] * nv @ fit.global_transform[:3, :3]  # to the model's frame (row vectors: R^T x)
    rest_detail = rest + np.linalg.solve(blend, world[..., None])[..., 0]
    J = model.mvc @ rest_detail
    Gd = model.joint_transforms(fit.pose, J)
    T = fit.global_transform
    joints = Gd[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    return DetailedBody(vertices=posed, rest_vertices=rest_detail, joints=joints, displacement=disp, matched=matched)
