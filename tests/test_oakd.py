"""The OAK-D driver as far as depthai 3.12 goes without a device.

Everything here uses real depthai objects built on the host: ``ImgFrame``, ``MessageGroup``,
``StereoDepthConfig``, ``CalibrationHandler``, ``DeviceInfo``, a host-only ``Pipeline`` running the
driver's own ``Sync`` node.  The one stand-in is at the device boundary: a ``ThreadedHostNode`` with
two outputs in place of the cameras and stereo, through which the tests send real frames.  What only
hardware shows is in docs/oakd.md.
"""

from __future__ import annotations

import datetime
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import depthai as dai  # noqa: E402  (the oakd extra is part of the test install)

from drivers.camera.base import CameraDisconnected, CameraError, CameraNotFound, Intrinsics  # noqa: E402
from drivers.camera.oakd import (  # noqa: E402
    NO_DEVICE_HELP,
    OakD,
    OakDSettings,
    available_devices,
    build_host_side,
    build_pipeline,
    check_intrinsics,
    choose_device,
    color_image,
    configure_stereo,
    depth_image,
    describe_device,
    group_frames,
    intrinsics_from_calibration,
    list_devices,
    usb_speed_warning,
)

W, H = 8, 5
SMALL = OakDSettings(size=(W, H), fps=30.0)
K_SMALL = Intrinsics(W, H, 6.0, 6.0, 3.5, 2.0)
REPO = Path(__file__).resolve().parents[1]


def rgb_pattern() -> np.ndarray:
    """(H, W, 3) uint8 with R = 10 x + y, G = 100 + x, B = 200 + y: every pixel and channel distinct."""
    y, x = np.mgrid[0:H, 0:W]
    return np.stack([10 * x + y, 100 + x, 200 + y], axis=-1).astype(np.uint8)


def depth_pattern() -> np.ndarray:
    """(H, W) uint16 mm: 1000 + 10 x + y, and 0 (no measurement) at the top-left pixel."""
    y, x = np.mgrid[0:H, 0:W]
    d = (1000 + 10 * x + y).astype(np.uint16)
    d[0, 0] = 0
    return d


def img_frame(kind, array: np.ndarray, t: float = 1000.0, seq: int = 0, exposure_us: int = 0, K=None) -> dai.ImgFrame:
    """A real ``dai.ImgFrame`` as the device sends it: type, size, pixels, host and device time
    stamps (end of exposure; the device clock 900 s behind), sequence number, exposure, transform."""
    f = dai.ImgFrame()
    f.setType(kind)
    f.setWidth(array.shape[1])
    f.setHeight(array.shape[0])
    f.setFrame(array)
    f.setSequenceNum(seq)
    f.setTimestamp(datetime.timedelta(seconds=t))
    f.setTimestampDevice(datetime.timedelta(seconds=t - 900.0))
    cam = f.cam
    cam.exposureTimeUs = exposure_us
    f.cam = cam
    if K is not None:
        f.setTransformation(dai.ImgTransformation(array.shape[1], array.shape[0], K))
    return f


def pair(t: float, seq: int, dt_depth: float = 0.002, exposure_us: int = 10_000):
    return (
        img_frame(dai.ImgFrame.Type.RGB888i, rgb_pattern(), t, seq, exposure_us),
        img_frame(dai.ImgFrame.Type.RAW16, depth_pattern(), t + dt_depth, seq + 3, 4_000),
    )


class DeviceStandIn(dai.node.ThreadedHostNode):
    """In place of the cameras and stereo (which need a device): outputs named as the driver's
    colour and depth, through which the test sends real frames."""

    def __init__(self):
        super().__init__()
        self.color = self.createOutput("color")
        self.depth = self.createOutput("depth")

    def run(self):
        while self.isRunning():
            time.sleep(0.005)


@pytest.fixture
def host_stream():
    """An OakD streaming from a started host-only pipeline: the stand-in, then the driver's own
    host side (``build_host_side``).  Yields (camera, stand-in, sync node, queue, pipeline)."""
    p = dai.Pipeline(False)
    standin = p.create(DeviceStandIn)
    sync, queue = build_host_side(p, standin.color, standin.depth, SMALL)
    p.start()
    cam = OakD(settings=SMALL)
    cam.attach(p, queue, K_SMALL)
    try:
        yield cam, standin, sync, queue, p
    finally:
        cam.close()
        p.stop()
        p.wait()


# --- settings and pipeline structure ------------------------------------------------------------


def test_settings_defaults_validation_and_the_public_constructor():
    s = OakDSettings()
    assert (s.size, s.fps, s.preset, s.left_right_check, s.subpixel, s.temporal_filter) == (
        (640, 400),
        30.0,
        "DEFAULT",
        True,
        True,
        False,
    )
    assert s.preset_mode == dai.node.StereoDepth.PresetMode.DEFAULT
    assert OakDSettings(preset="HIGH_DETAIL").preset_mode == dai.node.StereoDepth.PresetMode.HIGH_DETAIL
    assert s.sync_threshold == datetime.timedelta(microseconds=16_667)
    with pytest.raises(ValueError, match="HIGH_DETAIL"):
        OakDSettings(preset="SHARP")
    for bad in ({"fps": 0}, {"size": (640, 0)}, {"size": (640.5, 400)}, {"queue_size": 0}):
        with pytest.raises(ValueError):
            OakDSettings(**bad)
    cam = OakD(device_id="18443010C1A2B3C4D5", fps=15)  # as station/rig.py makes it
    assert (cam.device_id, cam.settings.size, cam.settings.fps, cam.size, cam.fps) == (
        "18443010C1A2B3C4D5",
        (640, 400),
        15.0,
        (640, 400),
        15.0,
    )


def test_stereo_settings_override_what_the_preset_set():
    """``configure_stereo`` on a real StereoDepthConfig holding what depthai's DEFAULT preset sets
    (depthai-core StereoDepth.cpp: decimation 2, temporal filter on), read back with its getters."""
    cfg = dai.StereoDepthConfig()
    cfg.setLeftRightCheck(False).setSubpixel(False).setDepthUnit(dai.LengthUnit.METER)
    cfg.postProcessing.decimationFilter.decimationFactor = 2
    cfg.postProcessing.temporalFilter.enable = True
    assert configure_stereo(cfg, OakDSettings()) is cfg
    assert cfg.getLeftRightCheck() is True and cfg.getSubpixel() is True
    assert cfg.getDepthUnit() == dai.LengthUnit.MILLIMETER
    assert cfg.postProcessing.decimationFilter.decimationFactor == 1
    assert cfg.postProcessing.temporalFilter.enable is False
    configure_stereo(cfg, OakDSettings(left_right_check=False, subpixel=False, temporal_filter=True))
    assert (cfg.getLeftRightCheck(), cfg.getSubpixel(), cfg.postProcessing.temporalFilter.enable) == (
        False,
        False,
        True,
    )


def test_device_nodes_are_refused_without_a_device():
    """What depthai 3.12 cannot do offline, kept as a fact: the cameras and stereo of
    ``build_pipeline`` need a pipeline with a device."""
    with pytest.raises(RuntimeError, match="host only"):
        build_pipeline(dai.Pipeline(False), OakDSettings())


def test_host_side_structure_read_back_from_depthai():
    p = dai.Pipeline(False)
    standin = p.create(DeviceStandIn)
    sync, queue = build_host_side(p, standin.color, standin.depth, OakDSettings(fps=25.0, queue_size=5))
    assert sorted(n.getName() for n in p.getAllNodes()) == ["DeviceStandIn", "Sync"]
    links = {(c.outputId, c.outputName, c.inputId, c.inputGroup, c.inputName) for c in p.getConnections()}
    assert links == {
        (standin.id, "color", sync.id, "inputs", "color"),
        (standin.id, "depth", sync.id, "inputs", "depth"),
    }
    assert sync.runOnHost() is True
    assert sync.getSyncThreshold() == datetime.timedelta(milliseconds=20)
    assert sync.getSyncAttempts() == -1  # only pairs within the threshold are sent
    assert p.getStopOnDeviceLoss() is True
    assert (queue.getMaxSize(), queue.getBlocking()) == (5, False)


# --- streaming through the real host Sync -------------------------------------------------------


def test_frames_through_the_real_sync_exact_values(host_stream):
    cam, standin, _, _, _ = host_stream
    for t, seq in ((1000.25, 41), (1000.35, 43)):  # seq 42 was dropped
        color, depth = pair(t, seq)
        standin.color.send(color)
        standin.depth.send(depth)
    first, second = cam.read(timeout=2.0), cam.read(timeout=2.0)
    assert (first.index, second.index) == (0, 2)
    assert first.t_host == pytest.approx(1000.245, abs=1e-9)  # end of exposure 1000.25 - 10 ms / 2
    assert second.t_host == pytest.approx(1000.345, abs=1e-9)
    assert first.t_device == pytest.approx(100.245, abs=1e-9)
    assert first.color.dtype == np.uint8 and first.color.shape == (H, W, 3)
    np.testing.assert_array_equal(first.color, rgb_pattern())
    assert tuple(first.color[2, 3]) == (32, 103, 202)  # R, G, B of x = 3, y = 2
    assert first.depth.dtype == np.uint16 and first.depth.shape == (H, W)
    np.testing.assert_array_equal(first.depth, depth_pattern())
    assert (first.depth[0, 0], first.depth[4, 7]) == (0, 1074)
    assert cam.intrinsics == K_SMALL


def test_colour_and_depth_too_far_apart_are_not_paired(host_stream):
    cam, standin, _, _, _ = host_stream
    color, depth = pair(2000.0, 0, dt_depth=0.040)  # 40 ms apart at 30 fps: beyond half a period
    standin.color.send(color)
    standin.depth.send(depth)
    with pytest.raises(TimeoutError):
        cam.read(timeout=0.3)
    color, depth = pair(2000.1, 3, dt_depth=0.010)
    standin.color.send(color)
    standin.depth.send(depth)
    assert cam.read(timeout=2.0).t_host == pytest.approx(2000.095, abs=1e-9)


def test_disconnect_while_reading_raises_camera_disconnected(host_stream):
    """The queue raising mid-read (as when depthai closes it on device loss) and a stopped pipeline."""
    cam, _, _, queue, p = host_stream
    threading.Timer(0.2, queue.close).start()
    t = time.monotonic()
    with pytest.raises(CameraDisconnected, match="lost the OAK-D"):
        cam.read(timeout=5.0)
    assert time.monotonic() - t < 2.0
    p.stop()
    p.wait()
    with pytest.raises(CameraDisconnected, match="stopped"):
        cam.read(timeout=1.0)


def test_open_close_lifecycle_errors():
    cam = OakD()
    with pytest.raises(CameraError, match="open the camera first"):
        cam.intrinsics
    with pytest.raises(CameraError, match="not open"):
        cam.read(timeout=0.1)
    cam.close()
    cam.close()


def test_first_frame_intrinsics_must_agree_with_the_calibration(host_stream):
    cam, standin, _, _, _ = host_stream
    K_off = [[6.0, 0.0, 3.5 + 4.0], [0.0, 6.0, 2.0], [0.0, 0.0, 1.0]]  # principal point 4 px off
    color = img_frame(dai.ImgFrame.Type.RGB888i, rgb_pattern(), 3000.0, 7, K=K_off)
    standin.color.send(color)
    standin.depth.send(img_frame(dai.ImgFrame.Type.RAW16, depth_pattern(), 3000.0, 9))
    with pytest.raises(CameraError, match="4.0 px"):
        cam.read(timeout=2.0)
    K_same = [[6.0, 0.0, 3.5 + 0.4], [0.0, 6.0, 2.0], [0.0, 0.0, 1.0]]
    check_intrinsics(img_frame(dai.ImgFrame.Type.RGB888i, rgb_pattern(), K=K_same), K_SMALL)
    check_intrinsics(
        img_frame(dai.ImgFrame.Type.RGB888i, rgb_pattern()), K_SMALL
    )  # no transformation: nothing to check


# --- frame conversion ---------------------------------------------------------------------------


def test_colour_orders_become_rgb():
    rgb = rgb_pattern()
    np.testing.assert_array_equal(color_image(img_frame(dai.ImgFrame.Type.RGB888i, rgb), (W, H)), rgb)
    np.testing.assert_array_equal(color_image(img_frame(dai.ImgFrame.Type.BGR888i, rgb[..., ::-1].copy()), (W, H)), rgb)
    planar = dai.ImgFrame()
    planar.setType(dai.ImgFrame.Type.RGB888p)
    planar.setWidth(W)
    planar.setHeight(H)
    planar.setData(np.ascontiguousarray(rgb.transpose(2, 0, 1)).ravel())
    out = color_image(planar, (W, H))
    np.testing.assert_array_equal(out, rgb)
    assert out.flags.c_contiguous and out.dtype == np.uint8
    gray = dai.ImgFrame()
    gray.setType(dai.ImgFrame.Type.GRAY8)
    gray.setWidth(W)
    gray.setHeight(H)
    gray.setData(np.full(W * H, 7, np.uint8))
    with pytest.raises(CameraError, match="GRAY8"):
        color_image(gray, (W, H))
    with pytest.raises(CameraError, match="colour of 8x5.*expected colour of 16x10"):
        color_image(img_frame(dai.ImgFrame.Type.RGB888i, rgb), (16, 10))


def test_depth_of_the_wrong_type_or_size_is_a_clear_error():
    np.testing.assert_array_equal(
        depth_image(img_frame(dai.ImgFrame.Type.RAW16, depth_pattern()), (W, H)), depth_pattern()
    )
    half = img_frame(dai.ImgFrame.Type.RAW16, np.full((H * 2, W * 2), 1500, np.uint16))
    with pytest.raises(CameraError, match="depth of 16x10 .*expected RAW16 depth .*8x5"):
        depth_image(half, (W, H))
    disparity = img_frame(dai.ImgFrame.Type.RAW8, np.zeros((H, W), np.uint8))
    with pytest.raises(CameraError, match="RAW8.*disparity"):
        depth_image(disparity, (W, H))
    group = dai.MessageGroup()
    group["color"] = img_frame(dai.ImgFrame.Type.RGB888i, rgb_pattern())
    with pytest.raises(CameraError, match=r"\['color'\]"):
        group_frames(group)


def test_depthai_host_time_is_time_monotonic():
    """depthai's host-synchronised time stamps are on its ``Clock``: the host's steady clock,
    ``time.monotonic()``; a message made now is stamped now."""
    before = time.monotonic()
    now = dai.Clock.now().total_seconds()
    fresh = dai.ImgFrame().getTimestamp().total_seconds()
    after = time.monotonic()
    assert before - 1e-6 <= now <= fresh <= after + 1e-6


# --- calibration --------------------------------------------------------------------------------


def test_intrinsics_from_an_eeprom_json_file(tmp_path):
    """A calibration as the device's EEPROM dump stores it (JSON file), 1920x1080 colour, read back
    at 640x400: scaled by 400/1080 and centre-cropped in width, as the camera crops."""
    calib = dai.CalibrationHandler()
    calib.setCameraIntrinsics(
        dai.CameraBoardSocket.CAM_A, [[1500.0, 0.0, 950.0], [0.0, 1500.0, 530.0], [0.0, 0.0, 1.0]], 1920, 1080
    )
    path = tmp_path / "eeprom.json"
    assert calib.eepromToJsonFile(path)
    for handler in (dai.CalibrationHandler(path), dai.CalibrationHandler.fromJson(calib.eepromToJson())):
        K = intrinsics_from_calibration(handler, 640, 400)
        s = 400 / 1080
        assert (K.width, K.height) == (640, 400)
        assert K.fx == pytest.approx(1500 * s, abs=1e-3) and K.fy == pytest.approx(1500 * s, abs=1e-3)
        assert K.cx == pytest.approx(950 * s - (1920 * s - 640) / 2, abs=1e-3)
        assert K.cy == pytest.approx(530 * s, abs=1e-3)


def test_calibration_without_colour_intrinsics_is_a_camera_error():
    mono_only = dai.CalibrationHandler()
    mono_only.setCameraIntrinsics(
        dai.CameraBoardSocket.CAM_B, [[800.0, 0.0, 640.0], [0.0, 800.0, 400.0], [0.0, 0.0, 1.0]], 1280, 800
    )
    for calib in (dai.CalibrationHandler(), mono_only):
        with pytest.raises(CameraError, match="no colour intrinsics.*recalibrate"):
            intrinsics_from_calibration(calib, 640, 400)


# --- discovery, connection and their errors -----------------------------------------------------


def device_info(device_id: str, name: str, state) -> dai.DeviceInfo:
    info = dai.DeviceInfo(device_id)
    info.name = name
    info.state = state
    info.protocol = dai.XLinkProtocol.X_LINK_USB_VSC
    return info


FREE = dai.XLinkDeviceState.X_LINK_UNBOOTED
BOOTED = dai.XLinkDeviceState.X_LINK_BOOTED


def test_choose_device_by_id_or_name_and_its_errors():
    a = device_info("18443010A1A1A1A1A1", "1.3", BOOTED)
    b = device_info("18443010B2B2B2B2B2", "1.4.2", FREE)
    assert describe_device(b) == {
        "name": "1.4.2",
        "device_id": "18443010B2B2B2B2B2",
        "state": "X_LINK_UNBOOTED",
        "protocol": "X_LINK_USB_VSC",
    }
    assert choose_device(None, [a, b]) is b  # the first free one
    assert choose_device("18443010B2B2B2B2B2", [a, b]) is b
    assert choose_device("1.4.2", [a, b]) is b
    with pytest.raises(CameraNotFound) as e:
        choose_device(None, [])
    assert str(e.value) == NO_DEVICE_HELP and "udev" in NO_DEVICE_HELP and "USB 3" in NO_DEVICE_HELP
    with pytest.raises(CameraNotFound, match="looked for OAK device '1844301099'.*udev"):
        choose_device("1844301099", [])
    with pytest.raises(CameraNotFound) as e:
        choose_device("1844301099", [a, b])
    assert str(e.value) == (
        "no OAK device '1844301099'; attached: 18443010A1A1A1A1A1 at 1.3 (X_LINK_BOOTED); "
        "18443010B2B2B2B2B2 at 1.4.2 (X_LINK_UNBOOTED). Use one of these ids (`station devices` lists them)"
    )
    with pytest.raises(CameraError, match="18443010A1A1A1A1A1 is in use by another program") as e:
        choose_device("1.3", [a, b])
    assert not isinstance(e.value, CameraNotFound)


def test_discovery_on_this_host_is_quick_and_well_formed():
    t = time.monotonic()
    found = available_devices()
    assert time.monotonic() - t < 5.0
    assert all(set(d) == {"name", "device_id", "state", "protocol"} for d in found)
    assert [d["device_id"] for d in found] == [i.getDeviceId() for i in list_devices()]


def test_open_a_missing_device_fails_quickly_naming_it():
    t = time.monotonic()
    with pytest.raises(CameraNotFound, match="'0000NOTADEVICE0000'") as e:
        OakD(device_id="0000NOTADEVICE0000", search_timeout=0.3).open()
    assert time.monotonic() - t < 5.0
    if not list_devices():  # nothing attached, as on CI: the message carries the fix
        assert "udev" in str(e.value) and "USB 3" in str(e.value)


def test_connect_gives_up_after_the_search_timeout():
    """A device listed, then gone (unplugged, or taken) when connecting: a real ``dai.Device``
    waits the search time the driver sets and fails.  In a fresh process, as depthai reads the
    time-out once per process."""
    code = (
        "import time, depthai as dai\n"
        "from drivers.camera.oakd import connect\n"
        "t = time.monotonic()\n"
        "try:\n"
        "    connect(dai.DeviceInfo('0000NOTADEVICE0000'), 0.3)\n"
        "except Exception as e:\n"
        "    print('RESULT', type(e).__name__, round(time.monotonic() - t, 2), e)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "DEPTHAI_SEARCH_TIMEOUT"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    result = [line for line in r.stdout.splitlines() if line.startswith("RESULT ")]  # depthai logs to stdout too
    assert result, r.stdout
    kind, seconds, message = result[-1].split(" ", 3)[1:]
    assert kind == "CameraNotFound"
    assert float(seconds) < 3.0
    assert "could not open OAK device 0000NOTADEVICE0000 within 0.3 s" in message and "udev" in message


def test_usb2_link_warns_with_the_bandwidth():
    s = OakDSettings()
    warning = usb_speed_warning(dai.UsbSpeed.HIGH, s)
    assert "USB HIGH speed" in warning and "need 38 MB/s" in warning and "USB 3 port" in warning
    assert usb_speed_warning(dai.UsbSpeed.SUPER, s) is None
    assert usb_speed_warning(dai.UsbSpeed.SUPER_PLUS, s) is None
    assert usb_speed_warning(dai.UsbSpeed.UNKNOWN, s) is None  # PoE models: not a USB link
