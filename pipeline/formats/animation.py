"""The Animation artifact: a baked animation (skeleton per frame, the body's skin, the garments'
point caches) and its folder on disk (ANIM_DIR).  ``pipeline.animation.bake`` makes one from a
dressed character and a motion; ``station animate`` and the service's ``animate`` job write it,
``station export`` and the browser preview read it.

ANIM_DIR (written by :func:`save_animation`, atomically)::

    ANIM_DIR/animation.json   kind "layerscan.animation", version 1, fps, frames, mode, weighting,
                              character, clip, joint_names, layers (index, type, vertices,
                              triangles, colour), metrics, timings, settings, files
    ANIM_DIR/animation.npz    parents (J,), bind_transforms (J, 4, 4) and joint_transforms
                              (F, J, 4, 4): world bone frames (columns = bone axes, translation =
                              joint centre) at the bind pose and per frame; body_vertices (V, 3)
                              bind pose, body_faces, body_skin_indices, body_skin_weights,
                              body_color (3,); per layer I (1-based): layer_I_faces (M, 3),
                              layer_I_positions (F, N, 3) float32, layer_I_physics_weight (N,)
    ANIM_DIR/animation.glb    the glTF 2.0 export (``pipeline.animation.export_gltf``), for a
                              browser: skinned body with its skeletal animation, garments as
                              morph-target point caches

World frame: metres, +Y up, +Z front, feet on y = 0 at the start (the body model's frame with the
motion's root translation).  A body vertex b at the bind pose moves to
sum_k w_k M_{j_k}(f) B_{j_k}^-1 b with M = joint_transforms[f], B = bind_transforms.

The transforms' direction: ``bind_transforms`` and ``joint_transforms`` map a bone's own frame
into the world (bone to world); M_j(f) B_j^-1 (:meth:`Animation.skinning`) maps a bind-pose point
to frame f.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from pipeline.body.model import skin_vertices
from pipeline.folders import staged_folder

FORMAT_KIND = "layerscan.animation"
FORMAT_VERSION = 1


@dataclasses.dataclass
class AnimatedLayer:
    """One garment layer's point cache: ``positions`` (F, N, 3) float32, ``faces`` (M, 3),
    ``physics_weight`` (N,) the w_p used (0 in lbs mode, 1 in physics mode)."""

    type: str
    faces: np.ndarray
    positions: np.ndarray
    color: np.ndarray
    physics_weight: np.ndarray


@dataclasses.dataclass
class Animation:
    """A baked animation (see the module docstring for the frame conventions).

    Attributes:
        fps: frames per second.  mode: blend, lbs or physics.  weighting: smooth or paper (blend).
        joint_names: J.  parents: (J,).
        bind_transforms: (J, 4, 4) world bone frames at the bind pose.
        joint_transforms: (F, J, 4, 4) world bone frames per frame.
        body_vertices: (V, 3) bind-pose body.  body_faces: (F, 3).  body_skin_indices,
        body_skin_weights: (V, I).  body_color: (3,) sRGB.
        layers: garment point caches, innermost first.
        info: character, clip, settings, metrics, timings (JSON-ready).
    """

    fps: float
    mode: str
    weighting: str
    joint_names: tuple[str, ...]
    parents: np.ndarray
    bind_transforms: np.ndarray
    joint_transforms: np.ndarray
    body_vertices: np.ndarray
    body_faces: np.ndarray
    body_skin_indices: np.ndarray
    body_skin_weights: np.ndarray
    body_color: np.ndarray
    layers: list[AnimatedLayer]
    info: dict

    @property
    def n_frames(self) -> int:
        return int(self.joint_transforms.shape[0])

    def skinning(self, frame: int) -> np.ndarray:
        """(J, 3, 4) M_j(f) B_j^-1 for frame ``frame``."""
        return (self.joint_transforms[frame] @ np.linalg.inv(self.bind_transforms))[:, :3, :]

    def body_positions(self, frame: int) -> np.ndarray:
        """(V, 3) the skinned body at frame ``frame``."""
        return skin_vertices(self.body_vertices, self.body_skin_indices, self.body_skin_weights, self.skinning(frame))


def save_animation(anim: Animation, out_dir: str | Path, gltf: bool = True) -> Path:
    """Write ANIM_DIR (see the module docstring) atomically; with ``gltf`` also animation.glb."""
    out_dir = Path(out_dir)
    with staged_folder(out_dir, "animation.json", "animation") as tmp:
        arrays = {
            "parents": anim.parents, "bind_transforms": anim.bind_transforms, "joint_transforms": anim.joint_transforms,
            "body_vertices": anim.body_vertices, "body_faces": anim.body_faces, "body_skin_indices": anim.body_skin_indices,
            "body_skin_weights": anim.body_skin_weights, "body_color": anim.body_color,
        }  # fmt: skip
        for i, L in enumerate(anim.layers, start=1):
            arrays[f"layer_{i}_faces"] = L.faces
            arrays[f"layer_{i}_positions"] = L.positions.astype(np.float32)
            arrays[f"layer_{i}_physics_weight"] = L.physics_weight
        np.savez(tmp / "animation.npz", **arrays)
        files = {"arrays": "animation.npz"}
        if gltf:
            from pipeline.animation.export_gltf import write_gltf

            write_gltf(anim, tmp / "animation.glb")
            files["gltf"] = "animation.glb"
        meta = {
            "kind": FORMAT_KIND, "version": FORMAT_VERSION, "fps": anim.fps, "frames": anim.n_frames, "mode": anim.mode,
            "weighting": anim.weighting, "joint_names": list(anim.joint_names), "units": "metres", "axes": "+Y up, +Z front",
            "layers": [{"index": i, "type": L.type, "vertices": int(L.positions.shape[1]), "triangles": len(L.faces),
                        "color": [float(c) for c in L.color]} for i, L in enumerate(anim.layers, start=1)],
            "files": files, **anim.info,
        }  # fmt: skip
        (tmp / "animation.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out_dir


def load_animation(path: str | Path) -> Animation:
    """Read an ANIM_DIR written by :func:`save_animation`."""
    root = Path(path)
    meta_path = root / "animation.json"
    if not meta_path.exists():
        raise FileNotFoundError(
            f"{root} is not an animation folder (no animation.json); make one with `station animate`"
        )
    meta = json.loads(meta_path.read_text())
    if meta.get("kind") != FORMAT_KIND or meta.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"{meta_path}: not a version {FORMAT_VERSION} {FORMAT_KIND} (kind {meta.get('kind')!r}, version {meta.get('version')!r})"
        )
    with np.load(root / meta["files"]["arrays"]) as z:
        layers = [
            AnimatedLayer(type=str(e["type"]), faces=z[f"layer_{e['index']}_faces"], positions=z[f"layer_{e['index']}_positions"],
                          color=np.asarray(e["color"]), physics_weight=z[f"layer_{e['index']}_physics_weight"])
            for e in meta["layers"]
        ]  # fmt: skip
        info = {
            k: v
            for k, v in meta.items()
            if k
            not in (
                "kind",
                "version",
                "fps",
                "frames",
                "mode",
                "weighting",
                "joint_names",
                "layers",
                "files",
                "units",
                "axes",
            )
        }
        return Animation(
            fps=float(meta["fps"]), mode=meta["mode"], weighting=meta["weighting"], joint_names=tuple(meta["joint_names"]),
            parents=z["parents"], bind_transforms=z["bind_transforms"], joint_transforms=z["joint_transforms"],
            body_vertices=z["body_vertices"], body_faces=z["body_faces"], body_skin_indices=z["body_skin_indices"],
            body_skin_weights=z["body_skin_weights"], body_color=z["body_color"], layers=layers, info=info,
        )  # fmt: skip
