"""The booth's devices from their specs: ``--camera virtual:SUBJECT_DIR[:LAYER] | virtual:board |
oakd[:DEVICE_ID]`` and ``--turntable simulated | PORT``.

As at a real booth, the simulated firmware and the virtual camera's sensor run in processes of
their own (:class:`~drivers.turntable.sim_process.SimulatorProcess`, the camera's render process),
so the capture's process keeps only the driver's serial reader and the frame writing.  The virtual
camera renders each frame at the platter angle of its own exposure time: the simulator's true
angle, or with a real controller the driver's angle interpolated between status reports (the
frame waits for the report after it, so the image agrees with the angle the capture records).
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator
from pathlib import Path

from typing import TYPE_CHECKING

from drivers.camera.base import Camera, CameraNotFound
from drivers.turntable import Turntable
from pipeline.calibration import BoardSpec

if TYPE_CHECKING:
    from drivers.camera.virtual import VirtualScene


class CameraDriverMissing(CameraNotFound):
    """``--camera oakd`` where the ``oakd`` extra (depthai) is not installed."""


def parse_camera_spec(spec: str) -> tuple[str, str | None, int]:
    """('virtual', SUBJECT_DIR, LAYER), ('virtual-board', None, 0) for the calibration board alone,
    or ('oakd', DEVICE_ID or None, 0); ValueError on anything else."""
    kind, _, rest = spec.partition(":")
    if spec == "virtual:board":
        return "virtual-board", None, 0
    if kind == "virtual":
        if not rest:
            raise ValueError(
                "--camera virtual needs a subject: virtual:SUBJECT_DIR[:LAYER] (make one with `station synth`)"
            )
        path, layer = rest, 0
        head, sep, tail = rest.rpartition(":")
        if sep and tail.isdigit():
            path, layer = head, int(tail)
        return "virtual", path, layer
    if kind == "oakd":
        return "oakd", rest or None, 0
    raise ValueError(f"unknown camera {spec!r}: use virtual:SUBJECT_DIR[:LAYER] or oakd[:DEVICE_ID]")


@contextlib.contextmanager
def open_turntable(spec: str, time_scale: float = 1.0) -> Iterator[tuple[Turntable, object | None]]:
    """Connect to the turntable (starting the simulated firmware for ``simulated``), unlock it.

    Yields (turntable driver, simulator or None).
    """
    from drivers.turntable.sim_process import SimulatorProcess

    with contextlib.ExitStack() as stack:
        sim = None
        if spec == "simulated":
            link = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="layerscan-tt-"))) / "turntable"
            sim = stack.enter_context(SimulatorProcess(link=str(link), time_scale=time_scale))
            port = sim.port
        else:
            port = spec
        # Status reports at 10 per turntable second (at most 50 per host second): the frame angles
        # are interpolated between them.
        tt = Turntable(port, time_scale=time_scale, poll_hz=min(10.0 * time_scale, 50.0))
        tt.connect()
        stack.callback(tt.close)
        tt.unlock()
        yield tt, sim


def subject_scene(subject_dir: str | Path, layer: int) -> "VirtualScene":
    """What the virtual camera sees for scan ``layer`` of a virtual subject folder (``station synth``):
    its meshes in the platter frame at angle 0, each with its colour."""
    import numpy as np

    from drivers.camera.virtual import VirtualScene
    from pipeline.synth.subject import read_scan

    meshes = []
    for m in read_scan(subject_dir, layer).meshes:
        rgb = np.asarray(m.visual.vertex_colors[0, :3], dtype=np.float64) / 255.0 if len(m.vertices) else np.ones(3)
        meshes.append((np.asarray(m.vertices), np.asarray(m.faces), rgb))
    return VirtualScene(meshes)


def open_camera(
    spec: str, turntable: Turntable, simulator=None, time_scale: float = 1.0, fps: float = 30.0, seed: int = 0
) -> Camera:
    """A camera for ``spec`` (not yet opened).  A virtual camera follows the simulator's true platter
    angle when there is one, else the driver's angle at each frame's exposure time."""
    kind, arg, layer = parse_camera_spec(spec)
    if kind in ("virtual", "virtual-board"):
        from drivers.camera.virtual import CharucoTarget, VirtualCamera, VirtualScene

        scene = (
            VirtualScene([], board=CharucoTarget(BoardSpec())) if kind == "virtual-board" else subject_scene(arg, layer)
        )
        if simulator is not None:
            angle = simulator.position_at
        else:

            def angle(t: float) -> float | None:
                try:
                    return float(turntable.angle_at(t))
                except ValueError:  # no status report after t yet: the camera waits for one
                    return None

        # The board needs anti-aliased colour for sub-pixel corners.
        return VirtualCamera(
            scene, angle, fps=fps, time_scale=time_scale, seed=seed, supersample=3 if kind == "virtual-board" else 1
        )
    try:
        from drivers.camera.oakd import OakD
    except ImportError as e:
        raise CameraDriverMissing(
            f"--camera {spec}: the OAK-D driver needs the oakd extra ({e}); install it with "
            "`.venv/bin/pip install '.[oakd]'` (depthai, pyusb)"
        ) from e

    return OakD(device_id=arg, fps=fps)
