"""The driver's link watchdog counts unanswered status queries, not wall time.

On a busy booth PC the driver's reader thread can go seconds without the interpreter lock (Open3D
holds it 67-150 ms per call), sending no ``?`` meanwhile. A watchdog that counted silence would
take that for a dead controller. Here the controller runs in a process of its own (as a real
microcontroller does, out of the lock's reach) and answers every query at once, while this
process holds the lock in long C calls: no disconnect. A controller that stops answering while
the reader runs freely is still declared gone after ``status_timeout``.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.turntable import SimulatedTurntable, Turntable, TurntableDisconnected

REPO = Path(__file__).resolve().parents[1]
K = 10.0  # simulated seconds per host second


class Events(list):
    """on_event recorder: (host time, kind, detail)."""

    def __call__(self, kind: str, detail: str) -> None:
        self.append((time.monotonic(), kind, detail))

    def of(self, kind: str) -> list[tuple[float, str, str]]:
        return [e for e in self if e[1] == kind]


def _until(predicate, timeout: float = 15.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


class GilHog:
    """A thread that holds the interpreter lock in C calls of about ``seconds`` each (builtin
    ``sum`` over a ``range`` never lets it go), with a short breath between them, as a ray cast
    or a TSDF integration does."""

    def __init__(self, seconds: float):
        def timed() -> float:
            t = time.perf_counter()
            sum(range(2_000_000))
            return time.perf_counter() - t

        # The fastest of three: on a loaded host the calls then last longer, never shorter.
        self.n = max(1, int(2_000_000 * seconds / min(timed() for _ in range(3))))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="gil hog", daemon=True)

    def _run(self) -> None:
        while not self.stop.is_set():
            sum(range(self.n))
            time.sleep(0.01)

    def __enter__(self) -> "GilHog":
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()


@pytest.fixture
def sim_process(tmp_path):
    """The project simulator in its own process (``python -m drivers.turntable.simulator``)."""
    link = tmp_path / "ttyGRBL"
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivers.turntable.simulator", "--link", str(link), "--time-scale", str(K)],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        _until(lambda: link.exists() or proc.poll() is not None, 60.0, "the simulator's link")
        assert proc.poll() is None, proc.stderr.read().decode()
        yield str(link)
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_a_starved_reader_is_not_taken_for_a_dead_controller(sim_process):
    """Held the interpreter lock in 1.5 s calls (three times the 0.5 s status timeout) through a
    whole turn: the reader went longer than the timeout without a report, yet the driver kept the
    link (no disconnect, no false stall or impossible angle) and the turn completed."""
    events = Events()
    table = Turntable(
        sim_process,
        time_scale=K,
        boot_wait=1.0,
        ack_timeout=10.0,
        status_timeout=0.5,
        stall_timeout=5.0,
        reconnect=False,
        on_event=events,
    )
    table.connect(timeout=30.0)
    try:
        table.unlock()
        with GilHog(1.5):
            record = table.rotate(360.0, 30.0, timeout=60.0)  # 3 host s
        assert record.complete and record.end_angle_deg == pytest.approx(360.0, abs=0.02)
        gaps = np.diff([s.t for s in record.samples])
        assert gaps.max() > table.status_timeout  # the reader really was starved
        assert table.connected and not events.of("disconnected"), events
        assert table.protocol_errors == 0
    finally:
        table.close()


def test_a_controller_that_stops_answering_is_declared_gone(tmp_path):
    """The controller hung 30 deg into a turn (the port stays, nothing answers): after at least
    the 0.5 s status timeout, with the queries counted unanswered, the turn fails with
    TurntableDisconnected; reopening the port reboots the board and the driver is back."""
    events = Events()
    with SimulatedTurntable(tmp_path / "ttyGRBL", time_scale=K) as sim:
        # connect_timeout 3: a reopen too quick for the simulator to see the port closed does
        # not reboot it (no DTR reset), and the reconnect loop then tries again.
        table = Turntable(
            sim.port,
            time_scale=K,
            boot_wait=1.0,
            ack_timeout=1.0,
            status_timeout=0.5,
            stall_timeout=5.0,
            connect_timeout=3.0,
            on_event=events,
        )
        table.connect()
        try:
            table.unlock()
            job = table.start_rotation(360.0, 60.0)
            _until(lambda: (table.angle_deg or 0.0) > 30.0, what="the platter to pass 30 deg")
            hung_at = time.monotonic()
            sim.inject(hang=True)
            with pytest.raises(TurntableDisconnected) as info:
                job.wait(timeout=30.0)
            assert "queries unanswered" in str(info.value)
            _until(lambda: events.of("disconnected"), what="the event")  # sent after the failure
            t, _, detail = events.of("disconnected")[0]
            assert t - hung_at >= table.status_timeout
            assert int(detail.split("(")[1].split()[0]) >= table.watchdog_queries
            assert not info.value.rotation.complete
            assert table.wait_connected(timeout=20.0) and table.reconnects == 1
            assert not table.position_known and table.lost_state.startswith("disconnected")
        finally:
            table.close()
