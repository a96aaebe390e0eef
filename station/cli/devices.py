"""``station devices`` and ``station turntable-sim``: what hardware is attached, and the simulated
turntable firmware on a pseudo-terminal (``station turntable configure`` is in ``turntable.py``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from station.cli.errors import ExitCode, fail


def devices(
    port: Annotated[
        Optional[list[str]],
        typer.Option("--port", help="Also ask this serial port or pty for a GRBL controller (repeatable)."),
    ] = None,
) -> None:
    """List attached cameras and turntable controllers (USB serial ports asked for a GRBL banner: firmware and platter settings), and what is missing with the fix."""
    from drivers.discovery import discover

    findings = discover(port or [])
    for f in findings:
        typer.echo(f.line())
    try:
        from drivers.camera.oakd import available_devices

        for d in available_devices():
            typer.echo(f"depthai  camera    {d['name']} id {d['device_id']} ({d['state']}, {d['protocol']})")
    except Exception as e:  # depthai not usable here: the USB listing above still stands
        typer.echo(f"depthai unavailable: {e}")


def turntable_sim(
    link: Annotated[Path, typer.Option(help="Stable symlink to create for the simulated serial port.")],
    time_scale: Annotated[float, typer.Option(help="Simulated seconds per host second (10 = ten times faster).")] = 1.0,
    factory: Annotated[
        bool,
        typer.Option(
            help="Boot with GRBL 1.1h's own defaults ($110=500 deg/min, $120=10 deg/s^2, homing off), as a new controller comes (see `station turntable configure`)."
        ),
    ] = False,
) -> None:
    """Run the simulated GRBL turntable firmware on a pseudo-terminal until stopped (Ctrl-C)."""
    from drivers.turntable.simulator import main as run_simulator

    if time_scale <= 0:
        fail("--time-scale must be > 0", ExitCode.USAGE)
    run_simulator(str(link), time_scale, factory=factory)
