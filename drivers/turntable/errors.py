"""Exceptions raised by the turntable driver.

Every failure is a :class:`TurntableError`. When one ends a rotation, its ``rotation`` attribute
holds the :class:`~drivers.turntable.driver.RotationRecord` of the attempt (``complete`` is then
always ``False``), so a caller can see how far the platter got before it failed.
"""

from __future__ import annotations

from typing import Any

from .codes import POSITION_LOST_ALARMS, alarm_code, error_code


class TurntableError(Exception):
    """Base class of everything the turntable driver raises."""

    #: The failed rotation's record, when the error ended a rotation (else ``None``).
    rotation: Any = None


class ProtocolError(TurntableError):
    """A line from the controller is not GRBL 1.1: garbage, a non-printable byte, an unknown message.

    ``line`` is the raw bytes received (without the line end).
    """

    def __init__(self, message: str, line: bytes = b""):
        super().__init__(message)
        self.line = line


class GrblError(TurntableError):
    """The controller answered a command with ``error:N``.

    ``code`` is N, ``name`` the GRBL 1.1 message for it (e.g. error 22: "Feed rate has not yet
    been set or is undefined."), ``short`` the v1.0 name ("Undefined feed rate"), ``command`` the
    line that was refused, ``hint`` what to do about it (appended to the message) or ``None``.
    """

    def __init__(self, code: int, command: str | None = None, hint: str | None = None):
        info = error_code(code)
        self.code = code
        self.name = info.message
        self.short = info.short
        self.command = command
        self.hint = hint
        where = f" (command {command!r})" if command is not None else ""
        super().__init__(f"error:{code} {info.message}{where}" + (f": {hint}" if hint else ""))


class GrblAlarm(TurntableError):
    """The controller raised ``ALARM:N``: it halted and locks G-code until ``$X`` or ``$H``.

    ``code`` is N, ``name`` the GRBL 1.1 message (e.g. alarm 3: "Reset while in motion. ..."),
    ``short`` the v1.0 name ("Abort during cycle"), ``position_lost`` whether GRBL says the machine
    position can no longer be trusted (re-home before relying on absolute angles). ``context``
    (e.g. "homing failed") leads the message when given.
    """

    def __init__(self, code: int, context: str | None = None):
        info = alarm_code(code)
        self.code = code
        self.name = info.message
        self.short = info.short
        self.position_lost = code in POSITION_LOST_ALARMS
        self.context = context
        super().__init__((f"{context}: " if context else "") + f"ALARM:{code} {info.message}")


class TurntableDisconnected(TurntableError):
    """The serial link is gone (cable pulled, port vanished, controller silent past its timeout)."""


class TurntableStalled(TurntableError):
    """The platter stopped advancing while the controller still reported ``Run``.

    ``angle_deg`` is the last angle seen (degrees, machine coordinates). The driver has already
    stopped the motor with a soft reset; the position is lost until the next ``home()``.
    """

    def __init__(self, message: str, angle_deg: float):
        super().__init__(message)
        self.angle_deg = angle_deg


class TurntableTimeout(TurntableError, TimeoutError):
    """A blocking call ran past its timeout (no answer, or the motion took far longer than planned)."""
