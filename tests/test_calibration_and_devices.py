"""Turntable-axis calibration against a known virtual axis; the OAK-D driver as far as it goes
without hardware; device discovery."""

import json
import subprocess
import sys

import numpy as np
import pytest

from drivers.camera.base import CameraNotFound, Intrinsics
from drivers.camera.virtual import CharucoTarget, VirtualCamera, VirtualScene, default_rig
from drivers.turntable import SimulatedTurntable, Turntable
from pipeline.calibration import AxisCalibration, BoardSpec, axis_from_poses
from station.calibrate import CalibrationError, calibrate_axis, load_calibration, save_calibration

# The targets.  Measured on this rig with the joint fit (see the README): direction
# 0.015-0.07 degree, centre 0.13-0.37 mm over 12 board placements and noise draws.
AXIS_DIRECTION_DEG = 0.1
AXIS_CENTRE_MM = 1.0


def _true_axis(mount="portrait"):
    _, pose = default_rig(mount)
    R, t = pose[:3, :3], pose[:3, 3]
    return R.T @ np.array([0.0, 1.0, 0.0]), R.T @ (-t)  # axis direction, platter centre (camera frame)


def test_calibration_recovers_the_virtual_axis(tmp_path):
    """The simulated turntable turns a virtual ChArUco board through -60..60 degrees; the recovered
    axis matches the virtual camera's known pose, and the stored file reads back."""
    sim = SimulatedTurntable(link=str(tmp_path / "tt"), time_scale=10.0).start()
    tt = Turntable(sim.port, time_scale=10.0, poll_hz=50.0)
    try:
        tt.connect()
        tt.unlock()
        cam = VirtualCamera(
            VirtualScene([], board=CharucoTarget(BoardSpec())),
            sim.position_at,
            fps=30,
            time_scale=10.0,
            supersample=3,
            seed=4,
        )
        with cam:
            cal = calibrate_axis(cam, tt)
        end = sim.position_deg()
    finally:
        tt.close()
        sim.stop()
    direction, centre = _true_axis()
    angle_err = np.degrees(np.arccos(np.clip(cal.direction @ direction, -1, 1)))
    centre_err = np.linalg.norm(cal.centre - centre) * 1000
    print(f"axis direction error {angle_err:.3f} deg, centre error {centre_err:.2f} mm, {cal.views} views")
    assert angle_err < AXIS_DIRECTION_DEG
    assert centre_err < AXIS_CENTRE_MM
    assert cal.views >= 18
    assert abs(end) < 0.01  # the platter was turned back
    # The turntable frame it implies puts the camera in front (+Z) and up the axis (+Y).
    T = cal.camera_to_turntable()
    cam_in_tt = T[:3, 3]
    assert cam_in_tt[2] > 1.5 and abs(cam_in_tt[0]) < 0.01 and 0.9 < cam_in_tt[1] < 1.1
    doc = save_calibration(cal, tmp_path / "axis.json")
    back, doc2 = load_calibration(tmp_path / "axis.json")
    np.testing.assert_allclose(back.direction, cal.direction)
    assert doc2["created"] == doc["created"]


def test_calibration_without_the_board_says_what_to_do(tmp_path):
    """No board on the platter: a clear error about placing it, and the platter is turned back."""
    sim = SimulatedTurntable(link=str(tmp_path / "tt"), time_scale=20.0).start()
    tt = Turntable(sim.port, time_scale=20.0, poll_hz=50.0)
    try:
        tt.connect()
        tt.unlock()
        with VirtualCamera(VirtualScene([]), sim.position_at, fps=10, time_scale=20.0) as cam:
            with pytest.raises(CalibrationError, match="stand it upright"):
                calibrate_axis(cam, tt, angles_deg=(-20, 0, 20))
        assert abs(sim.position_deg()) < 0.01
    finally:
        tt.close()
        sim.stop()


def test_axis_from_poses_is_exact_on_exact_poses():
    """Synthetic board poses turned about a known axis give that axis back to round-off."""
    rng = np.random.default_rng(0)
    w = rng.normal(size=3)
    w /= np.linalg.norm(w)
    c = np.array([0.1, 0.9, 1.7])
    spec = BoardSpec()

    def rot(axis, a):
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K

    R0 = rot(np.array([1.0, 0, 0]), 0.3)
    t0 = c + np.array([0.05, -0.4, 0.1])
    from pipeline.calibration import BoardPose

    poses = []
    for a in np.radians([-40, -20, 0, 20, 40]):
        Ra = rot(w, a)
        poses.append(BoardPose(Ra @ R0, Ra @ (t0 - c) + c, 0.0, 12))
    cal = axis_from_poses(poses, spec)
    assert abs(abs(cal.direction @ w) - 1) < 1e-9
    d = cal.centre - c
    assert np.linalg.norm(d - (d @ w) * w) < 1e-9  # on the axis
    with pytest.raises(ValueError, match="3 or more"):
        axis_from_poses(poses[:2], spec)
    assert isinstance(AxisCalibration.from_dict(cal.to_dict()), AxisCalibration)


@pytest.mark.parametrize("seed", [12])
def test_joint_fit_beats_the_pairwise_estimate_on_a_placed_board(seed):
    """The board somewhere on the platter (offset and yaw drawn), rendered with the stereo noise at
    -60..60 degrees: the joint fit of all corners and depth planes (``refine_axis``) recovers the
    axis within the targets, and no worse than the pairwise estimate it starts from.  The same
    fit with a wrong platter angle list (a turntable that turned 10 % less than it said) is
    refused by the residual, not silently accepted."""
    from drivers.camera.virtual import StereoNoise
    from pipeline.calibration import detect_board, refine_axis, refine_with_depth

    rng = np.random.default_rng(seed)
    spec = BoardSpec()
    scene = VirtualScene(
        [],
        board=CharucoTarget(
            BoardSpec(), offset=(rng.uniform(-0.05, 0.05), rng.uniform(0.05, 0.25)), yaw_deg=rng.uniform(-15, 15)
        ),
    )
    K, pose = default_rig()
    poses, seen = [], []
    for a in range(-60, 61, 5):
        depth, color = scene.render(K, pose, a, StereoNoise(), rng, supersample=3)
        p = detect_board(color, K.matrix, spec)
        if p is not None:
            poses.append(refine_with_depth(p, depth, K.matrix, spec))
            seen.append(a)
    assert len(poses) >= 18
    direction, centre = _true_axis()
    pairwise = axis_from_poses(poses, spec)
    joint = refine_axis(poses, seen, K.matrix, spec, pairwise)

    def errors(cal):
        return np.degrees(np.arccos(np.clip(cal.direction @ direction, -1, 1))), np.linalg.norm(
            cal.centre - centre
        ) * 1000

    (a0, c0), (a1, c1) = errors(pairwise), errors(joint)
    print(f"pairwise {a0:.3f} deg {c0:.2f} mm; joint {a1:.3f} deg {c1:.2f} mm; residual {joint.residual_mm:.3f} mm")
    assert a1 < AXIS_DIRECTION_DEG and c1 < AXIS_CENTRE_MM
    assert c1 <= c0 + 0.05
    wrong = refine_axis(poses, [0.9 * a for a in seen], K.matrix, spec, pairwise)
    assert wrong.residual_mm > 3 * joint.residual_mm


def test_oakd_absent_gives_a_clear_error_quickly():
    """With no OAK-D attached, opening fails at once with the fix (udev rule, USB 3 port)."""
    pytest.importorskip("depthai")
    from drivers.camera.oakd import OakD, available_devices

    if available_devices():
        pytest.skip("an OAK device is attached: the absent-device path cannot be tried")
    import time

    t = time.monotonic()
    with pytest.raises(CameraNotFound, match="udev"):
        OakD(search_timeout=1.0).open()
    assert time.monotonic() - t < 5.0


def test_oakd_intrinsics_from_a_calibration_handler():
    """Intrinsics are read from the device calibration (here an offline CalibrationHandler, as
    read from the EEPROM) and scaled to the working size."""
    dai = pytest.importorskip("depthai")
    from drivers.camera.oakd import intrinsics_from_calibration

    calib = dai.CalibrationHandler()
    K = [[1000.0, 0.0, 640.0], [0.0, 1000.0, 400.0], [0.0, 0.0, 1.0]]
    calib.setCameraIntrinsics(dai.CameraBoardSocket.CAM_A, K, 1280, 800)
    intr = intrinsics_from_calibration(calib, 640, 400)
    assert intr == Intrinsics(640, 400, 500.0, 500.0, intr.cx, intr.cy)
    assert abs(intr.cx - 320) < 1 and abs(intr.cy - 200) < 1


@pytest.mark.hardware
def test_oakd_streams_aligned_rgbd():
    """Runs only when `station devices` finds a camera: a few aligned RGBD frames with time stamps."""
    pytest.importorskip("depthai")
    from drivers.camera.oakd import OakD, available_devices

    if not available_devices():
        pytest.skip("no OAK-D attached")
    with OakD() as cam:
        frames = [cam.read(timeout=5.0) for _ in range(10)]
    assert all(f.depth.shape == f.color.shape[:2] for f in frames)
    assert np.all(np.diff([f.t_host for f in frames]) > 0)
    assert any((f.depth > 0).mean() > 0.2 for f in frames)


def test_station_devices_lists_what_is_missing_with_the_fix():
    r = subprocess.run([sys.executable, "-m", "station.cli", "devices"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    camera = [line for line in lines if " camera " in line]
    turntable = [line for line in lines if " turntable " in line]
    assert camera and turntable
    if any(line.startswith("MISSING camera") for line in lines):
        assert "fix:" in r.stdout and "virtual" in r.stdout


def test_station_calibrate_cli(tmp_path):
    out = tmp_path / "axis.json"
    r = subprocess.run(
        [sys.executable, "-m", "station.cli", "calibrate", "--camera", "virtual:board", "--turntable", "simulated", "--time-scale", "10", "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["kind"] == "layerscan.axis_calibration" and doc["views"] >= 18
    assert "stored in" in r.stdout
