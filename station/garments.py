"""Garment layers and the dressed character from files: ``station extract`` and ``station dress``.

``LAYER_DIR``: a garment layer (:mod:`pipeline.formats.garment_layer`, where its files are listed),
with ``preview.png`` (front, side, back of the scan with the garment highlighted).

``CHARACTER_DIR``: the dressed character (``pipeline.formats.character``, where its files are
listed), its character.json with the Eq. 7 figures per layer (moved, penetrations) and the inputs,
and ``preview.png`` (front, side, back of the dressed character).

A painted correction (``apply_correction_files``) writes a new LAYER_DIR with ``version`` one
higher and the painted labels beside it; the layer it corrects is left as it was.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from pipeline.folders import atomic_write, file_sha256
from pipeline.body.model import BodyModel
from pipeline.formats.character import save_character
from pipeline.formats.garment_layer import LAYER_KIND, load_layer_dir, save_layer_dir
from pipeline.garments.skinned import GarmentLayer, SkinnedSurface
from pipeline.garments.extract import Extraction, ExtractSettings, ScanMesh, body_surface, extract_garment, reextract
from pipeline.garments.layer import stack_layers
from pipeline.garments.remesh import PaintMesh, labels_from_paint, paint_mesh
from pipeline.garments.segment import Segmentation
from pipeline.formats.body import load_body_dir
from pipeline.progress import Progress, part, silent
from station.body import read_scan_file

_HIGHLIGHT = np.array([0.95, 0.35, 0.1])
_REST = np.array([0.78, 0.78, 0.78])


def read_scan_mesh(path: str | Path) -> ScanMesh:
    """A fused scan (PLY with faces and colours) as a :class:`ScanMesh`; normals from the faces.

    Raises:
        ValueError: the file is not a triangle mesh (the message names it).
    """
    points, faces, _, colors = read_scan_file(path)
    if faces is None or len(faces) == 0:
        raise ValueError(f"{path} is a point cloud: garment extraction needs the fused scan mesh (faces)")
    mesh = trimesh.Trimesh(points, faces, process=False)
    colors = np.full((len(points), 3), 180, np.uint8) if colors is None else colors
    return ScanMesh(
        np.asarray(points, dtype=np.float64), np.asarray(faces, dtype=np.int64), np.asarray(mesh.vertex_normals), colors
    )


def render_views(meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray]], path: Path, title: str = "") -> None:
    """Front, side and back of ``meshes`` (vertices, faces, rgb) side by side as a PNG."""
    from PIL import Image, ImageDraw

    from pipeline.synth.preview import render_meshes

    tiles = [render_meshes(meshes, v) for v in ("front", "side", "back")]
    img = Image.fromarray(np.concatenate(tiles, axis=1))
    if title:
        canvas = Image.new("RGB", (img.width, img.height + 18), (255, 255, 255))
        canvas.paste(img, (0, 18))
        ImageDraw.Draw(canvas).text((6, 3), title, fill=(20, 20, 20))
        img = canvas
    img.save(path)


def _under_layers(under: list[Path]) -> list[tuple[GarmentLayer, SkinnedSurface, dict]]:
    layers = [load_layer_dir(d) for d in under]
    layers.sort(key=lambda t: t[0].index)
    idx = [t[0].index for t in layers]
    if idx != list(range(1, len(layers) + 1)):
        raise ValueError(
            f"the layers under the new garment must be layers 1..{len(layers)}, one each; got layer indices {idx}"
        )
    return layers


def extract_garment_files(
    body_dir: str | Path,
    scan_path: str | Path,
    garment: str,
    under: list[str | Path],
    out_dir: str | Path,
    model: BodyModel | None = None,
    settings: ExtractSettings = ExtractSettings(),
    return_extraction: bool = False,
    progress=None,
) -> dict | tuple[dict, Extraction]:
    """Extract the garment of scan k into LAYER_DIR; returns layer.json (and the Extraction when asked).

    Args:
        body_dir: BODY_DIR of the naked scan (``station fit``).
        scan_path: scan k, the fused mesh (PLY).
        garment: its type.  under: LAYER_DIR of every layer below (1..k-1, any order).
        progress: ``progress(fraction 0..1, message)`` (pipeline.progress): the extraction's, then
            writing the folder (its last 4 %, as measured on a FAST t-shirt scan).
    Raises:
        pipeline.garments.align.AlignError: a scan of a different person.
        pipeline.garments.segment.NoNewGarment: nothing new was put on.
        ValueError, FileNotFoundError, FileExistsError: bad inputs or output folder.
    """
    body_dir, scan_path, out_dir = Path(body_dir), Path(scan_path), Path(out_dir)
    model = model or BodyModel.load()
    rigged, body_doc = load_body_dir(body_dir)
    lower = _under_layers([Path(u) for u in under])
    previous = lower[-1][1] if lower else body_surface(rigged)
    index = len(lower) + 1
    scan = read_scan_mesh(scan_path)
    report = progress or silent
    ex = extract_garment(model, rigged, previous, scan, garment, index, settings, progress=part(report, 0.0, 0.96))
    layer = ex.layer
    seg = ex.segmentation
    doc = {
        "kind": LAYER_KIND,
        "version": layer.version,
        "index": layer.index,
        "type": layer.type,
        "thickness_m": layer.thickness,
        "confidence": round(layer.confidence, 4),
        "type_scores": seg.type_scores,
        "warnings": ex.warnings,
        "inputs": {
            "scan": {"path": str(scan_path), "sha256": file_sha256(scan_path), "vertices": int(len(scan.vertices))},
            "body": {"path": str(body_dir), "scan_sha256": body_doc.get("input", {}).get("sha256")},
            "under": [
                {"path": str(u), "index": d["index"], "type": d["type"], "version": d["version"]}
                for u, (_, _, d) in zip(under, lower)
            ],
        },
        "pose_axis_angle": {n: np.round(layer.pose[j], 6).tolist() for j, n in enumerate(model.joint_names)},
        "global_transform": np.round(layer.transform, 6).tolist(),
        "alignment": ex.alignment.figures,
        "segmentation": seg.figures,
        "extraction": ex.figures,
        "garment_vertices": int(len(layer.vertices)),
        "free_vertices": int(layer.free.sum()),
        "files": {
            "garment": "garment.ply",
            "labels": "labels.npy",
            "layer": "layer.npz",
            "scan": "scan.npz",
            "preview": "preview.png",
        },
    }
    report(0.96, f"writing layer {layer.index} ({layer.type}): meshes, labels, preview")
    write_layer_dir(out_dir, ex.layer, ex.segmentation, ex.scan_surface, doc)
    report(1.0, f"layer {layer.index} written")
    return (doc, ex) if return_extraction else doc


def write_layer_dir(
    out_dir: Path,
    layer: GarmentLayer,
    seg: Segmentation,
    scan: SkinnedSurface,
    doc: dict,
    extra: dict[str, np.ndarray] | None = None,
) -> None:
    """Write LAYER_DIR (see the module docstring); ``extra`` arrays are saved as NAME.npy beside the rest."""

    def preview(tmp: Path) -> None:
        F = np.asarray(scan.faces)
        render_views(
            [(scan.vertices, F[~seg.face_labels], _REST), (layer.scanned_vertices, layer.faces, _HIGHLIGHT)],
            tmp / "preview.png",
            f"layer {layer.index}: {layer.type} (confidence {layer.confidence:.2f}, version {layer.version})",
        )

    save_layer_dir(out_dir, layer, scan, seg.labels, doc, extra=extra, extra_files=preview)


def paint_mesh_files(layer_dir: str | Path, out_path: str | Path, target_vertices: int = 8000) -> dict:
    """The quad paint mesh of a layer's scan with its labels, for the painting tool: ``out_path`` (.npz)
    and a PLY beside it (garment faces coloured).  The layer folder is not touched."""
    layer, scan, doc = load_layer_dir(layer_dir)
    labels = np.load(Path(layer_dir) / "labels.npy").astype(bool)
    paint = paint_mesh(scan.vertices, scan.faces, labels, target_vertices)
    out_path = Path(out_path)
    with atomic_write(out_path) as tmp:
        paint.save(tmp)
    colors = np.where(paint.labels[:, None] > 0, np.round(_HIGHLIGHT * 255), np.round(_REST * 255)).astype(np.uint8)
    trimesh.Trimesh(paint.vertices, paint.faces, vertex_colors=colors, process=False).export(
        out_path.with_suffix(".ply")
    )
    return {"vertices": int(len(paint.vertices)), "triangles": int(len(paint.faces)), "quads": int(len(paint.quads)),
            "garment_vertices": int(paint.labels.sum()), "layer": str(layer_dir), "layer_version": doc["version"]}  # fmt: skip


# Where each step of a correction starts in its 0..1 (its shares of the time here, on a FAST
# t-shirt layer: reading 0.12 s, labels 0.04, cut 0.41, writing 0.41).
CORRECTION_STEPS = {"labels": 0.12, "cut": 0.16, "write": 0.58}


def apply_correction_files(body_dir: str | Path, layer_dir: str | Path, paint_path: str | Path, painted: np.ndarray, out_dir: str | Path,
                           model: BodyModel | None = None, progress: Progress | None = None) -> dict:  # fmt: skip
    """Apply labels painted on the paint mesh and re-extract: a new LAYER_DIR, version + 1.

    Args:
        body_dir: the body folder.  layer_dir: the layer being corrected (left as it is).
        paint_path: the paint mesh (``paint_mesh_files``).  painted: (Q,) 0/1 per paint vertex.
        out_dir: the corrected layer's folder (must not be ``layer_dir``).
        progress: ``progress(fraction, message)`` as each step starts (:data:`CORRECTION_STEPS`).
    Returns:
        The new layer.json.
    """
    layer_dir, out_dir = Path(layer_dir), Path(out_dir)
    if out_dir.resolve() == layer_dir.resolve():
        raise FileExistsError(f"a correction is a new version: write it to a new folder, not over {layer_dir}")
    report = progress or silent
    report(0.0, "reading the body, the layer and its paint mesh")
    model = model or BodyModel.load()
    rigged, _ = load_body_dir(body_dir)
    old, scan, doc = load_layer_dir(layer_dir)
    paint = PaintMesh.load(paint_path)
    report(CORRECTION_STEPS["labels"], f"the painting onto the scan's {len(scan.vertices):,} vertices")
    labels = labels_from_paint(paint, painted, scan.vertices)
    report(CORRECTION_STEPS["cut"], f"cutting the {old.type} along the painted labels, skin weights and rest pose")
    layer, seg = reextract(model, rigged, scan, labels, old.type, old.index, old.version + 1)
    before = np.load(layer_dir / "labels.npy").astype(bool)
    new_doc = dict(doc)
    new_doc |= {
        "version": layer.version,
        "confidence": 1.0,
        "warnings": [],
        "corrected_from": {
            "path": str(layer_dir),
            "version": doc["version"],
            "layer_sha256": file_sha256(layer_dir / "layer.npz"),
        },
        "correction": {
            "painted_vertices": int(len(painted)),
            "scan_vertices_changed": int((labels != before).sum()),
            "garment_vertices_before": int(before.sum()),
            "garment_vertices_after": int(labels.sum()),
        },  # fmt: skip
        "segmentation": seg.figures,
        "garment_vertices": int(len(layer.vertices)),
        "free_vertices": int(layer.free.sum()),
    }
    new_doc["files"] = dict(doc["files"]) | {"painted": "painted.npy"}
    report(CORRECTION_STEPS["write"], f"writing version {layer.version} of layer {layer.index}")
    write_layer_dir(out_dir, layer, seg, scan, new_doc, extra={"painted": np.asarray(painted, dtype=np.int8)})
    report(1.0, f"version {layer.version} written")
    return new_doc


DRESS_STACK_SHARE = (
    0.4  # stacking's share of a dress job's time here (one t-shirt layer, 0.21 of 0.53 s; more layers, more of it)
)


def dress_files(
    body_dir: str | Path, layer_dirs: list[str | Path], out_dir: str | Path, progress: Progress | None = None
) -> dict:
    """Stack the layers on the rigged body (Eq. 7) into CHARACTER_DIR; returns character.json.

    ``progress(fraction, message)``: stacking the layers (:func:`stack_layers`' units) takes
    0..DRESS_STACK_SHARE, writing the meshes and the preview the rest.

    Raises:
        ValueError, FileNotFoundError: a folder that is not a body or layer, layers missing or repeated.
    """
    body_dir, out_dir = Path(body_dir), Path(out_dir)
    say = progress or silent
    say(0.0, f"reading the body and {len(layer_dirs)} layer(s)")
    rigged, _ = load_body_dir(body_dir)
    loaded = _under_layers([Path(d) for d in layer_dirs])
    character, report = stack_layers(rigged, [t[0] for t in loaded], progress=part(say, 0.0, DRESS_STACK_SHARE))
    say(DRESS_STACK_SHARE, "writing the dressed character: meshes and preview")
    notes = {
        "body_vertices": int(len(rigged.vertices)),
        "layering": report,
        "penetrating_vertices": int(sum(r["after"]["inside"] for r in report)),
        "inputs": {
            "body": str(body_dir),
            "layers": [
                {
                    "path": str(p),
                    "index": d["index"],
                    "type": d["type"],
                    "version": d["version"],
                    "confidence": round(g.confidence, 4),
                }
                for p, (g, _, d) in zip(layer_dirs, loaded)
            ],
        },  # fmt: skip
    }

    def preview(tmp: Path) -> None:
        meshes = [(rigged.vertices, rigged.faces, _REST)]
        meshes += [(g.vertices, g.faces, np.median(g.vertex_colors, axis=0) / 255.0) for g in character.layers]
        render_views(meshes, tmp / "preview.png", "dressed: " + " + ".join(g.type for g in character.layers))

    doc = save_character(character, out_dir, notes=notes, extra_files=preview)
    say(1.0, "dressed character written")
    return doc
