"""The RGBD camera interface every camera driver implements (OAK-D, virtual).

Conventions (OpenCV / depthai): the camera frame has x right, y down, z forward, metres.  Depth
images are uint16 millimetres along z (0 = no measurement), aligned pixel for pixel to the colour
image, which is (H, W, 3) uint8 RGB.  Time stamps are the host's monotonic clock in seconds
(``time.monotonic()``) at the middle of the exposure.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Iterator

import numpy as np


class CameraError(RuntimeError):
    """A camera failed; the message says what to do."""


class CameraNotFound(CameraError):
    """No camera answered within the search time."""


class CameraDisconnected(CameraError):
    """The camera went away while streaming."""


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the colour image (depth is aligned to it).

    Attributes:
        width, height: image size, pixels.
        fx, fy: focal lengths, pixels.  cx, cy: principal point, pixels.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Intrinsics:
        try:
            return cls(
                int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"])
            )
        except KeyError as e:
            raise ValueError(f"intrinsics lack {e.args[0]!r}; need width, height, fx, fy, cx, cy") from None

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the centre, horizontal field of view in degrees."""
        f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
        return cls(width, height, float(f), float(f), (width - 1) / 2, (height - 1) / 2)


@dataclasses.dataclass
class RGBDFrame:
    """One aligned colour + depth frame.

    Attributes:
        index: frame number from the start of the stream (gaps = dropped frames).
        t_host: host monotonic time of the exposure, seconds.
        depth: (H, W) uint16 millimetres, 0 = invalid.
        color: (H, W, 3) uint8 RGB.
        t_device: the device's own time stamp, seconds, where it has one.
        truth: what a virtual device knows exactly (e.g. the platter angle), for tests; None on
            real hardware.
    """

    index: int
    t_host: float
    depth: np.ndarray
    color: np.ndarray
    t_device: float | None = None
    truth: dict | None = None


class Camera(abc.ABC):
    """An RGBD camera: open, read frames, close.  Use as a context manager."""

    @abc.abstractmethod
    def open(self) -> None:
        """Connect and start streaming.  Raises :class:`CameraNotFound` with the fix when absent."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop streaming and release the device (idempotent)."""

    @property
    @abc.abstractmethod
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the (aligned) colour and depth images."""

    @property
    def extrinsics(self) -> np.ndarray | None:
        """(4, 4) camera-to-turntable transform where known (virtual camera, calibrated booth)."""
        return None

    @abc.abstractmethod
    def read(self, timeout: float = 2.0) -> RGBDFrame:
        """Next frame, blocking up to ``timeout`` seconds.

        Raises:
            TimeoutError: no frame in time.
            CameraDisconnected: the device went away.
        """

    def read_after(self, t: float, timeout: float = 5.0) -> RGBDFrame:
        """The first frame exposed after host time ``t``, skipping older ones (e.g. to see the
        platter after it stopped)."""
        import time

        deadline = time.monotonic() + timeout
        while True:
            frame = self.read(timeout=max(0.01, deadline - time.monotonic()))
            if frame.t_host > t:
                return frame
            if time.monotonic() > deadline:
                raise TimeoutError(f"no frame exposed after t={t:.3f} within {timeout} s")

    def frames(self, timeout: float = 2.0) -> Iterator[RGBDFrame]:
        while True:
            yield self.read(timeout)

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
