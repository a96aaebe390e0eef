"""The ``station`` command's exit codes: one per kind of failure, the same in every command.

Every command fails through :func:`fail` with one of :class:`ExitCode`; the table below is printed
as the epilog of ``station --help`` and is the README's "Exit codes" table.  Click's own usage
errors (an unknown option, a value not among an option's choices, an input path that does not
exist) exit 2, :attr:`ExitCode.USAGE`, like the commands' own checks of their option values.
A refused command writes nothing: options, inputs and the output are checked before any file or
folder is made.
"""

from __future__ import annotations

from enum import IntEnum
from typing import NoReturn

import typer


class ExitCode(IntEnum):
    OK = 0
    FAILED = 1
    USAGE = 2
    DEVICE = 3
    OUTPUT = 4
    NOT_INSTALLED = 5


#: What each code means (``station --help``'s epilog, the README's table).
MEANING: dict[ExitCode, str] = {
    ExitCode.OK: "success",
    ExitCode.FAILED: "the command ran and could not finish: an input refused as malformed or unusable "
    "(an empty scan, a rotation without a camera pose, no person to fit, no new garment, a clip that "
    "cannot drive a humanoid), or a stage, the turntable mid-turn, the database failed; the message says which",
    ExitCode.USAGE: "bad command line: an unknown option, a value out of range or not among the choices, "
    "an input path that does not exist",
    ExitCode.DEVICE: "a camera or turntable not found, not answering or disconnected",
    ExitCode.OUTPUT: "the output exists and is not one to replace, or cannot be written",
    ExitCode.NOT_INSTALLED: "an optional part is not installed (the message names the pip extra to install)",
}


def epilog() -> str:
    """The exit-code table for ``--help`` (one paragraph per code, so Click keeps the lines)."""
    return "Exit codes:\n\n" + "\n\n".join(f"{int(c)}  {MEANING[c]}" for c in ExitCode)


def fail(message: str, code: ExitCode) -> NoReturn:
    """Print ``error: message`` on stderr and exit with ``code``."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(int(code))


def device_code(e: BaseException) -> ExitCode:
    """DEVICE for a camera or turntable that is not there or went away, FAILED for anything else
    the drivers raise (an alarm, a stall, a refused command)."""
    from drivers.camera.base import CameraDisconnected, CameraNotFound
    from drivers.turntable.errors import TurntableDisconnected, TurntableTimeout
    from station.rig import CameraDriverMissing

    if isinstance(e, CameraDriverMissing):
        return ExitCode.NOT_INSTALLED
    if isinstance(e, (CameraNotFound, CameraDisconnected, TurntableDisconnected, TurntableTimeout)):
        return ExitCode.DEVICE
    return ExitCode.FAILED
