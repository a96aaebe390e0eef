"""The turntable axis calibration document: what ``station calibrate`` and the booth's calibration
job write, what a Rotation records as its ``axis``, and what the readers take a camera pose from.

One JSON object::

    {"kind": "layerscan.axis_calibration",
     "created": "2026-01-01T00:00:00+00:00",   ISO 8601, UTC
     "direction": [x, y, z],                     unit turntable axis, up out of the platter
     "centre_m": [x, y, z],                      platter centre on its top surface, metres
     "residual_mm": 0.6,                         RMS of the circle equations over all view pairs
     "views": 23, "angles_deg": [...],           board views used, their platter angles (degrees
                                                 turned since the first view)
     "camera_to_turntable": 4x4,                 derived, not read back (below)
     ...}                                        provenance: "camera", "turntable_port"

Units: metres, millimetres for the residual, degrees for angles.  Axes: ``direction`` and
``centre_m`` are in the OpenCV camera frame (x right, y down, z forward).  ``camera_to_turntable``
is T_turntable_camera, the (4, 4) that maps camera coordinates into turntable coordinates (origin
at the platter centre, +Y up the axis, +Z towards the camera): the same matrix, in the same
direction, as a Rotation manifest's ``camera_to_turntable`` (:mod:`pipeline.formats.rotation`).
The reader recomputes it from ``direction`` and ``centre_m``
(:meth:`pipeline.calibration.AxisCalibration.camera_to_turntable`).
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.calibration import AxisCalibration
from pipeline.folders import write_json_atomic

CALIBRATION_KIND = "layerscan.axis_calibration"


def calibration_document(cal: AxisCalibration, created: str, extra: dict | None = None) -> dict:
    """The JSON document for ``cal``, made at ``created`` (ISO 8601), with provenance ``extra``."""
    return {"kind": CALIBRATION_KIND, "created": created, **cal.to_dict(), **(extra or {})}


def calibration_from_document(doc: object) -> AxisCalibration:
    """The calibration in a document; ``ValueError`` saying what is wrong with it."""
    if not isinstance(doc, dict) or doc.get("kind") != CALIBRATION_KIND:
        raise ValueError(f"not an axis calibration: expected kind = {CALIBRATION_KIND} (as `station calibrate` writes)")
    return AxisCalibration.from_dict(doc)


def write_calibration(doc: dict, path: str | Path) -> None:
    """Write a calibration document to ``path`` atomically (a reader sees the old file or the new)."""
    calibration_from_document(doc)  # never store one that cannot be read back
    write_json_atomic(path, doc)


def read_calibration(path: str | Path) -> tuple[AxisCalibration, dict]:
    """(calibration, document) from a file; ``ValueError`` naming the file and the problem."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as e:
        raise ValueError(f"{path}: cannot read the calibration ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    try:
        return calibration_from_document(doc), doc
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
