"""Turntable-axis calibration at the booth: the operator stands the ChArUco board on the platter,
the station turns it through a fan of angles, finds the board in a frame at each, and recovers the
axis (:mod:`pipeline.calibration`).  The result is stored as JSON with its date.
"""

from __future__ import annotations

import datetime
import time
from pathlib import Path

import numpy as np

from drivers.camera.base import Camera
from drivers.turntable import Turntable
from drivers.turntable.grbl import SETTING_ACCELERATION, SETTING_MAX_RATE
from drivers.turntable.motion import min_duration
from pipeline.calibration import (
    AxisCalibration,
    BoardSpec,
    axis_from_poses,
    detect_board,
    refine_axis,
    refine_with_depth,
)
from pipeline.formats.calibration import calibration_document, read_calibration, write_calibration
from pipeline.progress import Progress, silent


class CalibrationError(RuntimeError):
    """Calibration failed; the message says what to fix (board placement, lighting, turntable)."""


def _turn(turntable: Turntable, degrees: float, seconds: float) -> None:
    """Turn by ``degrees`` in ``seconds``, or as fast as the controller's ramps allow."""
    accel = turntable.settings.get(SETTING_ACCELERATION) or 30.0
    max_rate = (turntable.settings.get(SETTING_MAX_RATE) or 3600.0) / 60.0
    turntable.rotate(degrees, max(seconds, 1.2 * min_duration(abs(degrees), accel, max_rate)))


# The board's angles relative to where it stands, degrees: what `station calibrate` and the
# booth's calibration take (the web page shows them from GET /devices).
ANGLES_DEG: tuple[float, ...] = tuple(float(a) for a in range(-60, 61, 5))


def calibrate_axis(
    camera: Camera,
    turntable: Turntable,
    spec: BoardSpec = BoardSpec(),
    angles_deg: tuple[float, ...] = ANGLES_DEG,
    seconds_per_step: float = 1.5,
    progress: Progress | None = None,
) -> AxisCalibration:
    """Turn the board through ``angles_deg`` (relative to where it stands now), detect it at each,
    recover the axis, and turn the platter back.

    ``progress(fraction, message)`` (pipeline.progress) after each view: each angle is a step
    (a turn and a frame), and turning back and solving for the axis one more.

    Raises:
        CalibrationError: the board was found in fewer than 3 views, or the views disagree.
    """
    say = progress or silent
    steps = len(angles_deg) + 1
    poses, seen = [], []
    current = 0.0
    K = camera.intrinsics.matrix
    try:
        for i, target in enumerate(angles_deg):
            done = (i + 1) / steps
            if target != current:
                _turn(turntable, target - current, seconds_per_step)
                current = target
            try:
                frame = camera.read_after(time.monotonic())
            except TimeoutError as e:
                raise CalibrationError(f"the camera gave no fresh frame: {e}") from e
            pose = detect_board(frame.color, K, spec)
            if pose is None:
                say(done, f"{target:+6.1f} deg: board not found")
                continue
            pose = refine_with_depth(pose, frame.depth, K, spec)
            poses.append(pose)
            seen.append(target)
            say(done, f"{target:+6.1f} deg: {pose.corners} corners, reprojection {pose.rms_px:.2f} px")
    finally:
        if current != 0.0:
            _turn(turntable, -current, seconds_per_step)
    if len(poses) < 3:
        raise CalibrationError(
            f"the board was found at only {len(poses)} of {len(angles_deg)} angles; stand it upright near the platter centre "
            f"facing the camera, well lit, fully in view"
        )
    try:
        pairwise = axis_from_poses(poses, spec)
    except ValueError as e:
        raise CalibrationError(str(e)) from e
    # The board's own turns must agree with what the turntable was told before the two are fitted
    # together: a loose board, or a platter that slipped, would bend the joint fit.
    told = np.array(seen) - seen[0]
    if np.abs(np.abs(np.array(pairwise.angles_deg)) - np.abs(told)).max() > 2.0:
        raise CalibrationError(
            f"the board's turns ({np.round(pairwise.angles_deg, 1).tolist()}) disagree with the turntable's ({told.tolist()}); is the board loose?"
        )
    # The turntable stands at each target when the frame is taken (rotate() returns at Idle).
    cal = refine_axis(poses, seen, K, spec, pairwise)
    say(1.0, f"axis found from {len(poses)} views")
    return cal


def save_calibration(cal: AxisCalibration, path: str | Path, extra: dict | None = None) -> dict:
    """Write the calibration document (:func:`pipeline.formats.calibration.calibration_document`) atomically, dated now."""
    doc = calibration_document(cal, datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), extra)
    write_calibration(doc, path)
    return doc


def load_calibration(path: str | Path) -> tuple[AxisCalibration, dict]:
    """(calibration, document) from a file; ``ValueError`` naming the file and the problem."""
    return read_calibration(path)
