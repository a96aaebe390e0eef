"""Luxonis OAK-D through depthai v3: colour camera plus stereo depth aligned to colour.

The pipeline: the colour camera (CAM_A) gives RGB at the working size; the two mono cameras
(CAM_B, CAM_C) feed ``StereoDepth`` with left-right check, sub-pixel disparity and depth aligned to
CAM_A at the same size; a host ``Sync`` node pairs colour and depth by time stamp.  Intrinsics come
from the device's own calibration (EEPROM), scaled to the working size.  Time stamps are depthai's
host-synchronised ones, on the host's steady clock (CLOCK_MONOTONIC, the same as
``time.monotonic()``).

Opening never hangs: the device list is asked first (it answers at once), and the connection is
bounded by ``search_timeout`` seconds.
"""

from __future__ import annotations

import datetime
import os

import numpy as np

from drivers.camera.base import Camera, CameraDisconnected, CameraError, CameraNotFound, Intrinsics, RGBDFrame

LUXONIS_VENDOR_ID = 0x03E7

NO_DEVICE_HELP = (
    "no OAK-D camera found. Check that it is plugged into a USB 3 port (blue), that `station devices` "
    "lists it, and that this user may open it: install the udev rule "
    "(echo 'SUBSYSTEM==\"usb\", ATTRS{idVendor}==\"03e7\", MODE=\"0666\"' | sudo tee /etc/udev/rules.d/80-movidius.rules; "
    "sudo udevadm control --reload-rules && sudo udevadm trigger), then unplug and plug it back."
)


def available_devices() -> list[dict]:
    """OAK devices depthai can see (quick; an empty list when none): name, device id, state."""
    import depthai as dai

    out = []
    for info in dai.Device.getAllAvailableDevices():
        out.append({"name": info.name, "device_id": info.getDeviceId(), "state": str(info.state).split(".")[-1], "protocol": str(info.protocol).split(".")[-1]})
    return out


def intrinsics_from_calibration(calib, width: int, height: int) -> Intrinsics:
    """Colour-camera intrinsics at ``width`` x ``height`` from a ``dai.CalibrationHandler``."""
    import depthai as dai

    try:
        K = np.asarray(calib.getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, width, height), dtype=np.float64)
    except RuntimeError as e:
        raise CameraError(f"the camera's calibration has no colour intrinsics ({e}); recalibrate it with Luxonis' tools") from e
    return Intrinsics(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


class OakD(Camera):
    """An OAK-D (or OAK-D Pro / Lite / W) streaming aligned RGBD.

    Args:
        device_id: the device to open (``station devices`` lists ids); None = the first found.
        size: (width, height) of the colour and depth images; (640, 400) by default.
        fps: frame rate.
        search_timeout: seconds to wait for the device.
    """

    def __init__(self, device_id: str | None = None, size: tuple[int, int] = (640, 400), fps: float = 30.0, search_timeout: float = 5.0):
        self.device_id = device_id
        self.size = size
        self.fps = fps
        self.search_timeout = search_timeout
        self._pipeline = None
        self._queue = None
        self._K: Intrinsics | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        if self._K is None:
            raise CameraError("open the camera first: its intrinsics come from the device")
        return self._K

    def open(self) -> None:
        import depthai as dai

        if self._pipeline is not None:
            return
        found = available_devices()
        if not found:
            raise CameraNotFound(NO_DEVICE_HELP)
        if self.device_id is not None and self.device_id not in {d["device_id"] for d in found}:
            raise CameraNotFound(f"no OAK device {self.device_id}; attached: {', '.join(d['device_id'] for d in found)}")
        os.environ.setdefault("DEPTHAI_SEARCH_TIMEOUT", str(int(self.search_timeout * 1000)))
        try:
            device = dai.Device(dai.DeviceInfo(self.device_id)) if self.device_id else dai.Device()
        except RuntimeError as e:
            raise CameraNotFound(f"could not open the OAK-D: {e}. {NO_DEVICE_HELP}") from e
        w, h = self.size
        self._K = intrinsics_from_calibration(device.readCalibration(), w, h)
        p = dai.Pipeline(device)
        color = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
        left = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
        right = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
        stereo = p.create(dai.node.StereoDepth)
        left.requestOutput((w, h), fps=self.fps).link(stereo.left)
        right.requestOutput((w, h), fps=self.fps).link(stereo.right)
        stereo.setDepthAlign(dai.CameraBoardSocket.CAM_A)
        stereo.setOutputSize(w, h)
        stereo.setLeftRightCheck(True)
        stereo.setSubpixel(True)
        sync = p.create(dai.node.Sync)
        sync.setRunOnHost(True)
        color.requestOutput((w, h), dai.ImgFrame.Type.RGB888i, fps=self.fps).link(sync.inputs["color"])
        stereo.depth.link(sync.inputs["depth"])
        self._queue = sync.out.createOutputQueue(maxSize=8, blocking=False)
        p.start()
        self._pipeline = p

    def close(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            finally:
                self._pipeline = None
                self._queue = None

    def read(self, timeout: float = 2.0) -> RGBDFrame:
        if self._pipeline is None:
            raise CameraError("the OAK-D is not open")
        if not self._pipeline.isRunning():
            raise CameraDisconnected("the OAK-D pipeline stopped (cable pulled or device reset); reopen the camera")
        try:
            group = self._queue.get(datetime.timedelta(seconds=timeout))
        except RuntimeError as e:
            raise CameraDisconnected(f"lost the OAK-D: {e}") from e
        if group is None:
            raise TimeoutError(f"no frame from the OAK-D within {timeout} s")
        color, depth = group["color"], group["depth"]
        w, h = self.size
        return RGBDFrame(
            index=int(color.getSequenceNum()),
            t_host=color.getTimestamp().total_seconds(),
            depth=np.asarray(depth.getFrame(), dtype=np.uint16).reshape(h, w),
            color=np.asarray(color.getFrame(), dtype=np.uint8).reshape(h, w, 3),  # RGB888i: interleaved RGB
            t_device=color.getTimestampDevice().total_seconds(),
        )
