"""Fit and rig a naked scan from a file, and write the body folder.

``BODY_DIR`` (written to a temporary folder beside it and renamed into place when complete)::

    BODY_DIR/rigged.glb     the scan, skinned to the fitted skeleton (glTF 2.0 binary)
    BODY_DIR/rigged.npz     the RiggedBody (pipeline.body.rig), for posing and the garment stages
    BODY_DIR/fitted.ply     the fitted model surface M(beta*, theta*) in the scan frame
    BODY_DIR/fit.json       coefficients, joint angles, joint positions, residuals, measurements,
                            timings, what was converted on the way in

A scan given as a point cloud (no faces) is rigged through the fitted model surface instead: the
rigged mesh is then the fitted body, which ``fit.json`` says.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

from pipeline.body.fit import FitError, FitSettings, fit_body, prepare_scan
from pipeline.body.gltf import write_skinned_glb
from pipeline.body.model import BodyModel
from pipeline.body.rig import RiggedBody, rig_scan
from pipeline.folders import file_sha256, staged_folder

BODY_KIND = "layerscan.body"


def read_scan_file(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """Points (N, 3), faces (F, 3) or None, normals (N, 3) or None, colours (N, 3) uint8 or None from a mesh or point-cloud file.

    Raises:
        FitError: missing, empty or unreadable file (the message names it).
    """
    path = Path(path)
    if not path.exists():
        raise FitError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise FitError(f"{path} is empty: give a PLY/OBJ/STL mesh or point cloud of the naked subject")
    try:
        geom = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many types for bad files
        raise FitError(f"{path} could not be read as a mesh or point cloud: {e}") from None
    if isinstance(geom, trimesh.Scene):
        geoms = list(geom.dump()) if hasattr(geom, "dump") else list(geom.geometry.values())
        if not geoms:
            raise FitError(f"{path} holds no geometry")
        geom = trimesh.util.concatenate(geoms) if len(geoms) > 1 else geoms[0]
    colors = None
    if isinstance(geom, trimesh.Trimesh):
        if len(geom.faces) == 0:
            pts = np.asarray(geom.vertices)
            return pts, None, None, None
        vc = getattr(geom.visual, "vertex_colors", None)
        if vc is not None and len(vc) == len(geom.vertices):
            colors = np.asarray(vc)[:, :3].astype(np.uint8)
        return np.asarray(geom.vertices, dtype=np.float64), np.asarray(geom.faces), None, colors
    if isinstance(geom, trimesh.PointCloud):
        c = getattr(geom, "colors", None)
        if c is not None and len(c) == len(geom.vertices):
            colors = np.asarray(c)[:, :3].astype(np.uint8)
        return np.asarray(geom.vertices, dtype=np.float64), None, None, colors
    raise FitError(f"{path}: unsupported geometry {type(geom).__name__}")


def fit_scan_file(
    scan_path: str | Path,
    out_dir: str | Path,
    settings: FitSettings = FitSettings(),
    model: BodyModel | None = None,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Fit, rig, measure and export one naked scan; returns the ``fit.json`` document.

    Raises:
        FitError: unreadable input, wrong units/axes that cannot be converted, or not a person.
    """
    scan_path, out_dir = Path(scan_path), Path(out_dir)
    model = model or BodyModel.load()
    points, faces, _, colors = read_scan_file(scan_path)
    points, to_metres, warnings = prepare_scan(points)
    normals = None
    if faces is not None:
        mesh = trimesh.Trimesh(points, faces, process=False)
        normals = np.asarray(mesh.vertex_normals)
    fit = fit_body(points, normals, model, settings, progress=progress)
    t0 = time.perf_counter()
    if faces is not None:
        rigged = rig_scan(points, faces, fit, model, colors)
        rig_source = "scan"
    else:
        rigged = rig_scan(fit.vertices, model.faces, fit, model)
        rig_source = "fitted model (the input is a point cloud)"
        warnings.append("the scan has no faces: the rigged mesh is the fitted model surface")
    rig_seconds = time.perf_counter() - t0
    from pipeline.body.measure import measure

    rest_joints = model.joints(fit.betas)
    measurements = measure(model.shape(fit.betas), rest_joints, model).to_dict()

    doc = {
        "kind": BODY_KIND,
        "version": 1,
        "input": {"path": str(scan_path), "sha256": file_sha256(scan_path), "points": int(len(points)),
                  "faces": 0 if faces is None else int(len(faces)), "to_metres_y_up": to_metres.round(6).tolist()},  # fmt: skip
        "units": "metres, the scan's frame after conversion (+Y up)",
        "model": model.provenance.get("source", "layerscan body model"),
        "betas": np.round(fit.betas, 6).tolist(),
        "pose_axis_angle": {n: np.round(fit.pose[j], 6).tolist() for j, n in enumerate(model.joint_names)},
        "global_transform": np.round(fit.global_transform, 6).tolist(),
        "joints": {n: np.round(fit.joints[j], 6).tolist() for j, n in enumerate(model.joint_names)},
        "residuals": fit.residuals,
        "stages": fit.stages,
        "measurements": measurements,
        "rigged_from": rig_source,
        "ambiguous_weight_share": round(float(rigged.ambiguous.mean()), 4),
        "fit_seconds": round(fit.seconds, 3),
        "rig_seconds": round(rig_seconds, 3),
        "warnings": warnings + fit.warnings,
    }
    write_body_dir(out_dir, rigged, fit.vertices, model.faces, doc)
    return doc


def write_body_dir(out_dir: Path, rigged: RiggedBody, fitted_vertices: np.ndarray, fitted_faces: np.ndarray, doc: dict) -> None:
    """Write BODY_DIR atomically (see the module docstring)."""
    out_dir = Path(out_dir)
    with staged_folder(out_dir, "fit.json", "body") as tmp:
        rigged.save(tmp / "rigged.npz")
        write_skinned_glb(
            tmp / "rigged.glb", vertices=rigged.vertices, faces=rigged.faces, joint_names=rigged.joint_names,
            parents=rigged.parents, joint_positions=rigged.joint_positions, joint_rotations=rigged.joint_rotations,
            skin_indices=rigged.skin_indices, skin_weights=rigged.skin_weights, vertex_colors=rigged.colors, name="rigged_scan",
        )  # fmt: skip
        trimesh.Trimesh(fitted_vertices, fitted_faces, process=False).export(tmp / "fitted.ply")
        (tmp / "fit.json").write_text(json.dumps(doc, indent=1) + "\n")


def load_body_dir(body_dir: str | Path) -> tuple[RiggedBody, dict]:
    """The RiggedBody and fit.json of a body folder."""
    body_dir = Path(body_dir)
    doc_path = body_dir / "fit.json"
    if not doc_path.exists():
        raise FileNotFoundError(f"{body_dir} is not a body folder (no fit.json); make one with `station fit SCAN.ply --out {body_dir}`")
    doc = json.loads(doc_path.read_text())
    if doc.get("kind") != BODY_KIND:
        raise ValueError(f"{doc_path} is not a Layerscan body (kind {doc.get('kind')!r})")
    return RiggedBody.load(body_dir / "rigged.npz"), doc
