"""The fitted, rigged body: its folder on disk (BODY_DIR) and fit.json, what ``station fit`` and the
service's ``fit`` job write (``station.body.fit_scan_file``) and the garment stages read.

``BODY_DIR`` (written by :func:`write_body_dir` to a temporary folder beside it and renamed into place
when complete; read by :func:`load_body_dir`)::

    BODY_DIR/rigged.glb     the scan, skinned to the fitted skeleton (glTF 2.0 binary)
    BODY_DIR/rigged.npz     the RiggedBody (pipeline.body.rig), for posing and the garment stages
    BODY_DIR/fitted.ply     the fitted model surface M(beta*, theta*) in the INPUT's own frame and
                            units (to overlay on the scan in any tool), vertex colours from its
                            distance to the scan (green 0 mm .. red 50 mm and more)
    BODY_DIR/detailed.ply   the fitted surface displaced toward the scan vertex by vertex
                            (pipeline.body.detail), input frame and units
    BODY_DIR/fit.json       coefficients, joint angles, joint positions, residuals, measurements,
                            timings, what was converted on the way in (``frames``)

Frames: the fit, ``rigged.glb``, ``rigged.npz`` and the joints and ``global_transform`` of
``fit.json`` are in the fit frame (metres, +Y up: the input after the unit and up-axis conversion of
``pipeline.body.fit.prepare_scan``); ``fit.json["frames"]`` holds ``fit_from_input`` (4, 4) and its
inverse ``input_from_fit``, which maps the fit frame back to the input's (``fitted.ply`` is written
through it).

When the fit refuses (residuals too large for a person) the folder holds the best attempt instead:
``fitted.ply`` and ``fit.json`` of kind ``layerscan.fit-attempt`` with ``status`` "refused", the
``reason``, the residuals and ``vertex_residual_mm`` (one distance per fitted vertex), and
``station.body.FitAttemptError`` says where it is (:func:`write_attempt_files`).

Units: metres in the fit frame; ``fitted.ply`` and ``detailed.ply`` keep the input's units.
The directions: ``global_transform`` (4, 4) maps body-model coordinates into the fit frame;
``fit_from_input`` maps the input's coordinates into the fit frame, ``input_from_fit`` back.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from pipeline.body.gltf import write_skinned_glb
from pipeline.body.rig import RiggedBody
from pipeline.folders import staged_folder

BODY_KIND = "layerscan.body"
ATTEMPT_KIND = "layerscan.fit-attempt"
MANIFEST = "fit.json"


def _residual_colours(residuals_m: np.ndarray | None, n: int) -> np.ndarray:
    """(V, 4) uint8 vertex colours: green at 0 mm to red at 50 mm and more (grey without residuals)."""
    if residuals_m is None:
        return np.tile(np.array([200, 200, 200, 255], np.uint8), (n, 1))
    a = np.clip(np.asarray(residuals_m, np.float64) / 0.05, 0.0, 1.0)
    return np.stack([255 * a, 255 * (1 - a), 40 + 0 * a, 255 + 0 * a], axis=1).astype(np.uint8)


def _write_fitted_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, residuals_m: np.ndarray | None) -> None:
    mesh = trimesh.Trimesh(vertices, faces, vertex_colors=_residual_colours(residuals_m, len(vertices)), process=False)
    mesh.export(path)


def write_attempt_files(
    out_dir: Path, fitted_vertices: np.ndarray, faces: np.ndarray, vertex_residuals: np.ndarray | None, doc: dict
) -> None:
    """Write a refused fit's best attempt to ``out_dir`` atomically: ``fitted.ply`` (V, 3) vertices in
    the input's frame coloured by ``vertex_residuals`` (V,) metres, and ``doc`` as fit.json (kind
    ATTEMPT_KIND)."""
    if doc.get("kind") != ATTEMPT_KIND:
        raise ValueError(f"a fit attempt's fit.json must be of kind {ATTEMPT_KIND}")
    with staged_folder(Path(out_dir), MANIFEST, "body") as tmp:
        _write_fitted_ply(tmp / "fitted.ply", fitted_vertices, faces, vertex_residuals)
        (tmp / MANIFEST).write_text(json.dumps(doc, indent=1) + "\n")


def write_body_dir(out_dir: Path, rigged: RiggedBody, fitted_vertices: np.ndarray, fitted_faces: np.ndarray, doc: dict,
                   vertex_residuals: np.ndarray | None = None, detailed_vertices: np.ndarray | None = None) -> None:  # fmt: skip
    """Write BODY_DIR atomically (see the module docstring); ``fitted_vertices`` (V, 3) in the input's frame,
    ``vertex_residuals`` (V,) metres colour them; ``detailed_vertices`` (V, 3) input frame, ``detailed.ply``."""
    if doc.get("kind") != BODY_KIND:
        raise ValueError(f"a body's fit.json must be of kind {BODY_KIND}")
    with staged_folder(Path(out_dir), MANIFEST, "body") as tmp:
        rigged.save(tmp / "rigged.npz")
        write_skinned_glb(
            tmp / "rigged.glb", vertices=rigged.vertices, faces=rigged.faces, joint_names=rigged.joint_names,
            parents=rigged.parents, joint_positions=rigged.joint_positions, joint_rotations=rigged.joint_rotations,
            skin_indices=rigged.skin_indices, skin_weights=rigged.skin_weights, vertex_colors=rigged.colors, name="rigged_scan",
        )  # fmt: skip
        _write_fitted_ply(tmp / "fitted.ply", fitted_vertices, fitted_faces, vertex_residuals)
        if detailed_vertices is not None:
            trimesh.Trimesh(detailed_vertices, fitted_faces, process=False).export(tmp / "detailed.ply")
        (tmp / MANIFEST).write_text(json.dumps(doc, indent=1) + "\n")


def load_body_dir(body_dir: str | Path) -> tuple[RiggedBody, dict]:
    """The RiggedBody and fit.json of a body folder.

    Raises:
        FileNotFoundError: not a body folder.  ValueError: a refused fit's attempt, or another kind.
    """
    body_dir = Path(body_dir)
    doc_path = body_dir / MANIFEST
    if not doc_path.exists():
        raise FileNotFoundError(
            f"{body_dir} is not a body folder (no fit.json); make one with `station fit SCAN.ply --out {body_dir}`"
        )
    doc = json.loads(doc_path.read_text())
    if doc.get("kind") == ATTEMPT_KIND:
        raise ValueError(
            f"{body_dir} holds a refused fit's attempt, not a body: {doc.get('reason')} (see fitted.ply and fit.json there)"
        )
    if doc.get("kind") != BODY_KIND:
        raise ValueError(f"{doc_path} is not a Layerscan body (kind {doc.get('kind')!r})")
    return RiggedBody.load(body_dir / "rigged.npz"), doc
