"""Skinning the dressed character (:class:`pipeline.formats.character.Character`) by a motion.

Animating it (``pipeline.animation.bake``) moves everything into the body model's world frame:
feet on y = 0, facing +Z, plus the motion's root translation.  With the model's joint transforms
G_j(theta, J(beta)) (Eq. 3), the rest placement (theta_0, T_0) and a motion frame (theta_f, r_f),
every rest point x (body or garment) is skinned by

    A_j(f) = Tr(r_f) G_j(theta_f) G_j(theta_0)^-1 T_0^-1,       x' = sum_k w_k A_{j_k}(f) x

(:func:`skinning_matrices`), Tr(r) the translation by r.

Units: metres; axes +Y up, +Z front.
"""

from __future__ import annotations

import numpy as np

from pipeline.body.model import BodyModel
from pipeline.formats.character import Character


def skinning_matrices(
    model: BodyModel, character: Character, poses: np.ndarray, root_translation: np.ndarray
) -> np.ndarray:
    """A_j(f) = Tr(r_f) G_j(theta_f) G_j(theta_0)^-1 T_0^-1 for every frame.

    Args:
        poses: (F, J, 3) axis-angle body-model poses.  root_translation: (F, 3) metres.
    Returns:
        (F, J, 3, 4) float64 affine skinning matrices taking rest points (rest placement frame) to
        the animated world frame.
    """
    J = model.joints(character.body.betas)
    G1 = model.joint_transforms(np.asarray(poses, dtype=np.float64), J)
    G0inv = np.linalg.inv(model.joint_transforms(character.body.pose, J))
    A = G1 @ (G0inv @ character.to_model_frame())[None]
    A[..., :3, 3] += np.asarray(root_translation, dtype=np.float64)[:, None, :]
    return A[..., :3, :]


def world_joint_transforms(
    model: BodyModel, character: Character, poses: np.ndarray, root_translation: np.ndarray
) -> np.ndarray:
    """(F, J, 4, 4) world transform of each joint's bone frame: Tr(r_f) G_j(theta_f) [O_j | 0].

    Columns of the rotation are the bone's local axes in the world (as ``RiggedBody.joint_rotations``
    at rest), the translation is the joint centre.
    """
    J = model.joints(character.body.betas)
    G = model.joint_transforms(np.asarray(poses, dtype=np.float64), J)
    M = G.copy()
    M[..., :3, :3] = G[..., :3, :3] @ model.rest_rotations
    M[..., :3, 3] += np.asarray(root_translation, dtype=np.float64)[:, None, :]
    return M
