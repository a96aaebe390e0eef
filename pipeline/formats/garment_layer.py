"""A garment layer: one garment cut from its scan, skinned, and its folder on disk (LAYER_DIR), what
``station extract`` and the service's ``extract`` job write (``station.garments``), a painted
correction rewrites as a new version, and the dress stage reads.

``LAYER_DIR`` (written by :func:`save_layer_dir` to a hidden temporary folder beside it and renamed
into place when complete; read by :func:`load_layer_dir`)::

    LAYER_DIR/layer.json     kind, version, index, type, confidence and the other types' scores,
                             warnings, the aligned body pose (axis-angle per joint, placement),
                             figures of each stage, inputs (scan SHA-256, body, layers under it)
    LAYER_DIR/garment.ply    the garment as cut from the scan, in the scan's frame, scan colours
    LAYER_DIR/labels.npy     (N,) int8 per scan vertex: 1 = this garment, 0 = not
    LAYER_DIR/layer.npz      the GarmentLayer (rest placement, skin weights, free part)
    LAYER_DIR/scan.npz       scan k skinned at its placement: the surface the next layer aligns
    LAYER_DIR/preview.png    front, side, back of the scan with the garment highlighted
    LAYER_DIR/NAME.npy       a producer's extra arrays (a correction's ``painted.npy``)

layer.json is the producer's document; this module checks its ``kind`` (LAYER_KIND) and owns the
file names.  ``version`` is the layer's own version (1 = automatic, each painted correction adds
one), not the format's.

Units: metres.  Axes: +Y up, +Z front.  ``layer.npz`` (:class:`pipeline.garments.skinned.GarmentLayer`)
holds the garment re-posed to the character's rest placement (theta_0, T_0: the naked scan's
frame) and, as cut, in its own scan k's frame (``scanned_vertices``); its ``pose`` theta_k (J, 3)
and ``transform`` T_k (4, 4) are the body's placement in scan k, T_k mapping body-model
coordinates into scan k's frame.  ``scan.npz`` (:class:`pipeline.garments.skinned.SkinnedSurface`)
is scan k in its own frame, captured at that same placement.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.folders import read_document, staged_folder
from pipeline.garments.skinned import GarmentLayer, SkinnedSurface

LAYER_KIND = "layerscan.garment_layer"
MANIFEST = "layer.json"


def save_garment_layer(layer: GarmentLayer, path: str | Path) -> None:
    """layer.npz: one npz with every attribute of ``layer`` (strings and scalars as 0-d arrays)."""
    np.savez_compressed(path, **{f.name: np.asarray(getattr(layer, f.name)) for f in dataclasses.fields(layer)})


def load_garment_layer(path: str | Path) -> GarmentLayer:
    """The GarmentLayer in a layer.npz; ValueError naming the file when a field is missing."""
    with np.load(path) as z:
        missing = [f.name for f in dataclasses.fields(GarmentLayer) if f.name not in z.files]
        if missing:
            raise ValueError(f"{path} is not a GarmentLayer (missing {', '.join(missing)})")
        kw = {f.name: z[f.name] for f in dataclasses.fields(GarmentLayer)}
    kw["index"], kw["version"] = int(kw["index"]), int(kw["version"])
    kw["type"] = str(kw["type"])
    kw["thickness"], kw["confidence"] = float(kw["thickness"]), float(kw["confidence"])
    return GarmentLayer(**kw)


def save_layer_dir(
    out_dir: str | Path,
    layer: GarmentLayer,
    scan: SkinnedSurface,
    labels: np.ndarray,
    doc: dict,
    extra: dict[str, np.ndarray] | None = None,
    extra_files: Callable[[Path], None] | None = None,
) -> None:
    """Write LAYER_DIR atomically; an existing ``out_dir`` is replaced only when it is empty or a
    garment layer.

    Args:
        labels: (N,) per scan vertex, 1 = this garment.  doc: layer.json (kind LAYER_KIND).
        extra: arrays saved as NAME.npy beside the rest.
        extra_files: ``extra_files(folder)`` writes more files before the rename (the preview).
    """
    import trimesh

    if doc.get("kind") != LAYER_KIND:
        raise ValueError(f"a garment layer's {MANIFEST} must be of kind {LAYER_KIND}")
    with staged_folder(Path(out_dir), MANIFEST, LAYER_KIND, kind=LAYER_KIND) as tmp:
        save_garment_layer(layer, tmp / "layer.npz")
        np.savez_compressed(tmp / "scan.npz", **scan.arrays())
        trimesh.Trimesh(layer.scanned_vertices, layer.faces, vertex_colors=layer.colors, process=False).export(
            tmp / "garment.ply"
        )
        np.save(tmp / "labels.npy", np.asarray(labels).astype(np.int8))
        for name, arr in (extra or {}).items():
            np.save(tmp / f"{name}.npy", arr)
        if extra_files is not None:
            extra_files(tmp)
        (tmp / MANIFEST).write_text(json.dumps(doc, indent=1) + "\n")


def load_layer_dir(layer_dir: str | Path) -> tuple[GarmentLayer, SkinnedSurface, dict]:
    """The GarmentLayer, its skinned scan and layer.json of a layer folder.

    Raises:
        FileNotFoundError: not a layer folder.  ValueError: not JSON, or another kind.
    """
    layer_dir = Path(layer_dir)
    doc_path = layer_dir / MANIFEST
    if not doc_path.exists():
        raise FileNotFoundError(
            f"{layer_dir} is not a garment layer folder (no {MANIFEST}); make one with `station extract`"
        )
    doc, kind = read_document(doc_path)
    if kind != LAYER_KIND:
        raise ValueError(f"{doc_path} is not a Layerscan garment layer (kind {kind!r})")
    with np.load(layer_dir / "scan.npz") as z:
        scan = SkinnedSurface.from_arrays(z)
    return load_garment_layer(layer_dir / "layer.npz"), scan, doc
