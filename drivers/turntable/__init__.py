"""Turntable: a GRBL 1.1 stepper controller over serial, and its simulated firmware.

Public surface::

    from drivers.turntable import Turntable, SimulatedTurntable

    with SimulatedTurntable("/tmp/turntable", time_scale=20) as sim, \\
            Turntable(sim.port, time_scale=20) as table:
        table.home()
        record = table.rotate(360.0, seconds=30.0)   # degrees, controller seconds
        table.angle_at(record.t_start + 0.5)         # degrees at a host monotonic time

Angles are degrees (MPos X), time stamps host ``time.monotonic()`` seconds. See :mod:`.driver`
for the failure handling and :mod:`.simulator` for the simulated firmware and its faults.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .driver import AngleSample, RotationJob, RotationRecord, Turntable
from .errors import (
    GrblAlarm,
    GrblError,
    ProtocolError,
    TurntableDisconnected,
    TurntableError,
    TurntableStalled,
    TurntableTimeout,
)

if TYPE_CHECKING:
    from .simulator import Faults, SimulatedTurntable

__all__ = [
    "AngleSample",
    "Faults",
    "GrblAlarm",
    "GrblError",
    "ProtocolError",
    "RotationJob",
    "RotationRecord",
    "SimulatedTurntable",
    "Turntable",
    "TurntableDisconnected",
    "TurntableError",
    "TurntableStalled",
    "TurntableTimeout",
]


def __getattr__(name: str) -> Any:
    # Imported lazily so that `python -m drivers.turntable.simulator` does not find the module
    # already imported by its package (runpy warns about that).
    if name in ("SimulatedTurntable", "Faults"):
        from . import simulator

        return getattr(simulator, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
