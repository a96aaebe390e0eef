"""The dressed character of a virtual subject (``pipeline.synth.subject.make_subject``): its body
rigged with the body model's own weights and its exact garments as the layers, in the scan's
turntable frame (metres, +Y up, +Z front), as a :class:`pipeline.formats.character.Character`."""

from __future__ import annotations

import numpy as np

from pipeline.body.model import BodyModel
from pipeline.body.rig import RiggedBody
from pipeline.formats.character import Character, Layer


def rig_model_body(
    model: BodyModel, vertices: np.ndarray, betas: np.ndarray, pose: np.ndarray, color=None
) -> RiggedBody:
    """A RiggedBody for a body in model topology posed by ``pose`` in the model frame (T_0 = I),
    with the model's own skin weights (no transfer needed: the topology is the model's)."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.shape != (model.n_vertices, 3):
        raise ValueError(f"body vertices must be the model topology ({model.n_vertices}, 3), got {v.shape}")
    J = model.joints(betas)
    G = model.joint_transforms(pose, J)
    rgb = (
        np.full((len(v), 3), 180, np.uint8)
        if color is None
        else np.tile(np.round(np.asarray(color) * 255).astype(np.uint8), (len(v), 1))
    )
    return RiggedBody(
        vertices=v, faces=model.faces.astype(np.int32), colors=rgb, joint_names=model.joint_names,
        parents=model.parents.copy(), joint_positions=G[:, :3, 3].copy(), joint_rotations=G[:, :3, :3] @ model.rest_rotations,
        skin_indices=model.skin_indices.astype(np.int32), skin_weights=model.skin_weights.copy(),
        betas=np.asarray(betas, dtype=np.float64).copy(), pose=np.asarray(pose, dtype=np.float64).copy(),
        global_transform=np.eye(4), model_vertices=v.copy(), ambiguous=np.zeros(len(v), bool),
    )  # fmt: skip


def character_from_subject(
    subject, model: BodyModel | None = None, scan: int = -1, name: str | None = None
) -> Character:
    """The character of a virtual subject as dressed in scan ``scan`` (default the last: every
    garment), with the subject's exact garments (not skinned: the animation skins them).

    The body is rigged with the model's own weights; shape betas are the subject's (or, for a
    held-out anny body, their least-squares projection).
    """
    model = model or BodyModel.load()
    s = subject.scans[scan]
    betas = subject.betas if subject.betas is not None else model.project(subject.rest_vertices)
    body = rig_model_body(model, s.body, betas, s.pose, color=subject.skin_color)
    layers = [
        Layer(
            type=g.type.name, vertices=g.vertices, faces=g.faces, thickness=g.type.thickness, free=g.free, color=g.color
        )
        for g in s.garments
    ]
    return Character(body=body, layers=layers, name=name or f"subject_{subject.seed}")
