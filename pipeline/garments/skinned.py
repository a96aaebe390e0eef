"""Skinned surfaces and garment layers (data types; a layer's files are :mod:`pipeline.formats.garment_layer`).

Every surface here is skinned to the body model's skeleton with the shape of the fitted body,
``betas`` (K,), fixed.  A *placement* of the body in a scan is a pose theta (J, 3) (axis-angle per
joint in its rest bone frame, as in ``pipeline/body/model.py``) and a rigid transform T (4, 4) of
the model into the scan frame; its world joint transforms are

    H_j(theta, T) = T G_j(theta, J(beta))                                    (J, 4, 4)

A surface captured at placement (theta_s, T_s) is re-posed to (theta, T) by linear blend skinning
relative to the pose it was captured in (Eq. 3 applied to relative transforms):

    v'_i = sum_k w_ik S_k v_i,     S_k = H_k(theta, T) H_k(theta_s, T_s)^-1

with w_ik its skin weights (``skin_indices``, ``skin_weights``).  The naked scan (the
:class:`pipeline.body.rig.RiggedBody`) is captured at (theta_0, T_0) = (``pose``,
``global_transform``); that placement is the dressed character's rest
(:class:`pipeline.formats.character.Character`): every garment layer is stored re-posed to it.

Units: metres; axes +Y up, +Z front (the turntable frame of the naked scan).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pipeline.body.model import BodyModel, skin_vertices


def joint_world_transforms(model: BodyModel, betas: np.ndarray, pose: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """H_j(theta, T) = T G_j(theta, J(beta)): (J, 4, 4) world transforms of the joints in a scan."""
    G = model.joint_transforms(np.asarray(pose, dtype=np.float64), model.joints(betas))
    return np.asarray(transform, dtype=np.float64) @ G


def relative_skinning(H_to: np.ndarray, H_from: np.ndarray) -> np.ndarray:
    """S_k = H_k(to) H_k(from)^-1 as (J, 3, 4) affine matrices for :func:`pipeline.body.model.skin_vertices`."""
    return (H_to @ np.linalg.inv(H_from))[:, :3, :]


@dataclasses.dataclass
class SkinnedSurface:
    """A triangle mesh skinned to the body's skeleton, as captured at one placement.

    Attributes:
        vertices: (N, 3) float64 as captured, metres, scan frame.
        faces: (F, 3) int32 triangles, outward.
        colors: (N, 3) uint8 RGB.
        skin_indices: (N, I) int32 joint per influence.  skin_weights: (N, I) float64, rows sum to 1.
        pose: (J, 3) theta_s of the capture.  transform: (4, 4) T_s of the capture.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    skin_indices: np.ndarray
    skin_weights: np.ndarray
    pose: np.ndarray
    transform: np.ndarray

    def posed(self, model: BodyModel, betas: np.ndarray, pose: np.ndarray, transform: np.ndarray) -> np.ndarray:
        """(N, 3) vertices re-posed to placement (pose, transform) (see the module docstring)."""
        S = relative_skinning(
            joint_world_transforms(model, betas, pose, transform),
            joint_world_transforms(model, betas, self.pose, self.transform),
        )
        return skin_vertices(self.vertices, self.skin_indices, self.skin_weights, S)

    def arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        return {prefix + f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_arrays(cls, z, prefix: str = "") -> SkinnedSurface:
        return cls(**{f.name: np.asarray(z[prefix + f.name]) for f in dataclasses.fields(cls)})


@dataclasses.dataclass
class GarmentLayer:
    """One garment cut from its scan, skinned, in the character's rest placement.

    Attributes:
        index: 1-based layer index (1 = innermost garment).
        type: garment type (``tshirt``, ``skirt``, ..., ``other``).
        thickness: tau, metres: the layer clears the body and every lower layer by this (Eq. 7).
        vertices: (N, 3) the garment's outer surface re-posed to the rest placement (theta_0, T_0),
            before layering; the dressed character (``pipeline.garments.layer.stack_layers``) holds
            the layered (pushed-out) vertices.
        faces: (M, 3) int32.  colors: (N, 3) uint8 (the scan's).
        skin_indices: (N, I) int32.  skin_weights: (N, I) float64.
        free: (N,) bool, the free lower part of a skirt, dress or coat (simulated, not skinned
            tightly); False elsewhere (paper Sec. 7.1).
        scanned_vertices: (N, 3) the garment as cut, in its own scan's frame.
        pose: (J, 3) theta_k, the body's pose in the garment's scan.  transform: (4, 4) T_k.
        confidence: 0..1, how well the evidence agrees with the garment type's template.
        version: artifact version (1 = automatic; each painted correction adds one).
    """

    index: int
    type: str
    thickness: float
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    skin_indices: np.ndarray
    skin_weights: np.ndarray
    free: np.ndarray
    scanned_vertices: np.ndarray
    pose: np.ndarray
    transform: np.ndarray
    confidence: float
    version: int = 1
