"""The booth's devices from their specs: ``--camera virtual:SUBJECT_DIR[:LAYER] | virtual:board |
oakd[:DEVICE_ID]``
and ``--turntable simulated | PORT``.  The virtual camera sees the platter where the (simulated or
real) turntable really is.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator
from pathlib import Path

from drivers.camera.base import Camera
from drivers.turntable import Turntable


def parse_camera_spec(spec: str) -> tuple[str, str | None, int]:
    """('virtual', SUBJECT_DIR, LAYER), ('virtual-board', None, 0) for the calibration board alone,
    or ('oakd', DEVICE_ID or None, 0); ValueError on anything else."""
    kind, _, rest = spec.partition(":")
    if spec == "virtual:board":
        return "virtual-board", None, 0
    if kind == "virtual":
        if not rest:
            raise ValueError("--camera virtual needs a subject: virtual:SUBJECT_DIR[:LAYER] (make one with `station synth`)")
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
    from drivers.turntable import SimulatedTurntable

    with contextlib.ExitStack() as stack:
        sim = None
        if spec == "simulated":
            link = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="layerscan-tt-"))) / "turntable"
            sim = stack.enter_context(SimulatedTurntable(link=str(link), time_scale=time_scale))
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


def open_camera(spec: str, turntable: Turntable, simulator=None, time_scale: float = 1.0, fps: float = 30.0, seed: int = 0) -> Camera:
    """A camera for ``spec`` (not yet opened).  A virtual camera follows the simulator's true platter
    angle when there is one, else the driver's latest reported angle."""
    kind, arg, layer = parse_camera_spec(spec)
    if kind in ("virtual", "virtual-board"):
        from drivers.camera.virtual import CharucoTarget, VirtualCamera, VirtualScene

        scene = VirtualScene([], board=CharucoTarget()) if kind == "virtual-board" else VirtualScene.from_subject(arg, layer)
        if simulator is not None:
            angle = simulator.position_at
        else:
            def angle(t: float) -> float:
                try:
                    return float(turntable.angle_at(t))
                except ValueError:  # after the last status report: the latest angle
                    a = turntable.angle_deg
                    return 0.0 if a is None else a
        # The board needs anti-aliased colour for sub-pixel corners.
        return VirtualCamera(scene, angle, fps=fps, time_scale=time_scale, seed=seed, supersample=3 if kind == "virtual-board" else 1)
    from drivers.camera.oakd import OakD

    return OakD(device_id=arg, fps=fps)
