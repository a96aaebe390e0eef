"""Luxonis OAK-D through depthai v3: colour camera plus stereo depth aligned to colour.

The pipeline (:func:`build_pipeline`): the colour camera (CAM_A) gives interleaved RGB at the
working size, centre-cropped; the two mono cameras (CAM_B, CAM_C) feed ``StereoDepth`` (a depthai
preset, then left-right check, sub-pixel disparity, millimetres, no decimation, no temporal
filter) with depth aligned to CAM_A at the same size; a ``Sync`` node on the host pairs colour and
depth whose time stamps are within half a frame period.  Intrinsics come from the device's own
calibration (EEPROM), scaled and cropped to the working size as the camera crops its image.  Time
stamps are depthai's host-synchronised ones at the middle of the exposure, on the host's steady
clock (CLOCK_MONOTONIC, the same as ``time.monotonic()``).

Opening never hangs: the device list is asked first (it answers in about a second), and the
connection is bounded by ``search_timeout`` seconds (depthai reads ``DEPTHAI_SEARCH_TIMEOUT`` once
per process, at its first connection; the driver sets it unless the user did).  A device lost while
streaming stops the pipeline (no silent reconnection), so :meth:`OakD.read` raises
:class:`CameraDisconnected` rather than timing out for ever.

What is tested without a device (tests/test_oakd.py): settings, the stereo configuration (read back
from a real ``dai.StereoDepthConfig``), the host side of the pipeline (``Sync``, links, queue, run
on real depthai messages), the conversion of ``ImgFrame`` messages, calibration, discovery and its
errors.  What only hardware can show (docs/oakd.md): that depthai builds the device nodes with these
settings (it refuses ``Camera`` and ``StereoDepth`` in a pipeline without a device), real
streaming and frame rate, the latency and jitter of real time stamps, USB 2 against USB 3
bandwidth, whether the colour camera's crop matches the calibration's (checked on the first
frame), the depth quality of a preset, the IR projector (OAK-D Pro), and a real cable pull.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import os

import depthai as dai
import numpy as np

from drivers.camera.base import Camera, CameraDisconnected, CameraError, CameraNotFound, Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

LUXONIS_VENDOR_ID = 0x03E7
COLOR_SOCKET = dai.CameraBoardSocket.CAM_A
LEFT_SOCKET = dai.CameraBoardSocket.CAM_B
RIGHT_SOCKET = dai.CameraBoardSocket.CAM_C
COLOR_TYPE = dai.ImgFrame.Type.RGB888i
DEPTH_TYPE = dai.ImgFrame.Type.RAW16
# A device another program holds (or one still resetting after a program ended).
BUSY_STATES = {dai.XLinkDeviceState.X_LINK_BOOTED}
USB2_OR_SLOWER = {dai.UsbSpeed.LOW, dai.UsbSpeed.FULL, dai.UsbSpeed.HIGH}
INTRINSICS_TOLERANCE_PX = 1.0

NO_DEVICE_HELP = (
    "no OAK-D camera found. Check that it is plugged into a USB 3 port (blue), that `station devices` "
    "lists it, and that this user may open it: install the udev rule "
    '(echo \'SUBSYSTEM=="usb", ATTRS{idVendor}=="03e7", MODE="0666"\' | sudo tee /etc/udev/rules.d/80-movidius.rules; '
    "sudo udevadm control --reload-rules && sudo udevadm trigger), then unplug and plug it back."
)


@dataclasses.dataclass(frozen=True)
class OakDSettings:
    """What the pipeline is built with.

    Attributes:
        size: (width, height) of colour and depth, pixels.
        fps: frame rate of all three cameras, frames/s.
        preset: a ``dai.node.StereoDepth.PresetMode`` name, applied before the settings below.
        left_right_check, subpixel: stereo options (both on: fewer wrong depths at edges, finer steps).
        temporal_filter: depthai's temporal depth filter; off, as it smears a turning subject.
        queue_size: synchronised pairs kept for the reader; older ones are dropped (index gaps).
    """

    size: tuple[int, int] = (640, 400)
    fps: float = 30.0
    preset: str = "DEFAULT"
    left_right_check: bool = True
    subpixel: bool = True
    temporal_filter: bool = False
    queue_size: int = 8

    def __post_init__(self):
        w, h = self.size
        if int(w) != w or int(h) != h or w <= 0 or h <= 0:
            raise ValueError(f"size must be two positive whole numbers of pixels, got {self.size}")
        if not self.fps > 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if self.preset not in dai.node.StereoDepth.PresetMode.__members__:
            raise ValueError(
                f"unknown stereo preset {self.preset!r}; depthai has {', '.join(dai.node.StereoDepth.PresetMode.__members__)}"
            )
        if self.queue_size < 1:
            raise ValueError(f"queue_size must be at least 1, got {self.queue_size}")

    @property
    def preset_mode(self) -> dai.node.StereoDepth.PresetMode:
        return dai.node.StereoDepth.PresetMode.__members__[self.preset]

    @property
    def sync_threshold(self) -> datetime.timedelta:
        """Largest colour-depth time stamp difference paired: half a frame period."""
        return datetime.timedelta(seconds=0.5 / self.fps)


# --- discovery and connection -------------------------------------------------------------------


def list_devices() -> list[dai.DeviceInfo]:
    """Every OAK device depthai sees, free or in use (about a second; [] when none)."""
    return list(dai.Device.getAllConnectedDevices())


def describe_device(info: dai.DeviceInfo) -> dict:
    """name (USB port path or IP), device_id, state and protocol of a ``dai.DeviceInfo``, as text."""
    return {
        "name": info.name,
        "device_id": info.getDeviceId(),
        "state": info.state.name,
        "protocol": info.protocol.name,
    }


def available_devices() -> list[dict]:
    """OAK devices depthai can see (quick; an empty list when none), as :func:`describe_device`."""
    return [describe_device(i) for i in list_devices()]


def choose_device(device_id: str | None, infos: list[dai.DeviceInfo]) -> dai.DeviceInfo:
    """The device to open among ``infos``: the one whose id or name is ``device_id``, or the first
    free one.  Raises :class:`CameraNotFound` (none / not that one) or :class:`CameraError` (in use)."""
    if not infos:
        raise CameraNotFound(
            NO_DEVICE_HELP if device_id is None else f"looked for OAK device {device_id!r}: {NO_DEVICE_HELP}"
        )
    wanted = [i for i in infos if device_id in (None, i.getDeviceId(), i.name)]
    if not wanted:
        listed = "; ".join(f"{d['device_id']} at {d['name']} ({d['state']})" for d in map(describe_device, infos))
        raise CameraNotFound(
            f"no OAK device {device_id!r}; attached: {listed}. Use one of these ids (`station devices` lists them)"
        )
    free = [i for i in wanted if i.state not in BUSY_STATES]
    if not free:
        raise CameraError(
            f"OAK device {wanted[0].getDeviceId()} is in use by another program (state {wanted[0].state.name}); "
            "close it, or wait a few seconds if one just ended"
        )
    return free[0]


def connect(info: dai.DeviceInfo, search_timeout: float) -> dai.Device:
    """Open the device ``info`` names, waiting at most the search time; no automatic reconnection.

    Raises:
        CameraNotFound: it did not answer (unplugged since it was listed, no permission, ...).
    """
    os.environ.setdefault("DEPTHAI_SEARCH_TIMEOUT", str(max(1, round(search_timeout * 1000))))
    try:
        device = dai.Device(info)
    except RuntimeError as e:
        waited = dai.Device.getDefaultSearchTime().total_seconds()
        raise CameraNotFound(
            f"could not open OAK device {info.getDeviceId() or info.name} within {waited:g} s ({e}). {NO_DEVICE_HELP}"
        ) from e
    device.setMaxReconnectionAttempts(0)
    return device


def usb_speed_warning(speed: dai.UsbSpeed, settings: OakDSettings) -> str | None:
    """What to tell the operator when the link is USB 2 or slower (frames will drop), else None."""
    if speed not in USB2_OR_SLOWER:
        return None
    w, h = settings.size
    need = w * h * (3 + 2) * settings.fps / 1e6
    return (
        f"the OAK-D is connected at USB {speed.name} speed (USB 2 or slower, at most about 40 MB/s); colour and depth at "
        f"{w}x{h}, {settings.fps:g} fps need {need:.0f} MB/s, so frames will drop. Use a USB 3 port (blue) and a USB 3 cable"
    )


# --- calibration --------------------------------------------------------------------------------


def _intrinsics(K, width: int, height: int) -> Intrinsics:
    K = np.asarray(K, dtype=np.float64)
    return Intrinsics(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


def intrinsics_from_calibration(calib: dai.CalibrationHandler, width: int, height: int) -> Intrinsics:
    """Colour-camera intrinsics at ``width`` x ``height`` pixels from a ``dai.CalibrationHandler``:
    scaled so the image fills the size and centre-cropped on the other side, as the camera crops."""
    try:
        K = calib.getCameraIntrinsics(COLOR_SOCKET, width, height, keepAspectRatio=True)
    except RuntimeError as e:
        raise CameraError(
            f"the camera's calibration has no colour intrinsics ({e}); recalibrate it with Luxonis' tools"
        ) from e
    return _intrinsics(K, width, height)


def intrinsics_from_frame(img: dai.ImgFrame) -> Intrinsics | None:
    """The intrinsics a frame's own ``ImgTransformation`` states, or None when it carries none."""
    tr = img.getTransformation()
    if not tr.isValid():
        return None
    return _intrinsics(tr.getIntrinsicMatrix(), img.getWidth(), img.getHeight())


def check_intrinsics(img: dai.ImgFrame, expected: Intrinsics) -> None:
    """Raise :class:`CameraError` when the colour frame's own transformation disagrees with the
    calibration's intrinsics by more than ``INTRINSICS_TOLERANCE_PX`` (every point would be misplaced)."""
    got = intrinsics_from_frame(img)
    if got is None:
        return
    diff = max(abs(getattr(got, k) - getattr(expected, k)) for k in ("fx", "fy", "cx", "cy"))
    if diff > INTRINSICS_TOLERANCE_PX or (got.width, got.height) != (expected.width, expected.height):
        raise CameraError(
            f"the colour image's own intrinsics {got} differ from the calibration's {expected} by {diff:.1f} px: the camera crops "
            "its image otherwise than assumed; choose a size with the sensor's aspect ratio, or report the camera model"
        )


# --- the pipeline -------------------------------------------------------------------------------


def configure_stereo(cfg: dai.StereoDepthConfig, s: OakDSettings) -> dai.StereoDepthConfig:
    """Apply the settings on top of a preset: ``cfg`` is a node's ``initialConfig`` (changed in place).

    Undoes what presets set against the driver's contract: decimation (the DEFAULT preset sets
    factor 2, coarser depth than the colour pixels it is aligned to) and the temporal filter (it
    averages over frames of a turning subject)."""
    cfg.setLeftRightCheck(s.left_right_check)
    cfg.setSubpixel(s.subpixel)
    cfg.setDepthUnit(dai.LengthUnit.MILLIMETER)
    cfg.postProcessing.decimationFilter.decimationFactor = 1
    cfg.postProcessing.temporalFilter.enable = s.temporal_filter
    return cfg


def build_device_nodes(p: dai.Pipeline, s: OakDSettings) -> tuple[dai.Node.Output, dai.Node.Output]:
    """Cameras and stereo on the device; returns the colour output (``COLOR_TYPE``, (H, W, 3)) and
    the aligned depth output (RAW16 mm, (H, W)).  Needs a pipeline with a device (depthai refuses
    ``Camera`` and ``StereoDepth`` otherwise), so only hardware runs it."""
    color = p.create(dai.node.Camera).build(COLOR_SOCKET)
    left = p.create(dai.node.Camera).build(LEFT_SOCKET)
    right = p.create(dai.node.Camera).build(RIGHT_SOCKET)
    stereo = p.create(dai.node.StereoDepth).build(
        left.requestOutput(s.size, fps=s.fps), right.requestOutput(s.size, fps=s.fps), s.preset_mode
    )
    configure_stereo(stereo.initialConfig, s)
    stereo.setDepthAlign(COLOR_SOCKET)
    stereo.setOutputSize(*s.size)
    return color.requestOutput(s.size, COLOR_TYPE, dai.ImgResizeMode.CROP, fps=s.fps), stereo.depth


def build_host_side(
    p: dai.Pipeline, color: dai.Node.Output, depth: dai.Node.Output, s: OakDSettings
) -> tuple[dai.node.Sync, dai.MessageQueue]:
    """The host ``Sync`` pairing ``color`` and ``depth`` (inputs named so) within
    ``s.sync_threshold``, its output queue (non-blocking, ``s.queue_size``), and stop-on-device-loss."""
    sync = p.create(dai.node.Sync)
    sync.setRunOnHost(True)
    sync.setSyncThreshold(s.sync_threshold)
    color.link(sync.inputs["color"])
    depth.link(sync.inputs["depth"])
    p.setStopOnDeviceLoss(True)
    return sync, sync.out.createOutputQueue(maxSize=s.queue_size, blocking=False)


def build_pipeline(p: dai.Pipeline, s: OakDSettings) -> dai.MessageQueue:
    """The whole pipeline on ``p`` (see the module docstring); returns the queue of colour + depth
    ``MessageGroup`` pairs."""
    color, depth = build_device_nodes(p, s)
    return build_host_side(p, color, depth, s)[1]


# --- frames -------------------------------------------------------------------------------------


def _check_size(img: dai.ImgFrame, size: tuple[int, int], what: str, expected: str) -> None:
    if (img.getWidth(), img.getHeight()) != tuple(size):
        raise CameraError(
            f"the OAK-D sent {what} of {img.getWidth()}x{img.getHeight()} ({img.getType().name}); expected {expected} of {size[0]}x{size[1]}"
        )


def color_image(img: dai.ImgFrame, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a colour ``ImgFrame`` of ``size`` = (W, H) (RGB888i as requested;
    BGR888i and the types depthai converts with ``getCvFrame`` also work)."""
    _check_size(img, size, "colour", "colour")
    kind = img.getType()
    if kind == dai.ImgFrame.Type.RGB888i:
        rgb = img.getFrame()
    elif kind == dai.ImgFrame.Type.BGR888i:
        rgb = img.getFrame()[..., ::-1]
    else:
        bgr = img.getCvFrame()
        if bgr.ndim != 3:
            raise CameraError(f"the OAK-D sent a {kind.name} image where colour was expected")
        rgb = bgr[..., ::-1]
    return np.array(rgb, dtype=np.uint8, order="C")


def depth_image(img: dai.ImgFrame, size: tuple[int, int]) -> np.ndarray:
    """(H, W) uint16 millimetres (0 = none) from a RAW16 depth ``ImgFrame`` of ``size`` = (W, H)."""
    expected = "RAW16 depth (uint16 mm, aligned to colour)"
    if img.getType() != DEPTH_TYPE:
        raise CameraError(
            f"the OAK-D sent depth as {img.getType().name}; expected {expected}: disparity linked instead of depth?"
        )
    _check_size(img, size, "depth", expected + ": not scaled to the colour size (decimation, output size)?")
    return np.array(img.getFrame(), dtype=np.uint16, order="C").reshape(size[1], size[0])


def exposure_middle(img: dai.ImgFrame) -> float:
    """Host time of the middle of the frame's exposure, seconds on ``time.monotonic()``'s clock."""
    return img.getTimestamp(dai.CameraExposureOffset.MIDDLE).total_seconds()


def group_frames(group: dai.MessageGroup) -> tuple[dai.ImgFrame, dai.ImgFrame]:
    """The (colour, depth) ``ImgFrame`` pair of a ``Sync`` output group."""
    names = set(group.getMessageNames())
    if not {"color", "depth"} <= names:
        raise CameraError(f"the OAK-D's synchronised group holds {sorted(names)}, not colour and depth")
    return group["color"], group["depth"]


def rgbd_frame(color: dai.ImgFrame, depth: dai.ImgFrame, size: tuple[int, int], first_seq: int) -> RGBDFrame:
    """The :class:`RGBDFrame` of a colour + depth pair; ``index`` counts from ``first_seq``, the
    colour camera's sequence number of the stream's first frame."""
    return RGBDFrame(
        index=int(color.getSequenceNum()) - first_seq,
        t_host=exposure_middle(color),
        depth=depth_image(depth, size),
        color=color_image(color, size),
        t_device=color.getTimestampDevice(dai.CameraExposureOffset.MIDDLE).total_seconds(),
    )


class OakD(Camera):
    """An OAK-D (or OAK-D Pro / Lite / W) streaming aligned RGBD.

    Args:
        device_id: the device to open, by id or USB port name (``station devices`` lists them);
            None = the first free one.
        size: (width, height) of the colour and depth images; (640, 400) by default.
        fps: frame rate.
        search_timeout: seconds to wait for the device when connecting.
        settings: all pipeline settings (overrides ``size`` and ``fps``).
    """

    def __init__(
        self,
        device_id: str | None = None,
        size: tuple[int, int] = (640, 400),
        fps: float = 30.0,
        search_timeout: float = 5.0,
        *,
        settings: OakDSettings | None = None,
    ):
        self.settings = settings or OakDSettings(size=tuple(size), fps=float(fps))
        self.device_id = device_id
        self.size = self.settings.size
        self.fps = self.settings.fps
        self.search_timeout = search_timeout
        self._pipeline: dai.Pipeline | None = None
        self._device: dai.Device | None = None
        self._queue: dai.MessageQueue | None = None
        self._K: Intrinsics | None = None
        self._first_seq: int | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        if self._K is None:
            raise CameraError("open the camera first: its intrinsics come from the device")
        return self._K

    def open(self) -> None:
        if self._pipeline is not None:
            return
        device = connect(choose_device(self.device_id, list_devices()), self.search_timeout)
        try:
            K = intrinsics_from_calibration(device.readCalibration(), *self.settings.size)
            if (warning := usb_speed_warning(device.getUsbSpeed(), self.settings)) is not None:
                log.warning(warning)
            pipeline = dai.Pipeline(device)
            queue = build_pipeline(pipeline, self.settings)
            pipeline.start()
        except CameraError:
            device.close()
            raise
        except RuntimeError as e:
            device.close()
            raise CameraError(f"the OAK-D refused the pipeline: {e}") from e
        self.attach(pipeline, queue, K, device)

    def attach(
        self, pipeline: dai.Pipeline, queue: dai.MessageQueue, intrinsics: Intrinsics, device: dai.Device | None = None
    ) -> None:
        """Stream from a started ``pipeline`` whose ``queue`` gives colour + depth groups (what
        :meth:`open` does after building; tests give it a host-only pipeline)."""
        self._pipeline, self._queue, self._K, self._device = pipeline, queue, intrinsics, device
        self._first_seq = None

    def close(self) -> None:
        if self._pipeline is None:
            return
        try:
            self._pipeline.stop()
            self._pipeline.wait()  # joins depthai's threads: tearing down without it can hang or crash
            if self._device is not None:
                self._device.close()
        finally:
            self._pipeline = self._queue = self._device = None

    def read(self, timeout: float = 2.0) -> RGBDFrame:
        color, depth = group_frames(self._next_group(timeout))
        if self._first_seq is None:
            check_intrinsics(color, self.intrinsics)
            self._first_seq = int(color.getSequenceNum())
        return rgbd_frame(color, depth, self.settings.size, self._first_seq)

    def _next_group(self, timeout: float) -> dai.MessageGroup:
        if self._pipeline is None:
            raise CameraError("the OAK-D is not open")
        if not self._pipeline.isRunning():
            raise CameraDisconnected("the OAK-D pipeline stopped (cable pulled or device reset); reopen the camera")
        try:
            group = self._queue.get(datetime.timedelta(seconds=timeout))
        except (dai.MessageQueue.QueueException, RuntimeError) as e:
            raise CameraDisconnected(f"lost the OAK-D ({e}); check the cable and reopen the camera") from e
        if group is None:
            if not self._pipeline.isRunning():
                raise CameraDisconnected("the OAK-D pipeline stopped while waiting for a frame; reopen the camera")
            raise TimeoutError(f"no frame from the OAK-D within {timeout} s")
        return group
