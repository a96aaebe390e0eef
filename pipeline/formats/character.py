"""The dressed character: a rigged body and its garment layers, and its folder on disk (CHARACTER_DIR).

A :class:`Character` is a rigged body (:class:`pipeline.body.rig.RiggedBody`: the naked scan with
the fitted model's skeleton and skin weights) plus its garment layers, innermost first, each an
open triangle mesh (the cloth's OUTER surface, faces outward) already re-posed to the body's rest
placement and layered: every layer clears the body and each lower layer by its thickness (Eq. 7,
``pipeline.garments.layer.stack_layers``).  The dress stage (``station dress``, the service's
``dress`` job) writes one from the extracted layers; ``station character`` writes one from a virtual
subject's exact garments (``pipeline.synth.character``); the animation (``station animate``, the
``animate`` job) reads either.

Units: metres.  Axes: +Y up, +Z front, right-handed: the naked scan's turntable frame.  The rest
placement is the pose theta_0 = ``body.pose`` (J, 3) axis-angle per joint and the transform
T_0 = ``body.global_transform`` (4, 4), which maps body-model coordinates into the scan frame
(``T_scan_model``; :meth:`Character.to_model_frame` is its inverse).

CHARACTER_DIR, version 2 (what :func:`save_character` writes and :func:`load_character` reads)::

    CHARACTER_DIR/character.json
        {"kind": "layerscan.character", "version": 2, "name": "...",
         "units": "metres", "axes": "+Y up, +Z front",
         "body": "body.npz",
         "layers": [                                   innermost first; [] = the body alone
            {"index": 1,                               1-based, innermost = 1
             "type": "tshirt",                         tshirt, longsleeve, shorts, trousers, skirt,
                                                       dress, coat, or any other name (then the
                                                       "other" cloth preset is used)
             "thickness_m": 0.0015,                    tau: the clearance it keeps over what is below
             "arrays": "layer_1.npz",                  the layer's arrays (below)
             "mesh": "layer_1_tshirt.ply",             the same surface for viewers (not read back)
             "vertices": 5120, "free_vertices": 0,     counts, for readers of the JSON alone
             "skinned": true,                          whether layer_1.npz holds skin weights
             "color": [0.8, 0.1, 0.1],                 sRGB in [0, 1]
             "cloth": {"friction": 0.4}}               overrides of the cloth preset
         ],                                             (field names of ClothParams)
         ...}                                          a producer's notes under other keys (the dress
                                                       stage's Eq. 7 figures and inputs); not read
    CHARACTER_DIR/body.npz       the RiggedBody (``RiggedBody.save``), in the rest placement
    CHARACTER_DIR/body.ply       the body with its colours, for viewers (not read back)
    CHARACTER_DIR/layer_I.npz    vertices (N, 3) float64, faces (M, 3) int32, free (N,) bool,
                                 vertex_colors (N, 3) uint8 (optional), and, for a layer extracted
                                 from a scan, the skin weights it was built with: skin_indices
                                 (N, I) int32, skin_weights (N, I) float64
    CHARACTER_DIR/layer_I_TYPE.ply  layer I with its colours, for viewers (not read back)

Paths in character.json are relative to CHARACTER_DIR and must stay inside it.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.body.rig import RiggedBody
from pipeline.folders import read_document, staged_folder

FORMAT_KIND = "layerscan.character"
FORMAT_VERSION = 2
MANIFEST = "character.json"
_GREY = (0.6, 0.6, 0.6)
_FORMAT_KEYS = ("kind", "version", "name", "units", "axes", "body", "layers")


@dataclasses.dataclass
class Layer:
    """One garment layer of a character, at the body's rest placement.

    Attributes:
        type: garment type name (selects the cloth preset).
        vertices: (N, 3) float64 outer cloth surface after layering, metres.
        faces: (M, 3) int32 triangles, outward.
        thickness: tau, metres.
        free: (N,) bool, the free (flared) lower part; all False for fitted garments (None = so).
        color: (3,) float sRGB in [0, 1], the layer's colour in previews and exports.
        cloth: overrides of the cloth preset (``pipeline.animation.cloth.ClothParams`` fields).
        vertex_colors: (N, 3) uint8 per vertex (the scan's), or None.
        skin_indices: (N, I) int32 and skin_weights: (N, I) float64, rows summing to 1: the skin
            weights the layer was extracted with (from the aligned body model, Sec. 7), or None
            for a layer that came without (a virtual subject's exact garment).
    """

    type: str
    vertices: np.ndarray
    faces: np.ndarray
    thickness: float
    free: np.ndarray | None
    color: np.ndarray = dataclasses.field(default_factory=lambda: np.array(_GREY))
    cloth: dict = dataclasses.field(default_factory=dict)
    vertex_colors: np.ndarray | None = None
    skin_indices: np.ndarray | None = None
    skin_weights: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int32)
        self.free = np.zeros(len(self.vertices), bool) if self.free is None else np.asarray(self.free, dtype=bool)
        self.color = np.asarray(self.color, dtype=np.float64)
        v, f, what = self.vertices, self.faces, f"layer {self.type!r}"
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
            raise ValueError(f"{what}: vertices must be (N >= 3, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"{what}: faces must be (M > 0, 3), got {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"{what}: faces index vertices outside 0..{len(v) - 1}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{what}: vertices contain NaN or inf")
        if self.free.shape != (len(v),):
            raise ValueError(f"{what}: free must be ({len(v)},) bool, got {self.free.shape}")
        if not (np.isfinite(self.thickness) and 0 <= self.thickness < 0.05):
            raise ValueError(f"{what}: thickness must be in [0, 0.05) m, got {self.thickness}")
        if self.vertex_colors is not None:
            self.vertex_colors = np.asarray(self.vertex_colors, dtype=np.uint8)
            if self.vertex_colors.shape != (len(v), 3):
                raise ValueError(f"{what}: vertex_colors must be ({len(v)}, 3), got {self.vertex_colors.shape}")
        if (self.skin_indices is None) != (self.skin_weights is None):
            raise ValueError(f"{what}: give skin_indices and skin_weights together, or neither")
        if self.skin_indices is not None:
            self.skin_indices = np.asarray(self.skin_indices, dtype=np.int32)
            self.skin_weights = np.asarray(self.skin_weights, dtype=np.float64)
            shape = self.skin_indices.shape
            if len(shape) != 2 or shape[0] != len(v) or self.skin_weights.shape != shape:
                raise ValueError(
                    f"{what}: skin_indices and skin_weights must both be ({len(v)}, I), "
                    f"got {shape} and {self.skin_weights.shape}"
                )

    @property
    def skinned(self) -> bool:
        return self.skin_indices is not None


@dataclasses.dataclass
class Character:
    """A rigged body and its garment layers, innermost first (see the module docstring)."""

    body: RiggedBody
    layers: list[Layer]
    name: str = "character"

    def to_model_frame(self) -> np.ndarray:
        """(4, 4) T_0^-1: the rest placement's (scan) frame to the body model's frame."""
        return np.linalg.inv(np.asarray(self.body.global_transform, dtype=np.float64))


# ---- writer -------------------------------------------------------------------------------------
def _layer_rgb(layer: Layer) -> np.ndarray:
    """(N, 3) uint8: the layer's vertex colours, or its colour everywhere."""
    if layer.vertex_colors is not None:
        return layer.vertex_colors
    return np.tile(np.round(np.clip(layer.color, 0, 1) * 255).astype(np.uint8), (len(layer.vertices), 1))


def _write_layer(layer: Layer, index: int, folder: Path) -> dict:
    """layer_I.npz and layer_I_TYPE.ply of one layer; returns its character.json entry."""
    import trimesh

    arrays = {"vertices": layer.vertices, "faces": layer.faces, "free": layer.free}
    if layer.vertex_colors is not None:
        arrays["vertex_colors"] = layer.vertex_colors
    if layer.skinned:
        arrays |= {"skin_indices": layer.skin_indices, "skin_weights": layer.skin_weights}
    np.savez_compressed(folder / f"layer_{index}.npz", **arrays)
    mesh = f"layer_{index}_{layer.type}.ply"
    trimesh.Trimesh(layer.vertices, layer.faces, vertex_colors=_layer_rgb(layer), process=False).export(folder / mesh)
    return {
        "index": index,
        "type": layer.type,
        "thickness_m": float(layer.thickness),
        "arrays": f"layer_{index}.npz",
        "mesh": mesh,
        "vertices": int(len(layer.vertices)),
        "free_vertices": int(layer.free.sum()),
        "skinned": layer.skinned,
        "color": [float(c) for c in layer.color],
        "cloth": dict(layer.cloth),
    }


def save_character(
    character: Character,
    out_dir: str | Path,
    notes: dict | None = None,
    extra_files: Callable[[Path], None] | None = None,
) -> dict:
    """Write ``character`` as a CHARACTER_DIR (format above), atomically: a temporary folder
    renamed into place.  An existing folder is replaced only if it is a character folder.

    Args:
        notes: a producer's notes, merged into character.json (keys other than the format's).
        extra_files: ``extra_files(folder)`` writes more files into the folder before it is
            renamed into place (the dress stage's preview).
    Returns:
        The character.json written.
    """
    import trimesh

    notes = dict(notes or {})
    clash = sorted(set(notes) & set(_FORMAT_KEYS))
    if clash:
        raise ValueError(f"notes may not set the format's own keys: {', '.join(clash)}")
    b = character.body
    with staged_folder(Path(out_dir), MANIFEST, "character") as tmp:
        b.save(tmp / "body.npz")
        trimesh.Trimesh(b.vertices, b.faces, vertex_colors=b.colors, process=False).export(tmp / "body.ply")
        entries = [_write_layer(layer, i, tmp) for i, layer in enumerate(character.layers, start=1)]
        doc = {"kind": FORMAT_KIND, "version": FORMAT_VERSION, "name": character.name, "units": "metres",
               "axes": "+Y up, +Z front", "body": "body.npz", "layers": entries, **notes}  # fmt: skip
        if extra_files is not None:
            extra_files(tmp)
        (tmp / MANIFEST).write_text(json.dumps(doc, indent=1) + "\n")
    return doc


# ---- reader -------------------------------------------------------------------------------------
def _inside(root: Path, rel: str) -> Path:
    p = (root / rel).resolve()
    if root.resolve() not in p.parents:
        raise ValueError(f"{root / MANIFEST}: path {rel!r} leaves the character folder")
    return p


def read_manifest(path: str | Path) -> dict:
    """character.json of a CHARACTER_DIR (or the file itself), its kind and version checked.

    Raises:
        FileNotFoundError: not a character folder.
        ValueError: not JSON, another kind, another version.
    """
    path = Path(path)
    meta_path = path if path.name == MANIFEST else path / MANIFEST
    if not meta_path.is_file():
        raise FileNotFoundError(f"{path} is not a character folder (no {MANIFEST})")
    meta, kind = read_document(meta_path)
    if kind != FORMAT_KIND:
        raise ValueError(f"{meta_path}: kind is {kind!r}, expected {FORMAT_KIND!r}")
    if meta.get("version") != FORMAT_VERSION:
        hint = " (an older Layerscan wrote it: make it again with `station dress` or `station character`)"
        raise ValueError(
            f"{meta_path}: version {meta.get('version')!r} is not supported (this reader knows {FORMAT_VERSION})"
            + (hint if isinstance(meta.get("version"), int) and meta["version"] < FORMAT_VERSION else "")
        )
    return meta


def _read_layer(root: Path, entry: dict, k: int) -> Layer:
    where = f"{root / MANIFEST}: layer {k}"
    for key in ("type", "thickness_m", "arrays"):
        if key not in entry:
            raise ValueError(f"{where} has no {key!r}")
    with np.load(_inside(root, entry["arrays"])) as z:
        missing = [key for key in ("vertices", "faces", "free") if key not in z.files]
        if missing:
            raise ValueError(f"{where}: {entry['arrays']} has no {', '.join(missing)}")
        opt = {key: z[key] if key in z.files else None for key in ("vertex_colors", "skin_indices", "skin_weights")}
        vertices, faces, free = z["vertices"], z["faces"], z["free"]
    try:
        return Layer(type=str(entry["type"]), vertices=vertices, faces=faces, thickness=float(entry["thickness_m"]),
                     free=free, color=np.asarray(entry.get("color", _GREY)), cloth=dict(entry.get("cloth", {})), **opt)  # fmt: skip
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def load_character(path: str | Path) -> Character:
    """Read a CHARACTER_DIR (format above).

    Raises:
        FileNotFoundError: not a character folder.
        ValueError: a malformed manifest, a path outside the folder, inconsistent arrays.
    """
    path = Path(path)
    root = path.parent if path.name == MANIFEST else path
    meta = read_manifest(root)
    body = RiggedBody.load(_inside(root, meta.get("body", "body.npz")))
    layers = [_read_layer(root, e, k) for k, e in enumerate(meta.get("layers", []), start=1)]
    for layer in layers:
        if layer.skinned and int(layer.skin_indices.max(initial=0)) >= len(body.joint_names):
            raise ValueError(f"{root / MANIFEST}: layer {layer.type!r} is skinned to joints the body does not have")
    return Character(body=body, layers=layers, name=str(meta.get("name", root.name)))
