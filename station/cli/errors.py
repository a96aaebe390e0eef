"""How every ``station`` command fails or warns: the exit codes, one per kind of failure and the same
in every command; :func:`fail`, :func:`warn`; and the checks that refuse an output before any work.

Every command fails through :func:`fail` with one of :class:`ExitCode`; the table below is printed
as the epilog of ``station --help`` and is the README's "Exit codes" table.  Click's own usage
errors (an unknown option, a value not among an option's choices, an input path that does not
exist) exit 2, :attr:`ExitCode.USAGE`, like the commands' own checks of their option values.
A refused command writes nothing: options, inputs and the output are checked before any file or
folder is made.
"""

from __future__ import annotations

from enum import IntEnum
from pathlib import Path
from typing import NoReturn

import typer

from pipeline.folders import check_replaceable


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


def warn(warnings: list[str]) -> None:
    """Print each of ``warnings`` as ``warning: ...`` on stderr."""
    for w in warnings:
        typer.secho(f"warning: {w}", fg=typer.colors.YELLOW, err=True)


def check_out_folder(out_dir: Path, marker: str, what: str, kind: str | None = None) -> None:
    """Refuse (OUTPUT) before any work an output folder that the final write would refuse: one that
    exists, is not empty and is not a ``what`` folder (holding ``marker``, of ``kind``); see
    :func:`pipeline.folders.staged_folder`."""
    if out_dir.exists() and not out_dir.is_dir():
        fail(f"{out_dir} exists and is not a folder; refusing to overwrite it", ExitCode.OUTPUT)
    try:
        check_replaceable(out_dir, marker, what, kind)
    except FileExistsError as e:
        fail(str(e), ExitCode.OUTPUT)


def check_out_file(path: Path) -> None:
    """Refuse (OUTPUT) an output file path that is a folder."""
    if path.is_dir():
        fail(f"{path} is a folder; give a file name", ExitCode.OUTPUT)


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
