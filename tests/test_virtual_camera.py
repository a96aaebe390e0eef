"""The virtual camera as a device of its own: each frame rendered at the platter angle of its own
exposure time, in a render process apart from the capture, which fails loudly when it dies."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from drivers.camera.base import CameraDisconnected
from drivers.camera.virtual import VirtualCamera, default_rig
from pipeline.synth.subject import make_subject, write_subject
from station.rig import subject_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("vcam") / "s"
    write_subject(make_subject(2, []), d, preview=False)
    return subject_scene(d, 0)


class _LateReports:
    """An angle source like a real turntable driver's: the angle at time t (20 deg/s) becomes
    known only ``delay`` s after t, when the next status report has come in."""

    def __init__(self, delay: float):
        self.delay = delay
        self.asked_early = 0

    def angle(self, t: float) -> float:
        return 20.0 * (t - self.t0)

    def __call__(self, t: float) -> float | None:
        if time.monotonic() < t + self.delay:
            self.asked_early += 1
            return None
        return self.angle(t)


@pytest.mark.parametrize("separate_process", [True, False])
def test_each_frame_is_rendered_at_its_own_exposure_angle(scene, separate_process):
    """With the angle known only 0.15 s after each exposure (a 10 Hz status poll), every frame's
    image is the scene rendered at the angle of its own exposure time, not the latest one known:
    the depth equals a direct render at that angle (exact depth, no noise), and the frame's
    recorded angle is that angle.  Tried in the render process and in the reading thread."""
    source = _LateReports(delay=0.15)
    source.t0 = time.monotonic()
    cam = VirtualCamera(scene, source, fps=10.0, noise=None, separate_process=separate_process)
    K, pose = default_rig()
    with cam:
        frames = [cam.read(timeout=10.0) for _ in range(6)]
    assert source.asked_early > 0  # the camera did have to wait for the angles
    assert cam.late_angles == 0
    for f in frames:
        want = source.angle(f.t_host)
        assert f.truth["platter_angle_deg"] == pytest.approx(want, abs=1e-9)
        depth, _ = scene.render(K, pose, want, None)
        assert np.array_equal(f.depth, depth)
    assert [f.index for f in frames] == list(range(frames[0].index, frames[0].index + 6))
    assert len({round(f.truth["platter_angle_deg"], 3) for f in frames}) == 6  # the platter turned between them


def test_a_dead_render_process_is_a_disconnect_not_a_hang(scene):
    """Tried: kill -9 the camera's render process while streaming.  The next read raises
    CameraDisconnected (not a TimeoutError, not a hang)."""
    cam = VirtualCamera(scene, lambda t: 0.0, fps=30.0)
    with cam:
        cam.read(timeout=10.0)
        os.kill(cam._renderer._proc.pid, signal.SIGKILL)
        cam._renderer._proc.wait(5.0)
        with pytest.raises(CameraDisconnected, match="render process"):
            for _ in range(10):
                cam.read(timeout=5.0)


def test_the_drivers_depend_on_no_pipeline_code():
    """drivers/ import nothing from pipeline/ (the station injects scenes and boards), and the
    camera's platter rotation is the pipeline's convention (R_y, right-handed)."""
    import ast
    from pathlib import Path

    from drivers.camera import virtual
    from pipeline.formats.rotation import platter_rotation

    root = Path(virtual.__file__).resolve().parents[1]
    offenders = []
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            offenders += [f"{path.relative_to(root.parent)}: {n}" for n in names if n.split(".")[0] == "pipeline"]
    assert offenders == []
    for a in (0.0, 17.5, -90.0, 359.0):
        assert np.allclose(virtual.platter_rotation(a), platter_rotation(a))
