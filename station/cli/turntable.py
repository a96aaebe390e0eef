"""``station turntable ...``: set up the turntable's GRBL controller.

``station turntable configure PORT`` shows the controller's platter settings ($100 steps per
degree, $110 top speed in deg/min, $120 acceleration in deg/s^2, $22 homing) with what they mean
(the shortest 360-degree turn they allow, whether a capture's 30 s turn fits), and with options
writes new values: it shows the changes, asks before writing (``--yes`` skips the question; with no
terminal to ask on it refuses), writes them with ``$N=V``, reads every setting back and checks.
GRBL keeps them in its EEPROM across power cycles.
"""

from __future__ import annotations

import sys
from typing import Annotated, Optional

import typer

from station.cli.errors import ExitCode, device_code, fail

app = typer.Typer(name="turntable", help="Set up the turntable's GRBL controller.", no_args_is_help=True)

CAPTURE_SECONDS = 30.0  # the turn `station capture` makes by default (controller seconds)


def _on_off(value: str) -> str:
    """``--homing``: ``on`` or ``off`` (shown as ``<on|off>`` in --help); else a usage error (2)."""
    if value not in ("on", "off"):
        raise typer.BadParameter(f"takes on or off, not {value!r}")
    return value


def _show(limits, title: str) -> None:
    typer.echo(title)
    for line in [*limits.describe(), limits.verdict(360.0, CAPTURE_SECONDS)]:
        typer.echo(f"  {line}")
    for warning in limits.warnings():
        typer.secho(f"  warning: {warning}", fg=typer.colors.YELLOW)


def _wanted(steps: float | None, rate: float | None, accel: float | None, homing: str | None) -> dict[int, float]:
    """The settings the options ask for ($N -> value), each checked as GRBL would store it."""
    from drivers.turntable.grbl import check_setting

    given = {100: steps, 110: rate, 120: accel, 22: None if homing is None else float(homing == "on")}
    try:
        return {n: check_setting(n, v) for n, v in given.items() if v is not None}
    except ValueError as e:
        fail(str(e), ExitCode.USAGE)


@app.command()
def configure(
    port: Annotated[str, typer.Argument(help="The controller's serial port (e.g. /dev/ttyACM0 or a pty).")],
    steps_per_degree: Annotated[
        Optional[float],
        typer.Option(
            "--steps-per-degree", help="$100: motor steps per degree of platter (microsteps x gearing / 360)."
        ),
    ] = None,
    max_rate: Annotated[
        Optional[float], typer.Option("--max-rate", help="$110: top speed, degrees per minute.")
    ] = None,
    acceleration: Annotated[
        Optional[float], typer.Option("--acceleration", help="$120: acceleration, degrees per second squared.")
    ] = None,
    homing: Annotated[
        Optional[str],
        typer.Option(
            "--homing",
            metavar="<on|off>",
            parser=_on_off,
            help="$22: on (needs an index switch; the controller is locked at power-up until homed) or off.",
        ),
    ] = None,
    yes: Annotated[bool, typer.Option("--yes", help="Write without asking.")] = False,
) -> None:
    """Show the controller's platter settings and what they allow; with options, write new ones (asks first) and read them back."""
    from drivers.discovery import boot_wait_for
    from drivers.turntable import Turntable, TurntableError
    from drivers.turntable.grbl import format_setting
    from drivers.turntable.platter import PlatterLimits

    wanted = _wanted(steps_per_degree, max_rate, acceleration, homing)  # before touching the port
    table = Turntable(port, reconnect=False, boot_wait=boot_wait_for(port))
    try:
        info = table.connect()
        settings = dict(table.settings)
        _show(PlatterLimits.from_settings(settings), f"GRBL {info.version} (build {info.build_date}) on {port}:")
        changes = {n: v for n, v in wanted.items() if settings.get(n) != v}
        if not changes:
            typer.echo("nothing to change (options --steps-per-degree, --max-rate, --acceleration, --homing)")
            return
        typer.echo("changes:")
        for number, value in changes.items():
            typer.echo(
                f"  {format_setting(number, settings.get(number, float('nan')))} -> {format_setting(number, value)}"
            )
        _show(PlatterLimits.from_settings({**settings, **changes}), "after:")
        if not yes:
            if not sys.stdin.isatty():
                fail(
                    "not asking without a terminal: run it in one, or pass --yes to write the settings", ExitCode.USAGE
                )
            if not typer.confirm(f"write {len(changes)} setting(s) to the controller on {port}?", default=False):
                fail("nothing written", ExitCode.FAILED)
        back = table.write_settings(changes)
        typer.echo(f"written and read back: {', '.join(format_setting(n, back[n]) for n in changes)}")
    except TurntableError as e:
        fail(str(e), device_code(e))
    except KeyError as e:
        fail(str(e), ExitCode.FAILED)
    finally:
        table.close()
