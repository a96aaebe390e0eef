"""GRBL 1.1 serial protocol: message types, real-time command bytes and a strict line parser.

Conventions for a rotary table
------------------------------
GRBL drives linear axes in millimetres. The turntable is wired to the X axis and every "mm" of X is
one degree of platter rotation, so:

- ``MPos`` / ``WPos`` X are degrees (machine / work coordinates, ``WPos = MPos - WCO``);
- ``F`` words, the ``FS`` feed field and setting ``$110`` (X max rate) are degrees per minute;
- ``$120`` (X acceleration) is degrees per second squared, ``$100`` steps per degree.

Wire format (GRBL 1.1, 115200 8N1)
-----------------------------------
- Line commands end with ``\\n``; each is answered by exactly one ``ok`` or ``error:N``, in order.
- Real-time commands are single bytes acted on at once and never answered by ``ok``:
  ``?`` status report, ``!`` feed hold, ``~`` cycle start / resume, ``0x18`` (Ctrl-X) soft reset.
- Pushed messages: the welcome banner ``Grbl 1.1h ['$' for help]``, ``ALARM:N``, feedback in
  brackets (``[MSG:...]``, ``[VER:...]``, ``[OPT:...]``, ``[GC:...]``, ``[HLP:...]``, ...), setting
  lines ``$N=value``, startup-line results ``>line:ok``, and status reports
  ``<Idle|MPos:0.000,0.000,0.000|FS:0,0>``.
- Every line from GRBL ends with ``\\r\\n`` and is printable ASCII.

:func:`parse_line` accepts exactly these shapes and raises :class:`ProtocolError` for anything
else, so line noise can never be read as a position.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import ProtocolError

# Real-time command bytes (never followed by a line end).
STATUS_QUERY = b"?"
FEED_HOLD = b"!"
CYCLE_START = b"~"
SOFT_RESET = b"\x18"

# Setting numbers the turntable relies on ($N in `$$`).
SETTING_STATUS_MASK = 10
SETTING_HOMING_ENABLE = 22
SETTING_STEPS_PER_DEG = 100
SETTING_MAX_RATE = 110  # degrees per minute
SETTING_ACCELERATION = 120  # degrees per second squared

#: Every GRBL 1.1 setting: number -> (what it sets, unit), units as the platter on X reads them.
SETTINGS: dict[int, tuple[str, str]] = {
    0: ("step pulse time", "us"),
    1: ("step idle delay", "ms"),
    2: ("step pulse invert", "mask"),
    3: ("step direction invert", "mask"),
    4: ("invert step enable pin", "bool"),
    5: ("invert limit pins", "bool"),
    6: ("invert probe pin", "bool"),
    10: ("status report options", "mask"),
    11: ("junction deviation", "deg"),
    12: ("arc tolerance", "deg"),
    13: ("report in inches", "bool"),
    20: ("soft limits", "bool"),
    21: ("hard limits", "bool"),
    22: ("homing cycle", "bool"),
    23: ("homing direction invert", "mask"),
    24: ("homing locate rate", "deg/min"),
    25: ("homing search rate", "deg/min"),
    26: ("homing switch debounce", "ms"),
    27: ("homing pull-off", "deg"),
    30: ("maximum spindle speed", "RPM"),
    31: ("minimum spindle speed", "RPM"),
    32: ("laser mode", "bool"),
    100: ("X steps per degree", "steps/deg"),
    101: ("Y steps per mm", "steps/mm"),
    102: ("Z steps per mm", "steps/mm"),
    110: ("X max rate", "deg/min"),
    111: ("Y max rate", "mm/min"),
    112: ("Z max rate", "mm/min"),
    120: ("X acceleration", "deg/s^2"),
    121: ("Y acceleration", "mm/s^2"),
    122: ("Z acceleration", "mm/s^2"),
    130: ("X max travel", "deg"),
    131: ("Y max travel", "mm"),
    132: ("Z max travel", "mm"),
}
_WHOLE = {"us", "ms", "mask", "bool"}  # GRBL truncates these to integers: refuse fractions


def check_setting(number: int, value: float) -> float:
    """``value`` as GRBL 1.1 would store it for ``$number``, or ``ValueError`` saying why not.

    GRBL's own checks (``error:3`` unknown number, ``error:4`` negative, ``error:6`` pulse under
    3 us) plus ours, for values GRBL would take but truncate or cannot move with: fractions for
    integer settings, booleans other than 0/1, zero steps per degree, rate or acceleration.
    """
    if number not in SETTINGS:
        raise ValueError(f"${number} is not a GRBL 1.1 setting")
    what, unit = SETTINGS[number]
    value = float(value)
    if value != value or value in (float("inf"), float("-inf")) or value < 0:
        raise ValueError(f"${number} ({what}) must be a finite number >= 0, got {value}")
    if unit in _WHOLE and value != int(value):
        raise ValueError(f"${number} ({what}) takes a whole number, got {value}")
    if unit == "bool" and value not in (0, 1):
        raise ValueError(f"${number} ({what}) is 0 or 1, got {value:g}")
    if number == 0 and value < 3:
        raise ValueError(f"$0 (step pulse time) must be at least 3 us, got {value:g}")
    if number in (100, 101, 102, 110, 111, 112, 120, 121, 122) and value == 0:
        raise ValueError(f"${number} ({what}) must be > 0: the axis could not move")
    return value


def format_setting(number: int, value: float) -> str:
    """The ``$N=V`` line that writes ``value`` (integers without decimals, others to 3)."""
    if SETTINGS.get(number, ("", ""))[1] in _WHOLE:
        return f"${number}={int(value)}"
    return f"${number}={value:.3f}".rstrip("0").rstrip(".")


#: Machine states a status report may start with (GRBL 1.1 interface.md).
STATES = frozenset({"Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep"})

_BANNER = re.compile(r"Grbl (?P<version>\d+\.\d+[a-z]?) \['\$' for help\]")
_ERROR = re.compile(r"error:(?P<code>\d{1,3})")
_ALARM = re.compile(r"ALARM:(?P<code>\d{1,3})")
_FEEDBACK = re.compile(r"\[(?P<kind>[A-Za-z][A-Za-z0-9.]*):(?P<text>.*)\]")
_SETTING = re.compile(r"\$(?P<number>\d{1,3})=(?P<value>-?\d+(?:\.\d+)?)")
_STARTUP_LINE = re.compile(r"\$N(?P<index>\d)=(?P<line>.*)")
_STARTUP_RESULT = re.compile(r">(?P<line>.*):(?P<status>ok|error:\d{1,3})")
_NUMBER = r"-?\d+(?:\.\d+)?"
_NUMBERS = re.compile(rf"{_NUMBER}(?:,{_NUMBER})*")
_STATE = re.compile(r"(?P<state>[A-Z][a-z]+)(?::(?P<sub>\d))?")
_PINS = re.compile(r"[XYZAPDHRSC]*")
_ACCESSORIES = re.compile(r"[SCFM]*")

#: Feedback kinds GRBL 1.1 sends in brackets.
FEEDBACK_KINDS = frozenset(
    {
        "MSG",
        "GC",
        "HLP",
        "VER",
        "OPT",
        "echo",
        "G54",
        "G55",
        "G56",
        "G57",
        "G58",
        "G59",
        "G28",
        "G30",
        "G92",
        "TLO",
        "PRB",
    }
)


@dataclass(frozen=True)
class Ok:
    """``ok``: the last line command was parsed and executed (for a move: queued)."""


@dataclass(frozen=True)
class Error:
    """``error:N``: the last line command was refused; nothing in it was executed."""

    code: int


@dataclass(frozen=True)
class Alarm:
    """``ALARM:N``: pushed at any time; GRBL halted and locks G-code until ``$X`` / ``$H``."""

    code: int


@dataclass(frozen=True)
class Welcome:
    """The banner ``Grbl 1.1h ['$' for help]``, printed at power-up and after every soft reset."""

    version: str  # e.g. "1.1h"


@dataclass(frozen=True)
class Feedback:
    """A bracketed message ``[KIND:text]``, e.g. ``[MSG:Caution: Unlocked]``, ``[VER:1.1h.20190830:]``."""

    kind: str
    text: str


@dataclass(frozen=True)
class Setting:
    """One ``$N=value`` line of a ``$$`` settings dump."""

    number: int
    value: float


@dataclass(frozen=True)
class StartupLine:
    """One ``$Nx=line`` line of a ``$N`` startup-block dump."""

    index: int
    line: str


@dataclass(frozen=True)
class StartupResult:
    """``>G54G20:ok``: a stored startup line ran at reset (not an answer to any command)."""

    line: str
    status: str


@dataclass(frozen=True)
class StatusReport:
    """A real-time status report ``<State|MPos:x,y,z|...>`` (positions in degrees for X).

    ``state`` is one of :data:`STATES`, ``substate`` the number after a colon (``Hold:0`` complete,
    ``Hold:1`` decelerating). Exactly one of ``mpos`` / ``wpos`` is set (the ``$10`` mask picks
    which). ``feed`` is the real-time rate in degrees per minute, ``spindle`` in RPM. ``buffer`` is
    ``(planner blocks free, serial RX bytes free)``, ``overrides`` ``(feed %, rapid %, spindle %)``,
    ``pins`` the triggered input pin letters, ``accessories`` the ``A:`` field letters.
    """

    state: str
    substate: int | None = None
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    feed: float | None = None
    spindle: float | None = None
    buffer: tuple[int, int] | None = None
    line_number: int | None = None
    overrides: tuple[int, int, int] | None = None
    pins: str | None = None
    accessories: str | None = None

    def machine_x(self, wco: tuple[float, ...] | None = None) -> float | None:
        """X in machine coordinates (degrees): MPos X, or WPos X + WCO X when ``wco`` is known."""
        if self.mpos is not None:
            return self.mpos[0]
        offset = self.wco if self.wco is not None else wco
        if self.wpos is None or offset is None:
            return None
        return self.wpos[0] + offset[0]

    @property
    def full_state(self) -> str:
        """The state as GRBL prints it, e.g. ``"Hold:0"``."""
        return self.state if self.substate is None else f"{self.state}:{self.substate}"


Message = Ok | Error | Alarm | Welcome | Feedback | Setting | StartupLine | StartupResult | StatusReport


def _numbers(text: str, field: str, line: bytes, count: tuple[int, ...] = (3, 4)) -> tuple[float, ...]:
    if not _NUMBERS.fullmatch(text):
        raise ProtocolError(f"bad numbers in status field {field}: {text!r}", line)
    values = tuple(float(v) for v in text.split(","))
    if len(values) not in count:
        raise ProtocolError(f"status field {field} has {len(values)} values, expected {count}", line)
    return values


def parse_status(text: str, raw: bytes | None = None) -> StatusReport:
    """Parse one status report ``<...>`` (without line end). Raises :class:`ProtocolError`.

    The first field is the state, the second MPos or WPos; the others (WCO, Bf, Ln, F, FS, Ov, Pn,
    A) may come in any order or not at all. An unknown field, a repeated field or a malformed
    number rejects the whole report: a half-understood report could carry a wrong angle.
    """
    line = raw if raw is not None else text.encode("ascii", "replace")
    if not (text.startswith("<") and text.endswith(">")):
        raise ProtocolError(f"status report not enclosed in <>: {text!r}", line)
    fields = text[1:-1].split("|")
    if len(fields) < 2:
        raise ProtocolError(f"status report without position: {text!r}", line)
    m = _STATE.fullmatch(fields[0])
    if not m or m["state"] not in STATES:
        raise ProtocolError(f"unknown machine state {fields[0]!r}", line)
    values: dict[str, object] = {"state": m["state"], "substate": int(m["sub"]) if m["sub"] else None}
    kind, _, data = fields[1].partition(":")
    if kind not in ("MPos", "WPos") or not data:
        raise ProtocolError(f"second status field must be MPos or WPos, got {fields[1]!r}", line)
    values[kind.lower()] = _numbers(data, kind, line)
    seen = {kind}
    for field in fields[2:]:
        kind, sep, data = field.partition(":")
        if not sep or kind in seen:
            raise ProtocolError(f"bad or repeated status field {field!r}", line)
        seen.add(kind)
        if kind in ("MPos", "WPos"):
            raise ProtocolError(f"second position field {field!r}", line)
        elif kind == "WCO":
            values["wco"] = _numbers(data, kind, line)
        elif kind == "Bf":
            blocks, rx = _numbers(data, kind, line, (2,))
            values["buffer"] = (int(blocks), int(rx))
        elif kind == "Ln":
            values["line_number"] = int(_numbers(data, kind, line, (1,))[0])
        elif kind == "F":
            values["feed"] = _numbers(data, kind, line, (1,))[0]
        elif kind == "FS":
            values["feed"], values["spindle"] = _numbers(data, kind, line, (2,))
        elif kind == "Ov":
            values["overrides"] = tuple(int(v) for v in _numbers(data, kind, line, (3,)))
        elif kind == "Pn":
            if not data or not _PINS.fullmatch(data):
                raise ProtocolError(f"bad pin field {field!r}", line)
            values["pins"] = data
        elif kind == "A":
            if not data or not _ACCESSORIES.fullmatch(data):
                raise ProtocolError(f"bad accessory field {field!r}", line)
            values["accessories"] = data
        else:
            raise ProtocolError(f"unknown status field {field!r}", line)
    return StatusReport(**values)  # type: ignore[arg-type]


def parse_line(raw: bytes | str) -> Message | None:
    """Parse one line received from GRBL (line end optional). ``None`` for an empty line.

    Raises :class:`ProtocolError` for a non-printable byte anywhere in the line and for any text
    that is not one of the GRBL 1.1 message types (see the module docstring).
    """
    if isinstance(raw, str):
        raw = raw.encode("latin-1", "replace")
    line = raw.rstrip(b"\r\n")
    for i, byte in enumerate(line):
        if not 0x20 <= byte <= 0x7E:
            raise ProtocolError(f"non-printable byte 0x{byte:02x} at column {i}", bytes(raw))
    text = line.decode("ascii")
    if text == "":
        return None
    if text == "ok":
        return Ok()
    if text.startswith("<"):
        return parse_status(text, bytes(raw))
    if m := _ERROR.fullmatch(text):
        return Error(int(m["code"]))
    if m := _ALARM.fullmatch(text):
        return Alarm(int(m["code"]))
    if m := _BANNER.fullmatch(text):
        return Welcome(m["version"])
    if m := _FEEDBACK.fullmatch(text):
        if m["kind"] not in FEEDBACK_KINDS:
            raise ProtocolError(f"unknown feedback message kind {m['kind']!r}", bytes(raw))
        return Feedback(m["kind"], m["text"])
    if m := _STARTUP_LINE.fullmatch(text):
        return StartupLine(int(m["index"]), m["line"])
    if m := _SETTING.fullmatch(text):
        return Setting(int(m["number"]), float(m["value"]))
    if m := _STARTUP_RESULT.fullmatch(text):
        return StartupResult(m["line"], m["status"])
    raise ProtocolError(f"not a GRBL 1.1 message: {text!r}", bytes(raw))


@dataclass(frozen=True)
class BuildInfo:
    """What ``$I`` reports: ``[VER:1.1h.20190830:user text]`` and ``[OPT:V,15,128]``."""

    version: str  # "1.1h"
    build_date: str  # "20190830"
    user_text: str
    options: str  # raw OPT text, e.g. "V,15,128"


def parse_build_info(messages: list[Message]) -> BuildInfo:
    """Build info from the feedback lines ``$I`` answered with. Raises :class:`ProtocolError`."""
    ver = next((m for m in messages if isinstance(m, Feedback) and m.kind == "VER"), None)
    opt = next((m for m in messages if isinstance(m, Feedback) and m.kind == "OPT"), None)
    if ver is None:
        raise ProtocolError("$I answer has no [VER:...] line")
    version_part, _, user_text = ver.text.partition(":")
    m = re.fullmatch(r"v?(?P<version>\d+\.\d+[a-z]?)\.(?P<date>\d{8})", version_part)
    if not m:
        raise ProtocolError(f"unparseable build version {ver.text!r}")
    return BuildInfo(m["version"], m["date"], user_text, opt.text if opt else "")
