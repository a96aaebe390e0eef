"""Capture one rotation: turn the platter once while streaming RGBD frames, and write a Rotation.

A Rotation on disk (written to a temporary folder beside its destination and renamed into place
only when complete, so a crash or a failed rotation never leaves a half-written one)::

    ROTATION_DIR/manifest.json      intrinsics, camera pose, axis, per-frame time and angle, stats
                                    (the format: :mod:`pipeline.formats.rotation`)
    ROTATION_DIR/depth/000123.png   uint16 PNG, millimetres along the optical axis, 0 = no depth
    ROTATION_DIR/color/000123.jpg   RGB colour, aligned to the depth pixel for pixel

Per frame the manifest gives the camera's frame index, its host time stamp ``t`` (seconds since
the platter started, on the turntable's clock: host seconds times the time scale) and the platter
angle ``angle_deg`` interpolated at that instant from the controller's status reports (degrees
turned since the start, increasing).  A virtual camera also records ``truth_angle_deg``, where the
platter really was, for tests.

A capture fails (raises :class:`CaptureError`, writes nothing) when the turntable does not complete
its turn (stall, alarm, disconnect), and warns in the manifest about dropped frames and gaps in
angular coverage.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import scipy.ndimage

from drivers.camera.base import Camera, CameraError, RGBDFrame
from drivers.turntable import Turntable, TurntableError
from drivers.turntable.driver import RotationJob, RotationRecord
from drivers.turntable.grbl import SETTING_ACCELERATION
from drivers.turntable.motion import Trapezoid
from pipeline.formats.rotation import rotation_manifest, write_rotation_manifest


class CaptureError(RuntimeError):
    """The rotation could not be captured; nothing was written.  The message says why."""


@dataclasses.dataclass(frozen=True)
class CaptureSettings:
    """How one rotation is captured.

    Attributes:
        degrees: how far to turn, degrees (one revolution by default).
        seconds: how long the turn takes on the turntable's clock, seconds (ramps included).
        time_scale: the turntable's simulated seconds per host second (1 for real hardware).
        jpeg_quality: colour JPEG quality, 1-100.
        max_angle_gap_deg: a gap between consecutive frames' angles larger than this is reported.
        frame_timeout: host seconds to wait for a frame before the camera counts as lost.
    """

    degrees: float = 360.0
    seconds: float = 30.0
    time_scale: float = 1.0
    jpeg_quality: int = 92
    max_angle_gap_deg: float = 2.0
    frame_timeout: float = 5.0


ProgressCallback = Callable[[dict], None]


def _write_frame(tmp: Path, n: int, frame: RGBDFrame, quality: int) -> tuple[str, str]:
    depth_rel = f"depth/{n:06d}.png"
    color_rel = f"color/{n:06d}.jpg"
    if frame.depth.dtype != np.uint16 or frame.depth.ndim != 2:
        raise CaptureError(f"camera gave depth {frame.depth.dtype} {frame.depth.shape}; expected (H, W) uint16 mm")
    if not cv2.imwrite(str(tmp / depth_rel), frame.depth, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise CaptureError(f"could not write {depth_rel}")
    bgr = cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(tmp / color_rel), bgr, [cv2.IMWRITE_JPEG_QUALITY, quality]):
        raise CaptureError(f"could not write {color_rel}")
    return depth_rel, color_rel


def frame_angles(t: np.ndarray, t_samples: np.ndarray, a_samples: np.ndarray, profile: Trapezoid | None) -> np.ndarray:
    """Platter angle at each frame time from the controller's status reports.

    Status reports come a few times a second; between them the platter follows the commanded
    trapezoidal profile (ramp up at the controller's acceleration, cruise, ramp down), which a
    straight line between reports misses by up to a degree on the ramps.  So:
    the motion's start t_m is found from the reports (t_i - profile.time_at(a_i), median over the
    reports in motion), and the angle is the profile there plus the reports' residuals, linearly
    interpolated after a running median over five reports:  a(t) = P(t - t_m) + interp(t; t_i, r_i).  Exact when the platter
    follows its profile; no worse than linear interpolation when it does not.

    Args:
        t: (N,) frame times, seconds on the turntable clock since the start.
        t_samples, a_samples: (S,) report times (same clock) and angles (degrees turned).
        profile: the commanded profile (degrees, seconds), or None for plain interpolation.
    Returns:
        (N,) degrees.
    """
    if profile is None:
        return np.interp(t, t_samples, a_samples)
    moving = (a_samples > 1e-3) & (a_samples < profile.distance - 1e-3)
    if not moving.any():
        return np.interp(t, t_samples, a_samples)
    t_m = float(np.median([ts - profile.time_at(a) for ts, a in zip(t_samples[moving], a_samples[moving])]))
    model = np.vectorize(lambda x: profile.position(x - t_m))
    residual = a_samples - model(t_samples)
    # A report read late (a busy host) carries a late time stamp: one residual jumps.  A running
    # median over five reports keeps the profile's slow departures and drops such jumps.
    if len(residual) >= 5:
        residual = scipy.ndimage.median_filter(residual, size=5, mode="nearest")
    a = np.clip(model(t) + np.interp(t, t_samples, residual), 0.0, profile.distance)
    return np.maximum.accumulate(a)  # a one-way turn never goes back


LATE_REPLY_SECONDS = 0.015  # host s: a status reply read later than this after its '?' has an uncertain time


def _record_samples(record: RotationRecord) -> np.ndarray:
    """(S, 2) host time (s), MPos angle (deg) of a rotation's status reports, the start first (the
    platter was at rest at the start angle when the job began: that is a sample too).

    Reports whose reply was read late (more than :data:`LATE_REPLY_SECONDS`, or three times the
    usual latency, after the '?') are left out while at least half remain: their time stamp, the
    midpoint, can be off by half that delay, and a busy host delays several in a row, which the
    running median in :func:`frame_angles` cannot outvote (seen: 5 degrees off at time scale 10).
    """
    reports = [s for s in record.samples if s.t > record.t_start]
    latency = np.array([s.latency for s in reports], dtype=np.float64)
    known = np.isfinite(latency)
    if known.sum() >= 10:
        late = known & (latency > max(LATE_REPLY_SECONDS, 3.0 * float(np.median(latency[known]))))
        if (~late).sum() >= max(5, len(reports) // 2):
            reports = [s for s, drop in zip(reports, late) if not drop]
    return np.array(
        [(record.t_start, record.start_angle_deg)] + [(s.t, s.angle_deg) for s in reports], dtype=np.float64
    )


def turn_angles(
    record: RotationRecord,
    t_host: np.ndarray,
    time_scale: float,
    accel: float | None,
    samples: np.ndarray | None = None,
) -> np.ndarray:
    """Degrees turned since the start at host times ``t_host`` (s), from a rotation's status
    reports and its commanded profile (:func:`frame_angles`).  ``record`` may be a snapshot of a
    turn still running (:meth:`RotationJob.snapshot`): the angles of frames with a few reports after
    them are then the ones the finished turn will give, to within the reports' noise.

    ``samples``: the record's :func:`_record_samples`, when the caller has them already.

    Returns:
        (N,) degrees, increasing.
    """
    samples = _record_samples(record) if samples is None else samples
    direction = 1.0 if record.commanded_deg > 0 else -1.0
    return frame_angles(
        (np.asarray(t_host, dtype=np.float64) - record.t_start) * time_scale,
        (samples[:, 0] - record.t_start) * time_scale,
        direction * (samples[:, 1] - record.start_angle_deg),
        Trapezoid(abs(record.commanded_deg), cruise=record.feed_deg_per_min / 60.0, accel=accel) if accel else None,
    )


class LiveAngles:
    """Provisional angles of the frames of a turn in progress, for a consumer (live fusion) that
    works while the platter turns.  A frame's angle is given once ``settle`` status reports
    have come after it (the running median in :func:`frame_angles` spans five reports)."""

    def __init__(self, job: RotationJob, time_scale: float, accel: float | None, settle: int = 3):
        self._job, self._scale, self._accel, self._settle = job, time_scale, accel, settle
        self.t_start = job.snapshot().t_start  # host s: frames before it are not part of the rotation

    def at(self, t_host: np.ndarray) -> np.ndarray:
        """(N,) degrees at host times ``t_host``; NaN where the reports do not yet settle it."""
        over = self._job.done()  # read first: a report can only come before the turn is over
        record = self._job.snapshot()
        t_host = np.asarray(t_host, dtype=np.float64)
        out = np.full(t_host.shape, np.nan)
        samples = _record_samples(record)
        # Once the turn is over its reports are all in: every frame up to the last is settled.
        settle = 0 if over else self._settle
        if len(samples) < 2 + settle:
            return out
        known = (t_host >= samples[0, 0]) & (t_host <= samples[-1 - settle, 0])
        if known.any():
            out[known] = turn_angles(record, t_host[known], self._scale, self._accel, samples)
        return out


FrameCallback = Callable[[RGBDFrame, tuple[Path, Path], LiveAngles], None]


class _Turn:
    """The rotation job and a thread waiting for its end (the record, or the error that ended it)."""

    def __init__(self, turntable: Turntable, settings: CaptureSettings):
        self.angle_deg = 0.0  # degrees the platter has turned in this rotation (its status reports)
        self.record: RotationRecord | None = None
        self.error: TurntableError | None = None
        self.done = threading.Event()
        self._degrees = abs(settings.degrees)
        self.job = turntable.start_rotation(settings.degrees, settings.seconds, progress=self._on_turn)
        threading.Thread(target=self._watch, name="capture-turn", daemon=True).start()

    def _on_turn(self, angle_deg: float, fraction: float) -> None:
        # Degrees turned in this rotation (the controller's position counts on over every turn
        # since it was homed).
        self.angle_deg = fraction * self._degrees

    def _watch(self) -> None:
        try:
            self.record = self.job.wait()
        except TurntableError as e:
            self.error = e
        self.done.set()

    def over(self, frames: list) -> bool:
        """The turn failed, or it is complete and the frames exposed up to its end are read (a
        virtual camera may still be rendering them)."""
        if not self.done.is_set():
            return False
        if self.error is not None:
            return True
        return (
            self.record is not None
            and self.record.t_end is not None
            and bool(frames)
            and frames[-1][0].t_host >= self.record.t_end
        )

    def checked_record(self, degrees: float) -> RotationRecord:
        """The complete record; CaptureError saying how far it got otherwise."""
        if self.error is not None:
            failed = getattr(self.error, "rotation", None)
            where = (
                f" after {failed.end_angle_deg - failed.start_angle_deg:.1f} of {degrees:.0f} degrees"
                if failed and failed.end_angle_deg is not None
                else ""
            )
            raise CaptureError(f"the turntable did not complete the rotation{where}: {self.error}") from self.error
        if self.record is None or not self.record.complete:
            raise CaptureError("the turntable did not report the rotation complete")
        return self.record


class Coverage:
    """How much of the turn the frames read so far cover: the one measure of a capture's progress.

    A frame read covers the platter's turn up to the instant it was exposed; the angle there comes
    from the turntable's status reports (linear between them, the last one held after it).  While
    the camera keeps up this is the platter's own angle; when the frames arrive late (a busy host,
    a virtual camera rendering them) the platter may have stopped long before the last frame is
    read, and the capture is not done until then.  So the progress of a capture is
    ``covered_deg / degrees`` (never the platter's fraction), it only grows, and it reaches 1
    together with the angle, when the frame exposed at the end of the turn is read.
    """

    def __init__(self, job: RotationJob, degrees: float):
        self._job, self._degrees = job, abs(degrees)
        self.covered_deg = 0.0  # degrees turned at the newest frame's exposure, non-decreasing

    def add(self, t_host: float) -> float:
        """Count a frame exposed at host time ``t_host`` (s); returns the degrees covered now."""
        record = self._job.snapshot()
        samples = _record_samples(record)
        direction = 1.0 if record.commanded_deg > 0 else -1.0
        a = float(np.interp(t_host, samples[:, 0], direction * (samples[:, 1] - record.start_angle_deg)))
        self.covered_deg = max(self.covered_deg, min(max(a, 0.0), self._degrees))
        return self.covered_deg

    def report(self, phase: str, frames: int, platter_deg: float, final: bool = False) -> dict:
        """The progress record (the keys :func:`capture_rotation`'s ``progress`` gets).  Until
        ``final`` (every frame of the turn read) it stays half a degree short of the whole turn:
        frames exposed while the platter settles at its target all lie at the end angle, and the
        figure must not say "done" while they still come."""
        full = self._degrees or 1.0
        angle = self._degrees if final else min(self.covered_deg, max(0.0, self._degrees - 0.5))
        return {
            "phase": phase,
            "angle_deg": angle,
            "fraction": min(1.0, angle / full),
            "frames": frames,
            "platter_deg": platter_deg,
            "degrees": self._degrees,
        }


def _record_frames(
    camera: Camera,
    turn: _Turn,
    tmp: Path,
    settings: CaptureSettings,
    live: LiveAngles,
    report: ProgressCallback,
    on_frame: FrameCallback | None,
    stop: Callable[[], str | None] | None,
    t_wall_start: float,
) -> list[tuple[RGBDFrame, str, str]]:
    """Read and write every frame until the turn is over; returns (frame, depth file, colour file).
    Reports the :class:`Coverage` of the frames read, every 0.2 s and once more at the end."""
    frames: list[tuple[RGBDFrame, str, str]] = []
    coverage = Coverage(turn.job, settings.degrees)
    last_report = 0.0
    while True:
        why = stop() if stop is not None else None
        if why:
            raise CaptureError(why)
        if turn.over(frames):
            if turn.error is None:
                report(coverage.report("frames read", len(frames), turn.angle_deg, final=True))
            return frames
        try:
            frame = camera.read(timeout=settings.frame_timeout)
        except TimeoutError as e:
            raise CaptureError(f"camera lost during the rotation: {e}") from e
        except CameraError as e:
            raise CaptureError(f"camera failed during the rotation: {e}") from e
        if frame.t_host < t_wall_start:  # exposed before the turn started: not part of it
            continue
        paths = _write_frame(tmp, len(frames), frame, settings.jpeg_quality)
        frames.append((frame, *paths))
        coverage.add(frame.t_host)
        if on_frame is not None:
            on_frame(frame, (tmp / paths[0], tmp / paths[1]), live)
        now = time.monotonic()
        if now - last_report > 0.2:
            # After the turn a camera may still deliver the frames it exposed (a virtual one renders them).
            phase = "reading the frames taken during the turn" if turn.done.is_set() else "turning"
            report(coverage.report(phase, len(frames), turn.angle_deg))
            last_report = now


def _warnings(dropped: int, angles: np.ndarray, settings: CaptureSettings) -> list[str]:
    """What an operator should know about a rotation's frames: drops, gaps, missing coverage."""
    gaps = np.diff(angles)
    big = [(float(angles[i]), float(g)) for i, g in enumerate(gaps) if g > settings.max_angle_gap_deg]
    span = float(angles[-1] - angles[0])
    out = []
    if dropped:
        out.append(f"{dropped} frames dropped by the camera")
    if big:
        out.append(
            f"{len(big)} gaps over {settings.max_angle_gap_deg} degrees between frames, largest {max(g for _, g in big):.1f} at {big[0][0]:.1f} degrees"
        )
    if span < abs(settings.degrees) - 2 * settings.max_angle_gap_deg:
        out.append(f"frames cover only {span:.1f} of {abs(settings.degrees):.0f} degrees")
    return out


def _manifest(
    camera: Camera,
    record: RotationRecord,
    frames: list[tuple[RGBDFrame, str, str]],
    settings: CaptureSettings,
    accel: float | None,
    axis: dict | None,
    metadata: dict | None,
) -> tuple[dict, list[tuple[RGBDFrame, str, str]]]:
    """The Rotation's manifest (:func:`pipeline.formats.rotation.rotation_manifest`) and the frames it
    keeps: those within the span of the status reports (outside it a frame's angle is unknown)."""
    samples = _record_samples(record)
    if len(samples) < 2:
        raise CaptureError("the turntable sent too few status reports to know the angle of each frame")
    t_start = record.t_start
    kept = [(f, d, c) for f, d, c in frames if samples[0, 0] <= f.t_host <= samples[-1, 0]]
    if not kept:
        raise CaptureError("no frame fell within the rotation")
    direction = 1.0 if settings.degrees > 0 else -1.0
    t_kept = np.array([f.t_host for f, _, _ in kept])
    t_turn = (t_kept - t_start) * settings.time_scale
    angles = turn_angles(record, t_kept, settings.time_scale, accel, samples)
    indices = np.array([f.index for f, _, _ in kept])
    dropped = int(np.sum(np.maximum(np.diff(indices) - 1, 0)))
    gaps = np.diff(angles)
    duration = float(t_turn[-1] - t_turn[0]) if len(t_turn) > 1 else 0.0
    frame_docs = [
        {"index": int(f.index), "t": round(float(t), 5), "angle_deg": round(float(a), 4), "depth": d, "color": c}
        | ({"truth_angle_deg": round(direction * (f.truth["platter_angle_deg"] - record.start_angle_deg), 4)} if f.truth and "platter_angle_deg" in f.truth else {})
        for (f, d, c), t, a in zip(kept, t_turn, angles)
    ]  # fmt: skip
    turn = {
        "commanded_deg": record.commanded_deg,
        "seconds": record.seconds,
        "feed_deg_per_min": record.feed_deg_per_min,
        "start_angle_deg": record.start_angle_deg,
        "end_angle_deg": record.end_angle_deg,
        "time_scale": settings.time_scale,
        "status_samples": [[round((t - t_start) * settings.time_scale, 4), round(a, 4)] for t, a in samples],
    }
    stats = {
        "frames": len(kept),
        "dropped_frames": dropped,
        "angle_span_deg": round(float(angles[-1] - angles[0]), 3),
        "duration_s": round(duration, 3),
        "frames_per_second": round((len(kept) - 1) / duration, 2) if duration > 0 else 0.0,
        "max_angle_gap_deg": round(float(gaps.max()), 3) if len(gaps) else None,
    }
    manifest = rotation_manifest(
        intrinsics=camera.intrinsics.to_dict(), camera_to_turntable=camera.extrinsics, axis=axis,
        created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        turntable=turn, stats=stats, warnings=_warnings(dropped, angles, settings), frames=frame_docs, extra=metadata,
    )  # fmt: skip
    return manifest, kept


def capture_rotation(
    camera: Camera,
    turntable: Turntable,
    out_dir: str | Path,
    settings: CaptureSettings = CaptureSettings(),
    progress: ProgressCallback | None = None,
    axis: dict | None = None,
    metadata: dict | None = None,
    on_frame: FrameCallback | None = None,
    stop: Callable[[], str | None] | None = None,
) -> dict:
    """Turn the platter once and record every frame; write the Rotation atomically to ``out_dir``.

    Args:
        camera: an open camera.
        turntable: a connected, unlocked turntable.
        out_dir: the Rotation folder to create (must not exist).
        progress: called as the capture goes with {"angle_deg": degrees of the turn the frames read so
            far cover (:class:`Coverage`), "fraction": that over ``degrees``, "frames": frames read,
            "platter_deg": degrees the platter has turned (its status reports), "degrees", "phase"};
            both angle and fraction only grow, and reach the whole turn together at the end.
        axis: the stored turntable-axis calibration document, recorded in the manifest (the camera
            pose of a camera that does not know its own).
        metadata: extra fields for the manifest (camera and turntable descriptions, subject).
        on_frame: called with each frame as it is recorded, the paths of its depth and colour
            files (in the partial folder, renamed when the Rotation is complete) and the turn's
            :class:`LiveAngles` (live fusion); it must return quickly, the camera does not wait.
        stop: polled between frames; a reason it returns ends the capture (CaptureError with that
            reason), also after the platter has stopped while late frames are still read.
            The manifest's angles are the final ones; a frame the manifest does not keep (outside
            the status reports' span) never gets a provisional angle either.
    Returns:
        The manifest.
    Raises:
        CaptureError: the turntable did not complete the turn, or the camera was lost.
        FileExistsError: ``out_dir`` exists.
    """
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists; a Rotation is written once, never over another")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial.", dir=out_dir.parent))
    (tmp / "depth").mkdir()
    (tmp / "color").mkdir()
    report = progress or (lambda _: None)
    try:
        t_wall_start = time.monotonic()
        turn = _Turn(turntable, settings)
        accel = turntable.settings.get(SETTING_ACCELERATION)
        live = LiveAngles(turn.job, settings.time_scale, accel)
        frames = _record_frames(camera, turn, tmp, settings, live, report, on_frame, stop, t_wall_start)
        record = turn.checked_record(settings.degrees)
        manifest, kept = _manifest(camera, record, frames, settings, accel, axis, metadata)
        # Frames outside the turn were written too; remove their files.
        kept_ids = {id(f) for f, _, _ in kept}
        for f, d, c in frames:
            if id(f) not in kept_ids:
                (tmp / d).unlink(missing_ok=True)
                (tmp / c).unlink(missing_ok=True)
        write_rotation_manifest(tmp, manifest)
        os.replace(tmp, out_dir)
        # Every frame up to the end of the turn is read: the whole turn is covered.
        report(
            {
                "phase": "written",
                "angle_deg": abs(settings.degrees),
                "fraction": 1.0,
                "frames": len(frames),
                "frames_kept": len(kept),
                "platter_deg": turn.angle_deg,
                "degrees": abs(settings.degrees),
                "path": str(out_dir),
            }
        )
        return manifest
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
