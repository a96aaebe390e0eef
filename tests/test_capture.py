"""Capture of one rotation: virtual camera + simulated turntable over a real pseudo-terminal."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from drivers.camera.virtual import StereoNoise, VirtualCamera, VirtualScene, default_rig
from drivers.turntable import SimulatedTurntable, Turntable
from pipeline.synth.subject import make_subject, write_subject
from station.capture import CaptureError, CaptureSettings, capture_rotation
from station.rig import subject_scene


@pytest.fixture(scope="module")
def subject_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("subject")
    write_subject(make_subject(3, ["tshirt"]), d / "s", preview=False)
    return d / "s"


def test_station_capture_writes_a_full_rotation(subject_dir, tmp_path):
    """`station capture --camera virtual:... --turntable simulated --time-scale 3`: at least 25
    frames per turntable second over 360 degrees, every frame's angle within 0.5 degree of where
    the simulated motor really was, depth PNG16 and colour files readable.

    Time scale 3, not 10: rendering the frames takes about a minute whatever the scale (the
    virtual camera keeps its timeline when read late), while at 10 a 4 ms hiccup of the host's
    threads (the simulated firmware runs in this process) is already half a degree."""
    out = tmp_path / "rot"
    r = subprocess.run(
        [sys.executable, "-m", "station.cli", "capture", "--camera", f"virtual:{subject_dir}:1",
         "--turntable", "simulated", "--out", str(out), "--time-scale", "3"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((out / "manifest.json").read_text())
    frames = m["frames"]
    t = np.array([f["t"] for f in frames])
    a = np.array([f["angle_deg"] for f in frames])
    truth = np.array([f["truth_angle_deg"] for f in frames])
    assert a[0] < 1.0 and a[-1] > 359.0 and m["stats"]["angle_span_deg"] > 358.0
    assert len(frames) / (t[-1] - t[0]) >= 25.0
    assert np.all(np.diff(a) >= -1e-6)  # the platter only turns one way
    assert np.abs(a - truth).max() < 0.5
    assert m["stats"]["dropped_frames"] == 0 and m["warnings"] == []
    K = m["intrinsics"]
    depth = cv2.imread(str(out / frames[len(frames) // 2]["depth"]), cv2.IMREAD_UNCHANGED)
    color = cv2.imread(str(out / frames[len(frames) // 2]["color"]))
    assert depth.dtype == np.uint16 and depth.shape == (K["height"], K["width"])
    assert color.shape == (K["height"], K["width"], 3)
    # the subject is in view: depths around the camera distance (1.7 m) over a real share of the image
    near = (depth > 1200) & (depth < 2100)
    assert 0.05 < near.mean() < 0.5
    assert np.asarray(m["camera_to_turntable"]).shape == (4, 4)
    # nothing half-written is left beside it
    assert [p.name for p in tmp_path.iterdir()] == ["rot"]


def _rig(subject_dir, link, time_scale, **sim_kwargs):
    sim = SimulatedTurntable(link=str(link), time_scale=time_scale, **sim_kwargs).start()
    tt = Turntable(sim.port, time_scale=time_scale, poll_hz=50.0)
    tt.connect()
    tt.unlock()
    cam = VirtualCamera(subject_scene(subject_dir, 0), sim.position_at, fps=10, time_scale=time_scale)
    return sim, tt, cam


def test_a_stalled_motor_writes_no_rotation(subject_dir, tmp_path):
    """The motor stalls at 90 degrees: the capture fails naming the stall and where it happened,
    and no Rotation folder (nor a partial one) is left."""
    sim, tt, cam = _rig(subject_dir, tmp_path / "tt", 10.0)
    try:
        sim.inject(stall_at_deg=90.0)
        with cam, pytest.raises(CaptureError, match="did not complete the rotation.*stall"):
            capture_rotation(cam, tt, tmp_path / "rot", CaptureSettings(seconds=8.0, time_scale=10.0))
    finally:
        tt.close()
        sim.stop()
    assert not (tmp_path / "rot").exists()
    assert not any(p.name.startswith(".rot") for p in tmp_path.iterdir())


def test_a_pulled_cable_writes_no_rotation(subject_dir, tmp_path):
    """The turntable's cable is pulled mid-turn: the capture fails, nothing is written."""
    sim, tt, cam = _rig(subject_dir, tmp_path / "tt", 10.0)
    try:
        sim.inject(disconnect_at_deg=120.0, outage=1.0)
        with cam, pytest.raises(CaptureError, match="did not complete"):
            capture_rotation(cam, tt, tmp_path / "rot", CaptureSettings(seconds=8.0, time_scale=10.0))
    finally:
        tt.close()
        sim.stop()
    assert not (tmp_path / "rot").exists()


class _DroppingCamera(VirtualCamera):
    """Loses every 7th frame, as a USB camera under load does."""

    def read(self, timeout=2.0):
        frame = super().read(timeout)
        while frame.index % 7 == 3:
            frame = super().read(timeout)
        return frame


def test_dropped_frames_are_counted_and_reported(subject_dir, tmp_path):
    sim = SimulatedTurntable(link=str(tmp_path / "tt"), time_scale=10.0).start()
    tt = Turntable(sim.port, time_scale=10.0, poll_hz=50.0)
    tt.connect()
    tt.unlock()
    cam = _DroppingCamera(subject_scene(subject_dir, 0), sim.position_at, fps=10, time_scale=10.0, noise=None)
    try:
        with cam:
            m = capture_rotation(cam, tt, tmp_path / "rot", CaptureSettings(seconds=8.0, time_scale=10.0))
    finally:
        tt.close()
        sim.stop()
    n = m["stats"]["dropped_frames"]
    assert n >= 8  # about 80 frames, one in seven lost
    assert any("dropped" in w for w in m["warnings"])
    assert all(f["index"] % 7 != 3 for f in m["frames"])


def test_capture_refuses_to_overwrite(subject_dir, tmp_path):
    (tmp_path / "rot").mkdir()
    sim, tt, cam = _rig(subject_dir, tmp_path / "tt", 10.0)
    try:
        with cam, pytest.raises(FileExistsError, match="written once"):
            capture_rotation(cam, tt, tmp_path / "rot", CaptureSettings(seconds=4.0, time_scale=10.0))
    finally:
        tt.close()
        sim.stop()


def test_stereo_noise_model():
    """Depth error grows with the square of depth; grazing surfaces and out-of-range give no depth;
    depth edges get flying pixels; depth is uint16 millimetres."""
    K, pose = default_rig("portrait")
    rng = np.random.default_rng(0)
    z = np.full((K.height, K.width), 1.0, np.float32)
    z[:, K.width // 2 :] = 3.0
    cos = np.ones_like(z)
    cos[:20] = 0.1  # seen at 84 degrees
    out = VirtualScene._stereo(z.copy(), cos, K, StereoNoise(dropout=0.0, flying_prob=0.0), rng)
    near, far = out[40:, 10 : K.width // 2 - 10], out[40:, K.width // 2 + 10 : -10]
    ratio = far.std() / near.std()
    assert 6.0 < ratio < 12.0  # (3 / 1)^2 = 9
    assert (out[:20] == 0).all()
    z2 = z.copy()
    z2[:, :5] = 5.0  # beyond range
    assert (VirtualScene._stereo(z2, np.ones_like(z), K, StereoNoise(), rng)[:, :4] == 0).all()  # col 4 may fly
    fly = VirtualScene._stereo(z.copy(), np.ones_like(z), K, StereoNoise(dropout=0.0, flying_prob=1.0), rng)
    edge = fly[:, K.width // 2 - 1]
    assert ((edge > 1.3) & (edge < 2.7)).mean() > 0.9  # between the two sides
    scene = VirtualScene([])
    depth, color = scene.render(K, pose, 0.0, StereoNoise(), rng)
    assert depth.dtype == np.uint16 and color.dtype == np.uint8 and color.shape == (K.height, K.width, 3)


def test_virtual_camera_timeline_is_exact_when_read_late(subject_dir):
    """Frames are exposed on a fixed timeline and carry the platter angle of their exposure, even
    when the reader falls behind."""
    angle_of = lambda t: 10.0 * t  # noqa: E731  a platter turning at 10 degrees per host second
    cam = VirtualCamera(subject_scene(subject_dir, 0), angle_of, fps=20, time_scale=5.0, noise=None)
    with cam:
        frames = [cam.read() for _ in range(12)]
    dt = np.diff([f.t_host for f in frames])
    np.testing.assert_allclose(dt, 1 / 100, atol=1e-9)
    for f in frames:
        assert abs(f.truth["platter_angle_deg"] - 10.0 * f.t_host) < 1e-9
    assert [f.index for f in frames] == list(range(12))


def test_late_read_status_reports_do_not_bend_the_frame_angles():
    """A host too busy to read the turntable's replies at once (a render holding the interpreter
    lock) time-stamps a run of reports late.  Tried: 6 reports in a row read 60 ms after their
    '?' during the cruise of a 30 s turn at 12 deg/s; their midpoint stamps are 30 ms late
    (0.36 degree).  The frame angles stay within 0.02 degree of the true motion, where the running
    median alone (latencies unknown) is off by more."""
    from drivers.turntable import AngleSample
    from drivers.turntable.driver import RotationRecord
    from drivers.turntable.motion import Trapezoid
    from station.capture import turn_angles

    accel, feed = 60.0, 12.0 * 60.0
    profile = Trapezoid(360.0, cruise=feed / 60.0, accel=accel)
    t_poll = np.arange(0.02, profile.duration, 0.1)  # a '?' every 100 ms, host = turntable time
    late = np.zeros(len(t_poll), bool)
    late[120:126] = True
    read = np.where(late, 0.060, 0.001)
    truth = np.array([profile.position(t) for t in t_poll])  # the controller answers at once

    def record(latency_known: bool) -> RotationRecord:
        samples = tuple(
            AngleSample(float(p + r / 2), float(a), "Run", float(r) if latency_known else float("nan"))
            for p, r, a in zip(t_poll, read, truth)
        )
        return RotationRecord(commanded_deg=360.0, seconds=profile.duration, feed_deg_per_min=feed, start_angle_deg=0.0, end_angle_deg=360.0,
                              t_start=0.0, t_end=profile.duration, samples=samples, complete=True)  # fmt: skip

    t_frames = np.arange(0.0, profile.duration, 1.0 / 30.0)
    exact = np.array([profile.position(t) for t in t_frames])
    with_latency = np.abs(turn_angles(record(True), t_frames, 1.0, accel) - exact).max()
    without = np.abs(turn_angles(record(False), t_frames, 1.0, accel) - exact).max()
    print(f"max error {with_latency:.4f} deg with the latencies, {without:.4f} without")
    assert with_latency < 0.02, with_latency
    assert without > 0.1, without  # the case the latencies are for


class _SlowCamera(VirtualCamera):
    """Delivers each frame 60 ms late (a busy host): the platter stops long before the last one is read."""

    def read(self, timeout=2.0):
        import time

        time.sleep(0.06)
        return super().read(timeout)


def test_progress_is_the_turn_the_frames_read_cover(subject_dir, tmp_path):
    """The progress reports of a capture whose frames arrive late: the angle and the fraction are
    the same figure (angle = fraction x 360), never go back, stay short of the whole turn while
    frames still come, and reach it together once the last frame is in; the platter's own angle is
    reported apart (it reaches 360 first)."""
    sim = SimulatedTurntable(link=str(tmp_path / "tt"), time_scale=10.0).start()
    tt = Turntable(sim.port, time_scale=10.0, poll_hz=50.0)
    tt.connect()
    tt.unlock()
    cam = _SlowCamera(subject_scene(subject_dir, 0), sim.position_at, fps=5, time_scale=10.0, noise=None)
    reports: list[dict] = []
    try:
        with cam:
            m = capture_rotation(
                cam, tt, tmp_path / "rot", CaptureSettings(seconds=8.0, time_scale=10.0), progress=reports.append
            )
    finally:
        tt.close()
        sim.stop()
    angle, fraction, frames = (
        np.array([r[k] for r in reports], dtype=float) for k in ("angle_deg", "fraction", "frames")
    )
    assert (
        len(reports) >= 4
        and np.all(np.diff(angle) >= 0)
        and np.all(np.diff(fraction) >= 0)
        and np.all(np.diff(frames) >= 0)
    )
    np.testing.assert_allclose(angle, 360.0 * fraction, atol=1e-9)
    done = int(np.argmax(fraction >= 1.0))
    assert (
        fraction[done] == 1.0 and angle[done] == 360.0 and reports[done]["phase"] == "frames read"
    )  # the report after the last frame
    assert np.all(fraction[:done] < 1.0) and np.all(frames[done:] == frames[-1])
    assert reports[-1]["phase"] == "written" and reports[-1]["frames_kept"] == m["stats"]["frames"]
    late = [r for r in reports[:done] if r["platter_deg"] >= 359.9]
    assert late and all(r["angle_deg"] < 360.0 for r in late)  # the platter stopped while frames still came
