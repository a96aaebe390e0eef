"""Fit and rig a naked scan from a file, and write the body folder.

The body folder, BODY_DIR, and its fit.json (kind, frames, the refused fit's attempt) are
:mod:`pipeline.formats.body`.

A scan given as a point cloud (no faces) is rigged through the fitted model surface instead: the
rigged mesh is then the fitted body, which ``fit.json`` says.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import trimesh

from pipeline.body.detail import displace_to_scan
from pipeline.body.fit import FitError, FitRefused, FitResult, FitSettings, estimate_normals, fit_body, prepare_scan
from pipeline.body.model import BodyModel
from pipeline.body.rig import rig_scan
from pipeline.folders import file_sha256
from pipeline.formats.body import ATTEMPT_KIND, BODY_KIND, write_attempt_files, write_body_dir
from pipeline.progress import Progress, part, silent


class FitAttemptError(FitError):
    """The fit refused the scan and left its best attempt in ``attempt_dir`` (the message says so)."""

    def __init__(self, message: str, attempt_dir: Path, reason: str):
        super().__init__(message)
        self.attempt_dir = attempt_dir
        self.reason = reason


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


# fit_scan_file's progress: the fit's share of its time, and where each step after it starts in
# the rest (0..1), as measured here on a fused FAST scan (8,000 vertices): the fit 8.5 s, then
# displacement 0.28, rig 0.27, measurements 0.36 and files 0.19 s.  (The rig and the
# displacement grow with the scan's vertices: a booth scan of 60,000 gives them more.)
FIT_SHARE = 0.88
AFTER_FIT_SHARES = {"rig": 0.25, "measure": 0.5, "write": 0.83}


def fit_scan_file(
    scan_path: str | Path,
    out_dir: str | Path,
    settings: FitSettings = FitSettings(),
    model: BodyModel | None = None,
    progress: Progress | None = None,
) -> dict:
    """Fit, rig, measure and export one naked scan; returns the ``fit.json`` document.

    ``progress(fraction, message)`` (pipeline.progress): the fit's iterations take 0..FIT_SHARE,
    the displacement, the rig, the measurements and the files the rest.

    Raises:
        FitError: unreadable input, or wrong units/axes that cannot be converted (nothing written).
        FitAttemptError: the fit refused the scan; its best attempt is in ``out_dir``.
    """
    scan_path, out_dir = Path(scan_path), Path(out_dir)
    model = model or BodyModel.load()
    points, faces, _, colors = read_scan_file(scan_path)
    points, to_metres, warnings = prepare_scan(points)
    if faces is not None:
        normals = np.asarray(trimesh.Trimesh(points, faces, process=False).vertex_normals)
    else:  # once, for the fit and the displacement toward the scan
        if len(points) > settings.max_points:  # as fit_body would: the normals of a million points cost seconds
            points = points[
                np.random.default_rng(settings.seed).choice(len(points), settings.max_points, replace=False)
            ]
            warnings.append(f"the point cloud is fitted to a random {settings.max_points} of its points")
        normals = estimate_normals(points)
        warnings.append("the scan has no normals: estimated from the points")
    frames = _frames(to_metres, warnings)
    inputs = {
        "path": str(scan_path),
        "sha256": file_sha256(scan_path),
        "points": int(len(points)),
        "faces": 0 if faces is None else int(len(faces)),
    }
    report = progress or silent
    try:
        fit = fit_body(points, normals, model, settings, progress=part(report, 0.0, FIT_SHARE))
    except FitRefused as e:
        write_attempt_dir(
            out_dir, e.attempt, model, {"input": inputs, "frames": frames, "warnings": warnings}, e.reason
        )
        raise FitAttemptError(
            f"{e} The best attempt is in {out_dir}: fitted.ply (the fitted body in the scan's frame, coloured by its distance "
            "to the scan) and fit.json (the reason, the residuals, the distance per vertex).",
            out_dir,
            e.reason,
        ) from None
    t0 = time.perf_counter()
    after = part(report, FIT_SHARE, 1.0)
    after(0.0, "displacing the fitted body toward the scan")
    detail = displace_to_scan(model, fit, points, normals)
    after(AFTER_FIT_SHARES["rig"], f"rigging the scan ({len(points):,} vertices): skin weights from the fitted body")
    if faces is not None:
        rigged = rig_scan(points, faces, fit, model, colors)
        rig_source = "scan"
    else:
        rigged = rig_scan(detail.vertices, model.faces, fit, model)
        rig_source = "fitted model displaced toward the scan (the input is a point cloud)"
        warnings.append(
            "the scan has no faces: the rigged mesh is the fitted model surface displaced toward the scan (detailed.ply)"
        )
    rig_seconds = time.perf_counter() - t0
    after(AFTER_FIT_SHARES["measure"], "measuring the body")
    from pipeline.body.measure import measure

    rest_joints = model.joints(fit.betas)
    measurements = measure(model.shape(fit.betas), rest_joints, model).to_dict()

    doc = {
        "kind": BODY_KIND,
        "version": 1,
        "input": inputs | {"to_metres_y_up": to_metres.round(6).tolist()},
        "units": "metres, the scan's frame after conversion (+Y up); fitted.ply is in the input's own frame and units",
        "frames": frames,
        "model": model.provenance.get("source", "layerscan body model"),
        "betas": np.round(fit.betas, 6).tolist(),
        "pose_axis_angle": {n: np.round(fit.pose[j], 6).tolist() for j, n in enumerate(model.joint_names)},
        "global_transform": np.round(fit.global_transform, 6).tolist(),
        "joints": {n: np.round(fit.joints[j], 6).tolist() for j, n in enumerate(model.joint_names)},
        "residuals": fit.residuals,
        "stages": fit.stages,
        "measurements": measurements,
        "detail": {
            "file": "detailed.ply",
            "mean_abs_displacement_mm": round(float(np.abs(detail.displacement).mean() * 1000), 3),
            "max_abs_displacement_mm": round(float(np.abs(detail.displacement).max() * 1000), 3),
            "matched_share": round(float(detail.matched.mean()), 4),
        },  # fmt: skip
        "rigged_from": rig_source,
        "ambiguous_weight_share": round(float(rigged.ambiguous.mean()), 4),
        "fit_seconds": round(fit.seconds, 3),
        "rig_seconds": round(rig_seconds, 3),
        "warnings": warnings + fit.warnings,
    }
    after(AFTER_FIT_SHARES["write"], "writing the rigged body (glTF, npz, fitted and detailed PLY)")
    write_body_dir(
        out_dir,
        rigged,
        _to_input(fit.vertices, to_metres),
        model.faces,
        doc,
        fit.vertex_residuals,
        _to_input(detail.vertices, to_metres),
    )
    after(1.0, "body written")
    return doc


def _frames(fit_from_input: np.ndarray, warnings: list[str]) -> dict:
    """The ``frames`` record of fit.json: the conversion applied to the input and its inverse."""
    return {
        "fit_frame": "metres, +Y up: the input after conversion (the fit, rigged.glb, rigged.npz, joints, global_transform)",
        "fitted_ply": "the input's own frame and units",
        "fit_from_input": np.round(fit_from_input, 9).tolist(),
        "input_from_fit": np.round(np.linalg.inv(fit_from_input), 9).tolist(),
        "conversions": [w for w in warnings if "converted" in w or "turned" in w]
        or ["none: the input is in metres, +Y up"],
    }


def _to_input(vertices: np.ndarray, fit_from_input: np.ndarray) -> np.ndarray:
    """(V, 3) fit-frame vertices mapped back into the input's frame and units."""
    T = np.linalg.inv(fit_from_input)
    return vertices @ T[:3, :3].T + T[:3, 3]


def write_attempt_dir(out_dir: Path, attempt: FitResult, model: BodyModel, meta: dict, reason: str) -> dict:
    """Write a refused fit's best attempt to ``out_dir`` atomically: ``fitted.ply`` (input frame) and
    ``fit.json`` (kind ``layerscan.fit-attempt``).  ``meta`` holds ``input``, ``frames`` (from
    :func:`_frames`) and ``warnings``.  Returns the document."""
    fit_from_input = np.asarray(meta["frames"]["fit_from_input"], np.float64)
    doc = {
        "kind": ATTEMPT_KIND,
        "version": 1,
        "status": "refused",
        "reason": reason,
        "input": meta["input"],
        "frames": meta["frames"],
        "model": model.provenance.get("source", "layerscan body model"),
        "betas": np.round(attempt.betas, 6).tolist(),
        "pose_axis_angle": {n: np.round(attempt.pose[j], 6).tolist() for j, n in enumerate(model.joint_names)},
        "global_transform": np.round(attempt.global_transform, 6).tolist(),
        "joints": {n: np.round(attempt.joints[j], 6).tolist() for j, n in enumerate(model.joint_names)},
        "residuals": attempt.residuals,
        "vertex_residual_mm": np.round(np.asarray(attempt.vertex_residuals, np.float64) * 1000.0, 1).tolist(),
        "stages": attempt.stages,
        "fit_seconds": round(attempt.seconds, 3),
        "warnings": meta["warnings"] + attempt.warnings,
    }
    fitted = _to_input(attempt.vertices, fit_from_input)
    write_attempt_files(out_dir, fitted, model.faces, attempt.vertex_residuals, doc)
    return doc
