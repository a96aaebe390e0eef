"""Reading a rotation from files: a Rotation written by ``station capture``, or a plain folder that
another tool wrote.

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
        camera_to_turntable: (4, 4) camera pose in the turntable frame.
        entries: per frame (index, angle_deg, depth path, colour path or None, truth angle or None).
        manifest: the manifest (or the plain folder's intrinsics.json).
    """

    root: Path
    K: np.ndarray
    width: int
    height: int
    camera_to_turntable: np.ndarray
    entries: list[tuple[int, float, Path, Path | None, float | None]]
    manifest: dict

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
            raise RotationError(f"{path}: depth must be a single-channel 16-bit PNG in millimetres, got {d.dtype} with shape {d.shape}")
        if d.shape != (self.height, self.width):
            raise RotationError(f"{path}: depth is {d.shape[1]}x{d.shape[0]}, the intrinsics say {self.width}x{self.height}")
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


def _pose(value, where: Path, axis: np.ndarray | None) -> np.ndarray:
    if axis is not None:
        return np.asarray(axis, dtype=np.float64)
    if value is None:
        raise RotationError(f"{where}: no camera_to_turntable pose; calibrate the turntable axis (`station calibrate`) and pass it with --axis")
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RotationError(f"{where}: camera_to_turntable must be a 4x4 matrix")
    return T


def read_rotation(root: str | Path, camera_to_turntable: np.ndarray | None = None) -> Rotation:
    """Open a rotation folder (a ``station capture`` Rotation or a plain folder, see module doc).

    Args:
        camera_to_turntable: (4, 4) camera pose on the turntable from an axis calibration; overrides
            the one in the folder.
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
        if m.get("kind") != "layerscan.rotation":
            raise RotationError(f"{manifest_path}: not a Layerscan rotation manifest")
        K, w, h = _intrinsics(m.get("intrinsics", {}), manifest_path)
        T = _pose(m.get("camera_to_turntable"), manifest_path, camera_to_turntable)
        entries = []
        for f in m.get("frames", []):
            try:
                entries.append((int(f["index"]), float(f["angle_deg"]), root / f["depth"], root / f["color"] if f.get("color") else None, f.get("truth_angle_deg")))
            except (KeyError, TypeError, ValueError) as e:
                raise RotationError(f"{manifest_path}: malformed frame entry {f!r} ({e})") from None
        return _checked(Rotation(root, K, w, h, T, entries, m))
    ipath, apath = root / "intrinsics.json", root / "angles.csv"
    if not ipath.exists() or not apath.exists():
        raise RotationError(f"{root}: neither a Rotation (manifest.json) nor a plain folder (intrinsics.json + angles.csv + depth/*.png)")
    try:
        intr = json.loads(ipath.read_text())
    except json.JSONDecodeError as e:
        raise RotationError(f"{ipath}: not valid JSON ({e})") from None
    K, w, h = _intrinsics(intr, ipath)
    T = _pose(intr.get("camera_to_turntable"), ipath, camera_to_turntable)
    entries = []
    with apath.open(newline="") as fh:
        for n, row in enumerate(csv.reader(fh), start=1):
            if not row or row[0].startswith("#"):
                continue
            try:
                name, angle = row[0].strip(), float(row[1])
            except (IndexError, ValueError):
                raise RotationError(f"{apath}:{n}: expected FILE,ANGLE_DEG, got {','.join(row)!r}") from None
            rel = Path(os.path.normpath(name))
            if rel.is_absolute() or rel.parts[:1] == ("..",):
                raise RotationError(f"{apath}:{n}: {name} is outside the folder")
            dpath = root / rel
            cpath = None
            for ext in (".png", ".jpg", ".jpeg"):
                cand = root / "color" / (Path(name).stem + ext)
                if cand.exists():
                    cpath = cand
                    break
            entries.append((len(entries), angle, dpath, cpath, None))
    return _checked(Rotation(root, K, w, h, T, entries, intr))


def _checked(r: Rotation) -> Rotation:
    if len(r.entries) < 10:
        raise RotationError(f"{r.root}: only {len(r.entries)} frames; a rotation needs many views")
    angles = np.array([e[1] for e in r.entries])
    if not np.all(np.isfinite(angles)):
        raise RotationError(f"{r.root}: frame angles contain NaN or inf")
    if np.any(np.diff(angles) < -1e-6):
        raise RotationError(f"{r.root}: frame angles must increase (degrees turned since the first frame)")
    return r
