"""The Rotation's on-disk format: its manifest (written by ``station capture``), and the reader for it
and for a plain folder that another tool wrote.

A Rotation folder holds ``manifest.json`` (kind ``layerscan.rotation``, built by
:func:`rotation_manifest`), ``depth/NNNNNN.png`` and ``color/NNNNNN.jpg``.  Its fields:
``intrinsics`` (pixels), ``camera_to_turntable``, ``axis`` (the axis calibration document active
at capture, or null), ``turntable`` (the commanded turn and the controller's status samples),
``stats``, ``warnings`` and ``frames`` (per frame ``index``, ``t`` seconds on the turntable clock
since the start, ``angle_deg`` turned since the start, the files, and ``truth_angle_deg`` from a
virtual camera).

The camera pose, and the direction of every transform: ``camera_to_turntable`` is
``T_turntable_camera``, the (4, 4) matrix that maps camera coordinates (OpenCV: x right, y down,
z forward, metres) into turntable coordinates (origin at the platter centre on its top, +Y up
the axis) at platter angle 0; its translation is the camera's position in the turntable frame.
At platter angle theta a camera point p_c lands on the subject at R_y(theta)^T T_tc p_c
(:func:`platter_rotation`).  An axis calibration's ``camera_to_turntable()`` is the same matrix.
A rotation whose manifest has no pose (``null``: a real camera does not know where it stands)
takes it from the calibration it was captured with (``axis``), or from one the reader is given;
:func:`read_rotation` is the one place that decides, and records which in ``Rotation.pose_source``.

A plain folder holds::

    intrinsics.json   {"width", "height", "fx", "fy", "cx", "cy"} in pixels, and
                      "camera_to_turntable": 4x4 camera pose in the turntable frame (or pass an
                      axis calibration instead)
    angles.csv        one line per frame: FILE,ANGLE_DEG  (FILE relative to the folder, a depth PNG)
    depth/*.png       uint16 depth, millimetres along the optical axis, 0 = none
    color/*.png|jpg   optional colour images with the same file stem as their depth image

Angles are the platter's rotation since the first frame, degrees, increasing.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from pipeline.calibration import AxisCalibration
from pipeline.formats.calibration import calibration_from_document
from pipeline.folders import write_json_atomic

ROTATION_KIND = "layerscan.rotation"
ROTATION_VERSION = 1
ROTATION_UNITS = {
    "depth": "uint16 millimetres along the optical axis, 0 = none",
    "t": "seconds on the turntable clock since the start",
    "angle": "degrees turned since the start",
    "camera_to_turntable": "T_turntable_camera: camera coordinates to turntable coordinates, metres",
}


def platter_rotation(angle_deg: float) -> np.ndarray:
    """(3, 3) R_y(theta): the platter turned by ``angle_deg`` about +Y (its axis), right-handed."""
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class RotationError(ValueError):
    """A rotation folder that cannot be read; the message names the file and what is wrong."""


@dataclasses.dataclass
class RotationFrame:
    """One frame: ``depth`` (H, W) uint16 mm, ``color`` (H, W, 3) uint8 RGB or None, ``angle_deg``."""

    index: int
    angle_deg: float
    depth: np.ndarray
    color: np.ndarray | None
    truth_angle_deg: float | None = None


@dataclasses.dataclass
class Rotation:
    """A rotation on disk: camera model, pose of the camera on the turntable, frame list.

    Attributes:
        root: the folder.
        K: (3, 3) intrinsics.  width, height: image size.
        camera_to_turntable: (4, 4) T_turntable_camera (see the module docstring).
        entries: per frame (index, angle_deg, depth path, colour path or None, truth angle or None).
        manifest: the manifest (or the plain folder's intrinsics.json).
        pose_source: where the pose came from: "manifest", "recorded calibration" (the manifest's
            ``axis``) or "given calibration" (the reader's ``axis`` argument).
    """

    root: Path
    K: np.ndarray
    width: int
    height: int
    camera_to_turntable: np.ndarray
    entries: list[tuple[int, float, Path, Path | None, float | None]]
    manifest: dict
    pose_source: str = "manifest"

    def __len__(self) -> int:
        return len(self.entries)

    def frames(self, step: int = 1) -> Iterator[RotationFrame]:
        """Frames in order (every ``step``-th), loaded and validated one at a time."""
        for index, angle, dpath, cpath, truth in self.entries[::step]:
            yield RotationFrame(index, angle, self.read_depth(dpath), self.read_color(cpath), truth)

    def read_depth(self, path: Path) -> np.ndarray:
        """(H, W) uint16 mm from a depth PNG, checked against the intrinsics; RotationError names the file."""
        if not path.exists():
            raise RotationError(f"{path}: depth image missing")
        if path.stat().st_size == 0:
            raise RotationError(f"{path}: depth image is empty (0 bytes)")
        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise RotationError(f"{path}: not a readable image (corrupt or not a PNG)")
        if d.dtype != np.uint16 or d.ndim != 2:
            raise RotationError(
                f"{path}: depth must be a single-channel 16-bit PNG in millimetres, got {d.dtype} with shape {d.shape}"
            )
        if d.shape != (self.height, self.width):
            raise RotationError(
                f"{path}: depth is {d.shape[1]}x{d.shape[0]}, the intrinsics say {self.width}x{self.height}"
            )
        return d

    def read_color(self, path: Path | None) -> np.ndarray | None:
        """(H, W, 3) uint8 RGB from a colour image (None for None), checked against the depth's size."""
        if path is None:
            return None
        c = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if c is None:
            raise RotationError(f"{path}: colour image unreadable")
        if c.shape[:2] != (self.height, self.width):
            raise RotationError(f"{path}: colour is {c.shape[1]}x{c.shape[0]}, the depth is {self.width}x{self.height}")
        return np.ascontiguousarray(c[:, :, ::-1])


def _intrinsics(d: dict, where: Path) -> tuple[np.ndarray, int, int]:
    try:
        w, h = int(d["width"]), int(d["height"])
        fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
    except (KeyError, TypeError, ValueError) as e:
        raise RotationError(f"{where}: intrinsics need width, height, fx, fy, cx, cy ({e})") from None
    if w <= 0 or h <= 0 or fx <= 0 or fy <= 0:
        raise RotationError(f"{where}: intrinsics must be positive")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), w, h


def _pose(doc: dict, where: Path, axis: AxisCalibration | None) -> tuple[np.ndarray, str]:
    """(T_turntable_camera, its source) for a manifest or intrinsics document: the given axis
    calibration, else the document's own pose, else the calibration recorded in it."""
    if axis is not None:
        return _checked_pose(axis.camera_to_turntable(), where, "the given axis calibration"), "given calibration"
    value = doc.get("camera_to_turntable")
    if value is not None:
        return _checked_pose(value, where, "camera_to_turntable"), "manifest"
    recorded = doc.get("axis")
    if recorded is not None:
        try:
            cal = calibration_from_document(recorded)
        except ValueError as e:
            raise RotationError(f"{where}: the axis calibration recorded in it is unusable ({e})") from None
        return _checked_pose(cal.camera_to_turntable(), where, "the recorded axis calibration"), "recorded calibration"
    raise RotationError(
        f"{where}: no camera_to_turntable pose and no axis calibration recorded; calibrate the turntable axis (`station calibrate`) and pass it with --axis"
    )


def _checked_pose(value: object, where: Path, what: str) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RotationError(f"{where}: {what} must be a 4x4 matrix of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RotationError(f"{where}: {what} must be a finite 4x4 matrix")
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4):
        raise RotationError(f"{where}: {what} must be a rigid transform (a rotation and a translation)")
    return T


def rotation_manifest(
    *,
    intrinsics: dict,
    camera_to_turntable: np.ndarray | None,
    axis: dict | None,
    created: str,
    turntable: dict,
    stats: dict,
    warnings: list[str],
    frames: list[dict],
    extra: dict | None = None,
) -> dict:
    """The manifest of a Rotation (see the module docstring for each field).

    Args:
        intrinsics: {"width", "height", "fx", "fy", "cx", "cy"}, pixels.
        camera_to_turntable: (4, 4) T_turntable_camera where the camera knows it (a virtual
            camera), else None: the pose then comes from ``axis``.
        axis: the axis calibration document active at capture, or None.
        created: ISO 8601 time stamp.
    Raises:
        ValueError: a pose that is not a rigid 4x4, or an unreadable calibration document.
    """
    pose = None
    if camera_to_turntable is not None:
        pose = _checked_pose(camera_to_turntable, Path("manifest"), "camera_to_turntable").tolist()
    if axis is not None:
        calibration_from_document(axis)
    return {"kind": ROTATION_KIND, "version": ROTATION_VERSION, "created": created, "units": ROTATION_UNITS,
            "intrinsics": dict(intrinsics), "camera_to_turntable": pose, "axis": axis, "turntable": turntable,
            "stats": stats, "warnings": list(warnings), "frames": frames, **(extra or {})}  # fmt: skip


def write_rotation_manifest(folder: str | Path, manifest: dict) -> None:
    """Write ``manifest.json`` into a Rotation folder (atomically)."""
    if manifest.get("kind") != ROTATION_KIND:
        raise ValueError(f"not a rotation manifest: kind must be {ROTATION_KIND}")
    write_json_atomic(Path(folder) / "manifest.json", manifest)


def read_rotation(root: str | Path, axis: AxisCalibration | None = None) -> Rotation:
    """Open a rotation folder (a ``station capture`` Rotation or a plain folder, see module doc).

    Args:
        axis: an axis calibration to take the camera pose from, instead of the folder's own pose
            or the calibration recorded in it.
    Raises:
        RotationError: what is missing or malformed, naming the file.
    """
    root = Path(root)
    if not root.is_dir():
        raise RotationError(f"{root}: not a folder")
    manifest_path = root / "manifest.json"
    if manifest_path.exists():
        try:
            m = json.loads(manifest_path.read_text())
        except json.JSONDecodeError as e:
            raise RotationError(f"{manifest_path}: not valid JSON ({e})") from None
        if not isinstance(m, dict) or m.get("kind") != ROTATION_KIND:
            raise RotationError(f"{manifest_path}: not a Layerscan rotation manifest")
        K, w, h = _intrinsics(m.get("intrinsics", {}), manifest_path)
        T, source = _pose(m, manifest_path, axis)
        entries = []
        for n, f in enumerate(m.get("frames", [])):
            try:
                depth, color = _inside(root, f["depth"]), _inside(root, f["color"]) if f.get("color") else None
                entries.append((int(f["index"]), float(f["angle_deg"]), depth, color, f.get("truth_angle_deg")))
            except (KeyError, TypeError, ValueError) as e:
                raise RotationError(f"{manifest_path}: malformed frame entry {n} ({e})") from None
        return _checked(Rotation(root, K, w, h, T, entries, m, source))
    ipath, apath = root / "intrinsics.json", root / "angles.csv"
    if not ipath.exists() or not apath.exists():
        raise RotationError(
            f"{root}: neither a Rotation (manifest.json) nor a plain folder (intrinsics.json + angles.csv + depth/*.png)"
        )
    try:
        intr = json.loads(ipath.read_text())
    except json.JSONDecodeError as e:
        raise RotationError(f"{ipath}: not valid JSON ({e})") from None
    if not isinstance(intr, dict):
        raise RotationError(f"{ipath}: must be a JSON object")
    K, w, h = _intrinsics(intr, ipath)
    T, source = _pose(intr, ipath, axis)
    entries = []
    with apath.open(newline="") as fh:
        for n, row in enumerate(csv.reader(fh), start=1):
            if not row or row[0].startswith("#"):
                continue
            try:
                name, angle = row[0].strip(), float(row[1])
            except (IndexError, ValueError):
                raise RotationError(f"{apath}:{n}: expected FILE,ANGLE_DEG, got {','.join(row)!r}") from None
            try:
                dpath = _inside(root, name)
            except ValueError as e:
                raise RotationError(f"{apath}:{n}: {e}") from None
            cpath = None
            for ext in (".png", ".jpg", ".jpeg"):
                cand = root / "color" / (Path(name).stem + ext)
                if cand.exists():
                    cpath = cand
                    break
            entries.append((len(entries), angle, dpath, cpath, None))
    return _checked(Rotation(root, K, w, h, T, entries, intr, source))


def _inside(root: Path, name: object) -> Path:
    """``root / name`` for a relative file name that stays inside ``root`` (no absolute path, no
    ``..``); ValueError otherwise.  Frame names come from files that may have been uploaded: they
    must never reach another folder.  (Links inside a folder are the local user's own; an
    uploaded archive cannot hold any, see station.service.uploads.)"""
    if not isinstance(name, str) or not name or "\0" in name:
        raise ValueError("a frame file name must be a non-empty string")
    rel = Path(os.path.normpath(name))
    if rel.is_absolute() or rel.parts[:1] == ("..",):
        raise ValueError(f"{name} is outside the folder")
    return root / rel


def _checked(r: Rotation) -> Rotation:
    if len(r.entries) < 10:
        raise RotationError(f"{r.root}: only {len(r.entries)} frames; a rotation needs many views")
    angles = np.array([e[1] for e in r.entries])
    if not np.all(np.isfinite(angles)):
        raise RotationError(f"{r.root}: frame angles contain NaN or inf")
    if np.any(np.diff(angles) < -1e-6):
        raise RotationError(f"{r.root}: frame angles must increase (degrees turned since the first frame)")
    return r
