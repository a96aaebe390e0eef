"""Rig the naked scan with the fitted body (Hu et al. 2017, Sec. 5.2): skeleton and skin weights.

The scan keeps its own surface; it borrows the fitted model's skeleton and weights:

- skeleton: the joints of the fitted model, J(beta*) posed by theta* and placed by T_g (Eq. 1, 3),
  with each joint's bone frame B_j = R_g Rw_j O_j (its rest frame O_j carried by the fitted pose);
- skin weights: each scan vertex y is projected onto the closest triangle (a, b, c) of the fitted
  model, at barycentric coordinates (u, v, 1 - u - v), and takes
      w(y) = u w_a + v w_b + (1 - u - v) w_c
  from the model's weights (``model.skin_weights`` made dense over the joints);
- where the projection is ambiguous (the triangle faces away from the scan surface, lies far from
  it, or neighbouring scan vertices project onto different limbs: between the legs, under the
  arms) the weights are not trusted: they are re-solved as a harmonic function over the scan's
  edges (Laplace equation, the trusted vertices held fixed), so they blend smoothly across the gap;
- every vertex keeps its ``MAX_INFLUENCES`` largest weights, normalised to sum to 1.

The rigged scan's rest pose is the pose it was scanned in.  Posing it with a body-model pose theta'
moves vertex y by v' = sum_j w_j(y) G_j(theta') G_j(theta*)^-1 y (LBS relative to the scanned pose,
the same joints J(beta*) in both).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import scipy.sparse
import scipy.sparse.linalg
from scipy.spatial.transform import Rotation

from pipeline.body.fit import FitResult
from pipeline.geometry import vertex_normals
from pipeline.body.model import BodyModel, skin_vertices

MAX_INFLUENCES = 8


@dataclasses.dataclass
class RiggedBody:
    """The scan with a skeleton and skin weights.

    Attributes:
        vertices: (N, 3) scan vertices (the rest pose = as scanned), metres, scan frame.
        faces: (F, 3) int scan triangles.
        colors: (N, 3) uint8 scan colours (grey when the scan had none).
        joint_names: J names.  parents: (J,) parent index, -1 at the root.
        joint_positions: (J, 3) joint centres in the scan frame (the fitted model's).
        joint_rotations: (J, 3, 3) bone frames B_j in the scan frame (columns = local axes).
        skin_indices: (N, I) int joint per influence.  skin_weights: (N, I) float, rows sum to 1.
        betas: (K,) fitted shape.  pose: (J, 3) fitted pose.  global_transform: (4, 4).
        model_vertices: (V, 3) the fitted model surface in the scan frame.
        ambiguous: (N,) bool, vertices whose weights were re-solved rather than projected.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    joint_names: tuple[str, ...]
    parents: np.ndarray
    joint_positions: np.ndarray
    joint_rotations: np.ndarray
    skin_indices: np.ndarray
    skin_weights: np.ndarray
    betas: np.ndarray
    pose: np.ndarray
    global_transform: np.ndarray
    model_vertices: np.ndarray
    ambiguous: np.ndarray

    def save(self, path) -> None:
        """Write the RiggedBody as one npz (every attribute, arrays as they are)."""
        np.savez_compressed(path, **{f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)})

    @classmethod
    def load(cls, path) -> RiggedBody:
        with np.load(path) as z:
            missing = [f.name for f in dataclasses.fields(cls) if f.name not in z.files]
            if missing:
                raise ValueError(f"{path} is not a RiggedBody (missing {', '.join(missing)})")
            kw = {f.name: z[f.name] for f in dataclasses.fields(cls)}
        kw["joint_names"] = tuple(str(s) for s in kw["joint_names"])
        return cls(**kw)

    def posed(self, model: BodyModel, pose: np.ndarray) -> np.ndarray:
        """The scan posed by a body-model pose (J, 3) (absolute, like ``pose``): (N, 3) vertices."""
        J = model.joints(self.betas)
        G0 = model.joint_transforms(self.pose, J)
        G1 = model.joint_transforms(np.asarray(pose, dtype=np.float64), J)
        T = self.global_transform
        # Relative to the scanned pose, in the scan frame: T G1 G0^-1 T^-1.
        A = T @ G1 @ np.linalg.inv(G0) @ np.linalg.inv(T)
        return skin_vertices(self.vertices, self.skin_indices, self.skin_weights, A[:, :3, :])


def compose_pose(model: BodyModel, pose: np.ndarray, joint: str, degrees_xyz) -> np.ndarray:
    """``pose`` with joint ``joint`` turned further by XYZ Euler angles (degrees) about its own bone axes.

    The bone's local Y runs along the bone (anny's Blender-style bones), so Y twists it and X, Z bend it.
    Returns a new (J, 3) pose.
    """
    j = model.joint_index(joint)
    out = np.array(pose, dtype=np.float64, copy=True)
    extra = Rotation.from_euler("xyz", np.asarray(degrees_xyz, dtype=np.float64), degrees=True)
    out[j] = (Rotation.from_rotvec(out[j]) * extra).as_rotvec()
    return out


def _dense_weights(model: BodyModel) -> np.ndarray:
    W = np.zeros((model.n_vertices, model.n_joints))
    np.add.at(W, (np.arange(model.n_vertices)[:, None], model.skin_indices), model.skin_weights)
    return W


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0)


def transfer_weights(
    scan_vertices: np.ndarray,
    scan_faces: np.ndarray,
    model_vertices: np.ndarray,
    model_faces: np.ndarray,
    model_weights: np.ndarray,
    max_distance: float = 0.03,
    min_cos: float = 0.3,
    max_jump: float = 0.9,
) -> tuple[np.ndarray, np.ndarray]:
    """Skin weights for scan vertices from the fitted model (closest triangle, barycentric).

    Args:
        scan_vertices: (N, 3), scan_faces: (F, 3).
        model_vertices: (V, 3) fitted model in the scan frame, model_faces: (G, 3).
        model_weights: (V, J) dense skin weights of the model.
        max_distance: projections farther than this (metres) are ambiguous.
        min_cos: ... and those whose triangle normal and scan normal agree less than this.
        max_jump: ... and both ends of a scan edge whose weights differ by more than this (L1 / 2).
    Returns:
        (N, J) weights, rows summing to 1, and the (N,) bool ambiguity mask.
    """
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(model_vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(model_faces.astype(np.uint32))
    scene.add_triangles(mesh)
    ans = scene.compute_closest_points(o3d.core.Tensor(scan_vertices.astype(np.float32)))
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    uv = ans["primitive_uvs"].numpy().astype(np.float64)
    closest = ans["points"].numpy().astype(np.float64)
    # Open3D's uv are the weights of the triangle's 2nd and 3rd vertices.
    bary = np.c_[1.0 - uv.sum(1), uv]
    corners = model_faces[tri]  # (N, 3)
    W = np.einsum("nc,ncj->nj", bary, model_weights[corners])
    # Ambiguity: far, facing away, or a jump between neighbours.
    d = np.linalg.norm(closest - scan_vertices, axis=1)
    mv = model_vertices[corners]
    tn = np.cross(mv[:, 1] - mv[:, 0], mv[:, 2] - mv[:, 0])
    tn /= np.maximum(np.linalg.norm(tn, axis=1, keepdims=True), 1e-12)
    sn = vertex_normals(scan_vertices, scan_faces)
    amb = (d > max_distance) | (np.einsum("nc,nc->n", tn, sn) < min_cos)
    E = _edges(scan_faces)
    jump = 0.5 * np.abs(W[E[:, 0]] - W[E[:, 1]]).sum(1) > max_jump
    amb[E[jump].ravel()] = True
    if amb.all():
        raise ValueError("no scan vertex projects unambiguously onto the fitted body: is the fit in the scan's frame?")
    if amb.any():
        W = _harmonic_fill(W, E, amb, len(scan_vertices))
    return W, amb


def _harmonic_fill(W: np.ndarray, E: np.ndarray, unknown: np.ndarray, n: int) -> np.ndarray:
    """Solve L W = 0 on the unknown vertices (graph Laplacian over scan edges), the rest fixed.

    A component of unknown vertices with no known neighbour keeps its projected weights.
    """
    A = scipy.sparse.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n)).tocsr()
    A = A + A.T
    deg = np.asarray(A.sum(1)).ravel()
    L = scipy.sparse.diags(deg) - A
    u = np.flatnonzero(unknown)
    k = np.flatnonzero(~unknown)
    Luu = L[u][:, u].tocsc()
    Luk = L[u][:, k]
    cols = np.flatnonzero(W.any(0))
    rhs = -(Luk @ W[k][:, cols])
    # Isolated unknown islands make Luu singular: pin them softly to their projection.
    reg = 1e-6 * scipy.sparse.identity(len(u), format="csc")
    sol = scipy.sparse.linalg.splu(Luu + reg).solve(rhs + 1e-6 * W[u][:, cols])
    out = W.copy()
    out[np.ix_(u, cols)] = np.clip(sol, 0.0, None)
    s = out.sum(1, keepdims=True)
    return np.where(s > 1e-9, out / np.maximum(s, 1e-12), W)


def sparse_influences(W: np.ndarray, k: int = MAX_INFLUENCES) -> tuple[np.ndarray, np.ndarray]:
    """(N, J) dense weights -> the k largest per vertex: indices (N, k) int and weights (N, k) summing to 1."""
    k = min(k, W.shape[1])
    idx = np.argsort(-W, axis=1)[:, :k]
    w = np.take_along_axis(W, idx, axis=1)
    w = np.where(w > 1e-4, w, 0.0)
    s = w.sum(1, keepdims=True)
    w = w / np.maximum(s, 1e-12)
    idx = np.where(w > 0, idx, 0)
    return idx.astype(np.int32), w


def rig_scan(
    scan_vertices: np.ndarray,
    scan_faces: np.ndarray,
    fit: FitResult,
    model: BodyModel,
    scan_colors: np.ndarray | None = None,
) -> RiggedBody:
    """Rig a scan with a fit of the body model to it (see the module docstring).

    Args:
        scan_vertices: (N, 3) metres in the frame the fit was made in.  scan_faces: (F, 3) int.
        fit: :func:`pipeline.body.fit.fit_body` on this scan.
        scan_colors: optional (N, 3) uint8.
    """
    v = np.asarray(scan_vertices, dtype=np.float64)
    f = np.asarray(scan_faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(
            f"rigging needs a triangle mesh: vertices (N, 3) and faces (F, 3), got {v.shape} and {f.shape}"
        )
    W, amb = transfer_weights(v, f, fit.vertices, model.faces, _dense_weights(model))
    idx, w = sparse_influences(W)
    J = model.joints(fit.betas)
    G = model.joint_transforms(fit.pose, J)
    Rg = fit.global_transform[:3, :3]
    B = Rg @ G[:, :3, :3] @ model.rest_rotations
    colors = (
        np.full((len(v), 3), 180, np.uint8) if scan_colors is None else np.asarray(scan_colors, dtype=np.uint8)[:, :3]
    )
    return RiggedBody(
        vertices=v, faces=f.astype(np.int32), colors=colors, joint_names=model.joint_names, parents=model.parents.copy(),
        joint_positions=fit.joints.copy(), joint_rotations=B, skin_indices=idx, skin_weights=w,
        betas=fit.betas.copy(), pose=fit.pose.copy(), global_transform=fit.global_transform.copy(),
        model_vertices=fit.vertices.copy(), ambiguous=amb,
    )  # fmt: skip
