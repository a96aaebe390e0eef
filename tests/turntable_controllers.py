"""The two GRBL controllers the turntable tests run against, behind one small interface.

- ``simulator``: the project's own :class:`~drivers.turntable.SimulatedTurntable` with GRBL's
  factory settings (``factory=True``), on a pty, at :data:`SIM_SCALE` times real time;
- ``grbl-1.1h``: the real firmware compiled by grbl-sim (:mod:`grbl_real`), fresh EEPROM, on a pty
  bridge, at its own clock (a fraction of real time on a busy host).

Import the fixtures into a test module (``from turntable_controllers import controller,
grbl_build  # noqa: F401``); a test that takes ``controller`` runs once against each. When a test
fails, the bridge transcript of grbl-sim is in its captured output ("Captured stdout teardown")
and in ``transcript.txt`` in its temporary folder.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
import serial

import grbl_real
from drivers.turntable import SimulatedTurntable, Turntable
from drivers.turntable import grbl

SIM_SCALE = 4.0  # the project simulator's simulated seconds per host second
_MPOS_X = re.compile(rb"MPos:(-?\d+\.\d+),")


class Controller:
    """A controller on a pty: ``kind``, ``port`` (the path to open), ``time_scale`` (controller
    seconds per host second, for the driver); ``corrupt(*kinds)`` damages the next status reports
    (``byte``, ``cut``, ``digit``), one kind each."""

    kind = ""
    port = ""
    time_scale = 1.0

    def reported_angles(self) -> list[float] | None:
        """Every MPos X (deg) the firmware sent so far, undamaged, where it can be seen."""
        return None

    def true_angle(self) -> float | None:
        """The platter's angle now (deg) where the controller can say it outside the protocol."""
        return None

    def connect(self, **options) -> Turntable:
        """A :class:`Turntable` driver connected to it, with timeouts generous enough for a
        grbl-sim that runs at a fraction of real time (``options`` override them).  The stall
        timeout is long: on a loaded host grbl-sim's step simulation freezes for seconds while it
        still reports Run (3 s seen in CI), and these tests are about the protocol, not stalls."""
        kwargs = dict(
            time_scale=self.time_scale,
            boot_wait=0.5,
            ack_timeout=3.0,
            status_timeout=3.0,
            stall_timeout=20.0,
            connect_timeout=30.0,
            reconnect=False,
        )
        kwargs.update(options)
        table = Turntable(self.port, **kwargs)
        table.connect()
        return table


class SimController(Controller):
    kind = "simulator"

    def __init__(self, sim: SimulatedTurntable):
        self.sim = sim
        self.port = sim.port
        self.time_scale = sim.time_scale

    def corrupt(self, *kinds: str) -> None:
        self.sim.inject(corrupt=kinds)

    def true_angle(self) -> float | None:
        return self.sim.position_deg()


class GrblController(Controller):
    kind = "grbl-1.1h"

    def __init__(self, sim: grbl_real.GrblSim):
        self.sim = sim
        self.port = sim.port

    def corrupt(self, *kinds: str) -> None:
        self.sim.corrupt_status(*kinds)

    def reported_angles(self) -> list[float] | None:
        return [float(v) for v in _MPOS_X.findall(self.sim.received())]


@pytest.fixture(scope="session")
def grbl_build() -> tuple[Path, Path]:
    """grbl-sim and its shim, built once per source tree (skipped only without gcc/make)."""
    try:
        return grbl_real.build()
    except grbl_real.BuildUnavailable as e:
        pytest.skip(f"real GRBL 1.1h not tested here: {e}")


@pytest.fixture(params=["simulator", "grbl-1.1h"])
def controller(request, tmp_path):
    """Each controller in turn, freshly booted with GRBL's factory settings."""
    if request.param == "simulator":
        with SimulatedTurntable(tmp_path / "ttyGRBL", time_scale=SIM_SCALE, factory=True) as sim:
            yield SimController(sim)
        return
    exe, shim = request.getfixturevalue("grbl_build")
    sim = grbl_real.GrblSim(exe, shim, tmp_path / "grbl").start()
    try:
        yield GrblController(sim)
    finally:
        sim.stop()
        (tmp_path / "transcript.txt").write_text(sim.transcript() + "\n")
        # Shown by pytest only when the test failed.
        print(f"grbl-sim transcript (last 300 chunks; all in {tmp_path / 'transcript.txt'}):")
        print(sim.transcript(last=300))


class RawPort:
    """A plain serial terminal on a controller (no driver): send bytes, read the lines back."""

    def __init__(self, port: str):
        self.port = serial.serial_for_url(port, baudrate=115200, timeout=0.05)
        self.buffer = b""

    def close(self) -> None:
        self.port.close()

    def write(self, data: bytes) -> None:
        self.port.write(data)

    def line(self, timeout: float = 10.0) -> str:
        """The next non-empty line (without ``\\r\\n``); fails after ``timeout`` s of silence."""
        deadline = time.monotonic() + timeout
        while True:
            while b"\n" not in self.buffer:
                assert time.monotonic() < deadline, f"no line within {timeout} s ({self.buffer!r})"
                self.buffer += self.port.read(max(1, self.port.in_waiting))
            raw, self.buffer = self.buffer.split(b"\n", 1)
            if raw.strip():
                return raw.rstrip(b"\r").decode("ascii", "replace")

    def banner(self) -> None:
        """Wait for a boot banner (the simulator's DTR reset); without one, ask with Ctrl-X."""
        try:
            while not self.line(timeout=1.0).startswith("Grbl 1.1h"):
                pass
        except AssertionError:
            self.write(grbl.SOFT_RESET)
            while not self.line().startswith("Grbl 1.1h"):
                pass

    def send(self, command: str) -> list[str]:
        """Send a line; every line up to and including its ``ok`` / ``error:N`` (status reports
        that come meanwhile included)."""
        self.write(command.encode("ascii") + b"\n")
        lines = [self.line()]
        while lines[-1] != "ok" and not lines[-1].startswith("error:"):
            lines.append(self.line())
        return lines

    def state(self) -> str:
        """Ask ``?``; the state of the report that answers (lines before it are dropped)."""
        self.write(grbl.STATUS_QUERY)
        while not (text := self.line()).startswith("<"):
            pass
        return text[1:].split("|")[0]


def until(predicate, timeout: float = 10.0, what: str = "condition") -> None:
    """Poll ``predicate`` every 20 ms; AssertionError naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def assert_consistent(samples, start: float, end: float) -> None:
    """Angles (deg) never go backwards nor leave [start, end]; times strictly increase."""
    angles = np.array([s.angle_deg for s in samples])
    assert np.all(np.diff([s.t for s in samples]) > 0)
    assert np.all(np.diff(angles) >= -1e-9), angles
    assert angles.min() >= start - 1e-6 and angles.max() <= end + 1e-6, angles
