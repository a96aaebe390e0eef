"""The statistical body model at run time: shape, joints and linear blend skinning (numpy only).

Conventions: metres, right-handed, +Y up, +Z front (the subject faces +Z), feet on y = 0 for every
shape (the ``Root`` joint, between the soles, is the origin).  The rest pose is anny's A-pose.

Equations (Hu et al. 2017, Sec. 5.1), symbols mapped to names here:

- Eq. 2, shape:  T(beta) = T_bar + sum_k beta_k S_k
  ``template`` = T_bar (V, 3); ``shape_dirs`` = S (K, V, 3), scaled so that beta ~ N(0, I) over
  the training population; ``betas`` = beta (K,).
- Eq. 1, joints: J(beta) = Lambda T(beta) with Lambda the mean value coordinates (J, V) of the rest
  joints on T_bar.  Linear in beta, so precomputed: J(beta) = Lambda T_bar + sum_k beta_k Lambda S_k.
- Eq. 3, skinning: v'_i = G_global sum_j w_ij G_j(theta, J) G_j(0, J)^-1 v_i, where G_j is the world
  transform of joint j composed down the kinematic chain,
      G_j = G_parent(j) [ R_j | J_j - J_parent(j) ],     R_j = O_j exp([theta_j]x) O_j^T,
  theta_j (3,) the axis-angle of joint j expressed in its rest bone frame O_j (``rest_rotations``:
  columns are the bone's local axes in world coordinates; anny's Blender-style bones, local Y along
  the bone).  G_j(0, J)^-1 is the pure translation by -J_j because rest rotations are folded into R_j.
  ``skin_weights`` w (V, I) over ``skin_indices`` (V, I), I = 6 influences, rows sum to 1.

Vectorised over a leading batch axis of poses: ``pose`` (..., J, 3) gives vertices (..., V, 3).
"""

from __future__ import annotations

import dataclasses
from functools import cached_property
from pathlib import Path

import numpy as np

from pipeline.geometry import rodrigues

DATA_DIR = Path(__file__).with_name("data")
MODEL_PATH = DATA_DIR / "body_model.npz"
HELDOUT_PATH = DATA_DIR / "heldout_bodies.npz"


@dataclasses.dataclass(frozen=True, eq=False)
class BodyModel:
    """The committed statistical body model (see ``pipeline/body/build.py`` and its provenance).

    Attributes:
        template: (V, 3) float64 mean rest vertices T_bar, metres.
        shape_dirs: (K, V, 3) float64 scaled principal components S_k.
        faces: (F, 3) int32 triangles, outward oriented.
        mvc: (J, V) float64 mean value coordinates Lambda of the rest joints.
        rest_rotations: (J, 3, 3) float64 rest bone frames O_j.
        joint_names: J bone names of the game-engine rig (``pelvis``, ``thigh_l``, ...).
        parents: (J,) int parent index, -1 for the root.
        skin_indices: (V, I) int bone index per influence.
        skin_weights: (V, I) float64 weights, rows sum to 1.
        part_labels: (V,) int index into ``part_names`` per vertex.
        part_names: body part names (``head``, ``torso_upper``, ``thigh_l``, ...).
        provenance: what the model was built from (anny version, sample size, seed, variance).
    """

    template: np.ndarray
    shape_dirs: np.ndarray
    faces: np.ndarray
    mvc: np.ndarray
    rest_rotations: np.ndarray
    joint_names: tuple[str, ...]
    parents: np.ndarray
    skin_indices: np.ndarray
    skin_weights: np.ndarray
    part_labels: np.ndarray
    part_names: tuple[str, ...]
    provenance: dict

    @classmethod
    def load(cls, path: str | Path = MODEL_PATH) -> BodyModel:
        """Load the model npz (numpy only)."""
        import json

        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"body model not found at {path}; rebuild it with `python -m pipeline.body.build`")
        with np.load(path) as z:
            prov_path = path.with_name("provenance.json")
            return cls(
                template=z["template"].astype(np.float64),
                shape_dirs=z["shape_dirs"].astype(np.float64),
                faces=z["faces"].astype(np.int32),
                mvc=z["mvc"].astype(np.float64),
                rest_rotations=z["rest_rotations"].astype(np.float64),
                joint_names=tuple(str(s) for s in z["joint_names"]),
                parents=z["parents"].astype(np.int64),
                skin_indices=z["skin_indices"].astype(np.int64),
                skin_weights=z["skin_weights"].astype(np.float64),
                part_labels=z["part_labels"].astype(np.int64),
                part_names=tuple(str(s) for s in z["part_names"]),
                provenance=json.loads(prov_path.read_text()) if prov_path.exists() else {},
            )

    # ---- sizes ----------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return self.template.shape[0]

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_shape(self) -> int:
        return self.shape_dirs.shape[0]

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"no joint {name!r}; the rig has {', '.join(self.joint_names)}") from None

    def part_mask(self, *names: str) -> np.ndarray:
        """(V,) bool: vertices labelled with any of the given body parts."""
        unknown = [n for n in names if n not in self.part_names]
        if unknown:
            raise KeyError(f"unknown body part(s) {unknown}; known: {', '.join(self.part_names)}")
        ids = [self.part_names.index(n) for n in names]
        return np.isin(self.part_labels, ids)

    # ---- Eq. 2 and Eq. 1 -------------------------------------------------------------------
    @cached_property
    def _joint_template(self) -> np.ndarray:
        return self.mvc @ self.template  # (J, 3)

    @cached_property
    def _joint_dirs(self) -> np.ndarray:
        return np.einsum("jv,kvc->kjc", self.mvc, self.shape_dirs)  # (K, J, 3)

    @cached_property
    def _topo_levels(self) -> list[np.ndarray]:
        depth = np.zeros(self.n_joints, dtype=np.int64)
        for j in range(self.n_joints):  # parents come before children in the rig
            p = self.parents[j]
            depth[j] = 0 if p < 0 else depth[p] + 1
        return [np.flatnonzero(depth == d) for d in range(depth.max() + 1)]

    def _check_betas(self, betas) -> np.ndarray:
        b = np.zeros(self.n_shape) if betas is None else np.asarray(betas, dtype=np.float64)
        if b.shape[-1:] != (self.n_shape,):
            raise ValueError(f"betas must have {self.n_shape} coefficients in the last axis, got shape {b.shape}")
        if not np.all(np.isfinite(b)):
            raise ValueError("betas contain NaN or inf")
        return b

    def shape(self, betas: np.ndarray | None = None) -> np.ndarray:
        """Rest vertices T(beta) (Eq. 2).  betas: (..., K) -> (..., V, 3) float64 metres."""
        b = self._check_betas(betas)
        return self.template + np.tensordot(b, self.shape_dirs, axes=(-1, 0))

    def joints(self, betas: np.ndarray | None = None) -> np.ndarray:
        """Rest joint centres J(beta) = Lambda T(beta) (Eq. 1).  (..., K) -> (..., J, 3)."""
        b = self._check_betas(betas)
        return self._joint_template + np.tensordot(b, self._joint_dirs, axes=(-1, 0))

    def project(self, vertices: np.ndarray) -> np.ndarray:
        """Least-squares shape coefficients of rest vertices in the model topology.

        vertices: (..., V, 3) -> betas (..., K).  Uses the orthogonality of the components.
        """
        d = np.asarray(vertices, dtype=np.float64) - self.template
        S = self.shape_dirs.reshape(self.n_shape, -1)
        return d.reshape(d.shape[:-2] + (-1,)) @ S.T / np.einsum("ki,ki->k", S, S)

    # ---- Eq. 3 -----------------------------------------------------------------------------
    def joint_transforms(self, pose: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """World transforms G_j of every joint for a pose.

        Args:
            pose: (..., J, 3) axis-angle per joint in its rest bone frame, radians.
            joints: (..., J, 3) rest joint centres (from :meth:`joints`).
        Returns:
            (..., J, 4, 4) float64; G_j maps joint j's rest-aligned local frame to the world.
        """
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape[-2:] != (self.n_joints, 3):
            raise ValueError(f"pose must be (..., {self.n_joints}, 3) axis-angle, got {pose.shape}")
        if not np.all(np.isfinite(pose)):
            raise ValueError("pose contains NaN or inf")
        batch = np.broadcast_shapes(pose.shape[:-2], np.shape(joints)[:-2])
        pose = np.broadcast_to(pose, batch + pose.shape[-2:])
        joints = np.broadcast_to(joints, batch + (self.n_joints, 3))
        O = self.rest_rotations
        R = O @ rodrigues(pose) @ np.swapaxes(O, -1, -2)  # R_j = O_j exp(theta_j) O_j^T
        parent_pos = np.where(self.parents[:, None] >= 0, joints[..., np.maximum(self.parents, 0), :], 0.0)
        local = np.zeros(batch + (self.n_joints, 4, 4))
        local[..., :3, :3] = R
        local[..., :3, 3] = joints - parent_pos
        local[..., 3, 3] = 1.0
        G = np.empty_like(local)
        for level in self._topo_levels:
            par = self.parents[level]
            if par[0] < 0:
                G[..., level, :, :] = local[..., level, :, :]
            else:
                G[..., level, :, :] = G[..., par, :, :] @ local[..., level, :, :]
        return G

    def skinning_matrices(self, G: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """G_j G_j(0)^-1 = G_j [I | -J_j]: (..., J, 4, 4) -> (..., J, 3, 4) affine per joint."""
        A = G[..., :3, :].copy()
        A[..., :, 3] -= np.einsum("...jab,...jb->...ja", G[..., :3, :3], joints)
        return A

    def skin(
        self,
        rest_vertices: np.ndarray,
        skinning: np.ndarray,
        global_transform: np.ndarray | None = None,
    ) -> np.ndarray:
        """Linear blend skinning (Eq. 3) with this model's weights.

        Args:
            rest_vertices: (..., V, 3) rest vertices in model topology.
            skinning: (..., J, 3, 4) from :meth:`skinning_matrices`.
            global_transform: optional (..., 4, 4) applied last (turntable or world placement).
        Returns:
            (..., V, 3) posed vertices.
        """
        return skin_vertices(rest_vertices, self.skin_indices, self.skin_weights, skinning, global_transform)

    def posed(
        self,
        betas: np.ndarray | None = None,
        pose: np.ndarray | None = None,
        global_transform: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Posed vertices and joint positions M(beta, theta).

        Args:
            betas: (K,) or (..., K) shape coefficients (None: the mean body).
            pose: (..., J, 3) axis-angle per joint (None: the rest A-pose).
            global_transform: optional (..., 4, 4) rigid (or similarity) placement.
        Returns:
            vertices (..., V, 3) and joint positions (..., J, 3), metres.
        """
        rest = self.shape(betas)
        J = self.joints(betas)
        if pose is None:
            pose = np.zeros((self.n_joints, 3))
        G = self.joint_transforms(pose, J)
        verts = self.skin(rest, self.skinning_matrices(G, J), global_transform)
        jpos = G[..., :3, 3]
        if global_transform is not None:
            T = np.asarray(global_transform, dtype=np.float64)
            jpos = np.einsum("...ab,...jb->...ja", T[..., :3, :3], jpos) + T[..., None, :3, 3]
        return verts, jpos


def skin_vertices(
    rest_vertices: np.ndarray,
    indices: np.ndarray,
    weights: np.ndarray,
    skinning: np.ndarray,
    global_transform: np.ndarray | None = None,
) -> np.ndarray:
    """Sparse linear blend skinning: v'_i = T sum_k w_ik A_{idx_ik} [v_i; 1].

    Args:
        rest_vertices: (..., V, 3).
        indices: (V, I) int joint index per influence.
        weights: (V, I) float weights, rows sum to 1.
        skinning: (..., J, 3, 4) per-joint affine skinning matrices.
        global_transform: optional (..., 4, 4).
    Returns:
        (..., V, 3) float64.
    """
    # Blend the matrices first (V x I x 12 flops) then apply once: cheaper than skinning I times.
    A = np.einsum(
        "...vi,...vicd->...vcd",
        np.broadcast_to(weights, skinning.shape[:-3] + weights.shape),
        skinning[..., indices, :, :],
    )
    v = np.einsum("...vcd,...vd->...vc", A[..., :3], rest_vertices) + A[..., 3]
    if global_transform is not None:
        T = np.asarray(global_transform, dtype=np.float64)
        v = np.einsum("...ab,...vb->...va", T[..., :3, :3], v) + T[..., None, :3, 3]
    return v


def load_heldout(path: str | Path = HELDOUT_PATH) -> dict[str, np.ndarray]:
    """Held-out anny bodies (not in the PCA sample): ``vertices`` (N, V, 3), ``joints`` (N, J, 3), ``kind`` (N,)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}
