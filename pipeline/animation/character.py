"""The dressed character that animation takes as input, and its folder on disk (CHARACTER_DIR).

A :class:`Character` is a rigged body (:class:`pipeline.body.rig.RiggedBody`: the naked scan with
the fitted model's skeleton and skin weights, at its rest placement = the pose ``pose`` and frame
``global_transform`` it was scanned in) plus its garment layers, innermost first, each an open
triangle mesh (the cloth's OUTER surface, faces outward) already re-posed to that same rest
placement and layered (every layer clears the body and each lower layer by its thickness, Eq. 7).

Units: metres.  Axes: +Y up, +Z front, right-handed (the naked scan's turntable frame).

Animating it (``pipeline.animation.bake``) moves everything into the body model's world frame:
feet on y = 0, facing +Z, plus the motion's root translation.  With the model's joint transforms
G_j(theta, J(beta)) (Eq. 3), the rest placement (theta_0, T_0) and a motion frame (theta_f, r_f),
every rest point x (body or garment) is skinned by

    A_j(f) = Tr(r_f) G_j(theta_f) G_j(theta_0)^-1 T_0^-1,       x' = sum_k w_k A_{j_k}(f) x

(``skinning_matrices``), Tr(r) the translation by r.

CHARACTER_DIR format, version 1 (what :func:`save_character` writes and :func:`load_character`
reads; write it the same way from the garment extraction)::

    CHARACTER_DIR/character.json
        {"kind": "layerscan.character", "version": 1, "name": "...",
         "units": "metres", "axes": "+Y up, +Z front",
         "body": "body.npz",
         "layers": [                                   innermost first; [] = the body alone
            {"index": 1,                               1-based, innermost = 1
             "type": "tshirt",                         tshirt, longsleeve, shorts, trousers, skirt,
                                                       dress, coat, or any other name (then the
                                                       "other" cloth preset is used)
             "thickness_m": 0.0015,                    tau: the clearance it keeps over what is below
             "mesh": "layer_1_tshirt.ply",             (N, 3) vertices + (M, 3) triangles
             "free": "layer_1_free.npy",               optional; absent = no free part
             "color": [0.8, 0.1, 0.1],                 optional sRGB in [0, 1]
             "cloth": {"friction": 0.4}}               optional overrides of the cloth preset
         ]}                                             (field names of ClothParams)
    CHARACTER_DIR/body.npz           a RiggedBody (``RiggedBody.save``: vertices, faces, colors,
                                     joint_names, parents, joint_positions, joint_rotations,
                                     skin_indices, skin_weights, betas, pose, global_transform,
                                     model_vertices, ambiguous), in the rest placement
    CHARACTER_DIR/layer_I_TYPE.ply   garment I's outer surface at the rest placement, layered
    CHARACTER_DIR/layer_I_free.npy   (N_I,) bool: the free, flared lower part (skirt, dress, coat)

Paths in character.json are relative to CHARACTER_DIR and must stay inside it.  Instead of
character.json the folder may hold one ``dressed_character.npz`` written by
``pipeline.garments.character.DressedCharacter.save`` (body arrays, ``n_layers`` and
``layer_I_<field>`` with each layer's ``layered_vertices``); it is read by its keys.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from pipeline.body.model import BodyModel
from pipeline.body.rig import RiggedBody
from pipeline.folders import staged_folder

FORMAT_KIND = "layerscan.character"
FORMAT_VERSION = 1


@dataclasses.dataclass
class Layer:
    """One garment layer of a character, at the body's rest placement.

    Attributes:
        type: garment type name (selects the cloth preset).
        vertices: (N, 3) float64 outer cloth surface, metres.
        faces: (M, 3) int32 triangles, outward.
        thickness: tau, metres.
        free: (N,) bool, the free (flared) lower part; all False for fitted garments.
        color: (3,) float sRGB in [0, 1].
        cloth: overrides of the cloth preset (``pipeline.animation.cloth.ClothParams`` fields).
    """

    type: str
    vertices: np.ndarray
    faces: np.ndarray
    thickness: float
    free: np.ndarray
    color: np.ndarray = dataclasses.field(default_factory=lambda: np.array([0.6, 0.6, 0.6]))
    cloth: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int32)
        self.free = np.zeros(len(self.vertices), bool) if self.free is None else np.asarray(self.free, dtype=bool)
        self.color = np.asarray(self.color, dtype=np.float64)
        v, f = self.vertices, self.faces
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
            raise ValueError(f"layer {self.type!r}: vertices must be (N >= 3, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"layer {self.type!r}: faces must be (M > 0, 3), got {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"layer {self.type!r}: faces index vertices outside 0..{len(v) - 1}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"layer {self.type!r}: vertices contain NaN or inf")
        if self.free.shape != (len(v),):
            raise ValueError(f"layer {self.type!r}: free must be ({len(v)},) bool, got {self.free.shape}")
        if not (np.isfinite(self.thickness) and 0 <= self.thickness < 0.05):
            raise ValueError(f"layer {self.type!r}: thickness must be in [0, 0.05) m, got {self.thickness}")


@dataclasses.dataclass
class Character:
    """A rigged body and its garment layers, innermost first (see the module docstring)."""

    body: RiggedBody
    layers: list[Layer]
    name: str = "character"

    @property
    def n_layers(self) -> int:
        return len(self.layers)

    def rest_joint_transforms(self, model: BodyModel) -> np.ndarray:
        """(J, 4, 4) G_j(theta_0, J(beta)) of the rest placement, in the model frame."""
        return model.joint_transforms(self.body.pose, model.joints(self.body.betas))

    def to_model_frame(self) -> np.ndarray:
        """(4, 4) T_0^-1: the rest placement's frame to the model frame."""
        return np.linalg.inv(np.asarray(self.body.global_transform, dtype=np.float64))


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


# ---- from a virtual subject -------------------------------------------------------------------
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
    """The character of a virtual subject (``pipeline.synth.subject.make_subject``) as dressed in
    scan ``scan`` (default the last: every garment), with the subject's exact garments.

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


# ---- on disk ----------------------------------------------------------------------------------
def _inside(root: Path, rel: str) -> Path:
    p = (root / rel).resolve()
    if root.resolve() not in p.parents:
        raise ValueError(f"{root / 'character.json'}: path {rel!r} leaves the character folder")
    return p


def save_character(character: Character, out_dir: str | Path) -> Path:
    """Write ``character`` as a CHARACTER_DIR (format above), atomically: a temporary folder
    renamed into place.  An existing folder is replaced only if it is a character folder."""
    import trimesh

    out_dir = Path(out_dir)
    with staged_folder(out_dir, "character.json", "character") as tmp:
        character.body.save(tmp / "body.npz")
        entries = []
        for i, layer in enumerate(character.layers, start=1):
            mesh = f"layer_{i}_{layer.type}.ply"
            rgba = np.tile(
                np.r_[np.round(np.clip(layer.color, 0, 1) * 255), 255].astype(np.uint8), (len(layer.vertices), 1)
            )
            trimesh.Trimesh(layer.vertices, layer.faces, vertex_colors=rgba, process=False).export(tmp / mesh)
            np.save(tmp / f"layer_{i}_free.npy", layer.free)
            entries.append({"index": i, "type": layer.type, "thickness_m": float(layer.thickness), "mesh": mesh,
                            "free": f"layer_{i}_free.npy", "color": [float(c) for c in layer.color], "cloth": dict(layer.cloth)})  # fmt: skip
        meta = {"kind": FORMAT_KIND, "version": FORMAT_VERSION, "name": character.name, "units": "metres",
                "axes": "+Y up, +Z front", "body": "body.npz", "layers": entries}  # fmt: skip
        (tmp / "character.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out_dir


def load_character(path: str | Path) -> Character:
    """Read a CHARACTER_DIR (``character.json`` + files, or one ``dressed_character.npz``).

    Raises:
        FileNotFoundError: not a character folder.
        ValueError: a malformed manifest, a path outside the folder, inconsistent arrays.
    """
    root = Path(path)
    meta_path = root / "character.json"
    if not meta_path.exists():
        npz = root / "dressed_character.npz" if root.is_dir() else root
        if npz.suffix == ".npz" and npz.exists():
            return _load_dressed_npz(npz)
        raise FileNotFoundError(f"{root} is not a character folder (no character.json or dressed_character.npz)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{meta_path}: not JSON ({e})") from None
    if meta.get("kind") != FORMAT_KIND:
        raise ValueError(f"{meta_path}: kind is {meta.get('kind')!r}, expected {FORMAT_KIND!r}")
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"{meta_path}: version {meta.get('version')!r} is not supported (this reader knows {FORMAT_VERSION})"
        )
    body = RiggedBody.load(_inside(root, meta.get("body", "body.npz")))
    body.joint_names = tuple(str(n) for n in body.joint_names)
    import trimesh

    layers = []
    for k, e in enumerate(meta.get("layers", []), start=1):
        for key in ("type", "thickness_m", "mesh"):
            if key not in e:
                raise ValueError(f"{meta_path}: layer {k} has no {key!r}")
        mesh = trimesh.load(_inside(root, e["mesh"]), process=False, force="mesh")
        free = np.load(_inside(root, e["free"])) if e.get("free") else None
        layers.append(Layer(type=str(e["type"]), vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces), thickness=float(e["thickness_m"]),
                            free=free, color=np.asarray(e.get("color", [0.6, 0.6, 0.6])), cloth=dict(e.get("cloth", {}))))  # fmt: skip
    return Character(body=body, layers=layers, name=str(meta.get("name", root.name)))


def _load_dressed_npz(path: Path) -> Character:
    """A ``DressedCharacter.save`` npz read by its keys (see the module docstring)."""
    with np.load(path) as z:
        need = ["body_vertices", "body_faces", "body_skin_indices", "body_skin_weights", "joint_names", "parents",
                "joint_positions", "joint_rotations", "betas", "pose", "global_transform", "n_layers"]  # fmt: skip
        missing = [k for k in need if k not in z.files]
        if missing:
            raise ValueError(f"{path} is not a dressed character (missing {', '.join(missing)})")
        v = z["body_vertices"].astype(np.float64)
        body = RiggedBody(
            vertices=v, faces=z["body_faces"].astype(np.int32),
            colors=z["body_colors"] if "body_colors" in z.files else np.full((len(v), 3), 180, np.uint8),
            joint_names=tuple(str(s) for s in z["joint_names"]), parents=z["parents"].astype(np.int64),
            joint_positions=z["joint_positions"], joint_rotations=z["joint_rotations"],
            skin_indices=z["body_skin_indices"].astype(np.int32), skin_weights=z["body_skin_weights"].astype(np.float64),
            betas=z["betas"], pose=z["pose"], global_transform=z["global_transform"], model_vertices=v.copy(),
            ambiguous=np.zeros(len(v), bool),
        )  # fmt: skip
        layers = []
        for i in range(1, int(z["n_layers"]) + 1):
            key = f"layer_{i}_layered_vertices" if f"layer_{i}_layered_vertices" in z.files else f"layer_{i}_vertices"
            colors = z[f"layer_{i}_colors"] if f"layer_{i}_colors" in z.files else None
            color = (
                np.asarray(colors, dtype=np.float64).mean(0) / 255.0
                if colors is not None and len(colors)
                else np.array([0.6, 0.6, 0.6])
            )
            layers.append(Layer(type=str(z[f"layer_{i}_type"]), vertices=z[key], faces=z[f"layer_{i}_faces"], thickness=float(z[f"layer_{i}_thickness"]),
                                free=z[f"layer_{i}_free"] if f"layer_{i}_free" in z.files else None, color=color))  # fmt: skip
    return Character(
        body=body, layers=layers, name=path.parent.name if path.name == "dressed_character.npz" else path.stem
    )
