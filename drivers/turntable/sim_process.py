"""The simulated turntable in a process of its own, as a microcontroller is.

:class:`~.simulator.SimulatedTurntable` runs its firmware in a thread; in the capture's process that
thread and the driver's reader compete for the interpreter lock with rendering and fusion, and on a
busy host the firmware's clock and the driver's polls both stutter.  ``SimulatorProcess`` hosts the
same simulator in a child process (:mod:`drivers.child`: a fresh interpreter) and
answers the two questions the booth asks of it: the port path, and the true platter angle at a host
monotonic time (``CLOCK_MONOTONIC`` is the same clock in every process), for the virtual camera.
Faults are injected through :meth:`inject` as on the in-process simulator.

Requests go over a pipe, one at a time (a lock serialises callers); each answer takes a few
hundred microseconds.  If the child dies, every call raises :class:`SimulatorGone`.
"""

from __future__ import annotations

import os
import subprocess
import threading
from typing import Any

from drivers.child import start_child, stop_child

_START_TIMEOUT = 60.0  # s: a spawned child imports numpy and the firmware before it answers


class SimulatorGone(RuntimeError):
    """The simulator's process is not running (it was stopped, or it died)."""


def _serve(conn) -> None:
    """The child: run the simulator on the link its first message names, answer requests until
    told to stop (``None``)."""
    from .simulator import SimulatedTurntable

    link, time_scale, kwargs = conn.recv()
    try:
        sim = SimulatedTurntable(link, time_scale, **kwargs).start()
    except Exception as e:  # report why it could not start, then end
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", sim.port))
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:  # the parent went away
                break
            if msg is None:
                break
            name, args, kw = msg
            try:
                conn.send(("ok", getattr(sim, name)(*args, **kw)))
            except Exception as e:  # the caller gets the error; the simulator keeps serving
                conn.send(("raise", f"{type(e).__name__}: {e}"))
    finally:
        sim.stop()
        conn.close()


class SimulatorProcess:
    """A :class:`~.simulator.SimulatedTurntable` on ``link`` served by a child process.

    Args: as :class:`~.simulator.SimulatedTurntable` (``time_scale``: simulated seconds per host
    second; keyword arguments such as ``settings`` and ``faults`` are passed on).
    """

    _ALLOWED = frozenset({"position_at", "position_deg", "state", "sim_time", "inject"})

    def __init__(self, link: str | os.PathLike[str], time_scale: float = 1.0, **kwargs: Any):
        if time_scale <= 0:
            raise ValueError(f"time_scale must be positive, got {time_scale}")
        self.link = str(link)
        self.time_scale = time_scale
        self._kwargs = kwargs
        self._lock = threading.Lock()
        self._conn = None
        self._proc: subprocess.Popen | None = None
        self._port: str | None = None

    @property
    def port(self) -> str:
        """The path a serial client should open."""
        if self._port is None:
            raise SimulatorGone("the simulator is not started")
        return self._port

    @property
    def pid(self) -> int | None:
        """The child's process id while it runs."""
        return None if self._proc is None else self._proc.pid

    def start(self) -> "SimulatorProcess":
        """Start the child and wait until its pty is up; RuntimeError with its reason if it fails."""
        if self._proc is not None:
            return self
        proc, parent = start_child("drivers.turntable.sim_process:_serve")
        try:
            parent.send((self.link, self.time_scale, self._kwargs))
            if not parent.poll(_START_TIMEOUT):
                raise SimulatorGone(f"the simulated turntable did not start within {_START_TIMEOUT:.0f} s")
            kind, value = parent.recv()
        except (EOFError, OSError) as e:
            kind, value = "error", f"its process ended ({e})"
        except SimulatorGone:
            stop_child(proc, parent, timeout=0.1)
            raise
        if kind != "ready":
            stop_child(proc, parent)
            raise SimulatorGone(f"the simulated turntable could not start: {value}")
        self._conn, self._proc, self._port = parent, proc, value
        return self

    def stop(self) -> None:
        """Stop the simulator (its pty and link go away) and end the child."""
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if proc is None:
            return
        with self._lock:
            stop_child(proc, conn)

    def __enter__(self) -> "SimulatorProcess":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        if name not in self._ALLOWED:
            raise AttributeError(name)
        with self._lock:
            if self._conn is None or self._proc is None or self._proc.poll() is not None:
                raise SimulatorGone("the simulated turntable's process is not running")
            try:
                self._conn.send((name, args, kwargs))
                kind, value = self._conn.recv()
            except (EOFError, OSError) as e:
                raise SimulatorGone(f"the simulated turntable's process went away: {e}") from e
        if kind == "raise":
            raise RuntimeError(f"simulated turntable: {value}")
        return value

    def position_at(self, t_host: float) -> float:
        """The true platter angle (deg) at host monotonic time ``t_host`` (s)."""
        return float(self._call("position_at", float(t_host)))

    def position_deg(self) -> float:
        """The true platter angle now (deg)."""
        return float(self._call("position_deg"))

    def state(self) -> str:
        """The firmware state now, as a status report would print it."""
        return str(self._call("state"))

    def inject(self, **kwargs: Any) -> None:
        """Arm a fault, as :meth:`~.simulator.SimulatedTurntable.inject`."""
        self._call("inject", **kwargs)
