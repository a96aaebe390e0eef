"""GRBL 1.1 firmware behaviour for a one-axis rotary table, driven by simulated time, with no I/O.

:class:`Firmware` takes the bytes a host sends and the current simulated time (seconds) and returns
the bytes GRBL would send back. The pseudo-terminal server in :mod:`.simulator` feeds it; tests can
also drive it directly.

What is modelled, following the GRBL 1.1h sources and docs:

- Line protocol: whitespace and ``(...)``/``;`` comments stripped, upper-cased, 80-character line
  limit (``error:11``), an ``ok`` or ``error:N`` per line (an empty line answers ``ok``; so does each
  of ``\\r`` and ``\\n``, which is why senders end lines with ``\\n`` alone).
- Real-time bytes anywhere in the stream: ``?`` status, ``!`` feed hold, ``~`` resume, ``0x18``
  soft reset; bytes >= 0x80 (override commands) are accepted and ignored. The bytes of one
  :meth:`Firmware.receive` call arrive as one burst, the way GRBL's serial interrupt takes them in
  before its main loop gets to the lines: a ``?`` is answered before the ``ok`` of a line sent
  ahead of it in the burst (one report for several ``?``), and a Ctrl-X loses every line byte still
  buffered, before it and after it (GRBL flushes its input on reset).
- ``$`` commands: ``$`` help, ``$$`` settings, ``$N=value`` (with GRBL's checks), ``$G``, ``$#``,
  ``$I`` / ``$I=text``, ``$N``, ``$X`` unlock, ``$H`` homing (status queries go unanswered while
  homing, as in GRBL). ``$C``, ``$J=``, ``$SLP``, ``$RST`` and ``$Nx=`` are not modelled (``error:3``).
- G-code: ``G0``/``G1`` moves on X (degrees), ``F`` (deg/min, ``error:22`` when undefined for G1),
  ``G90``/``G91``, ``G17``, ``G21``, ``G54``, ``G94``, ``G92``/``G92.1`` (the coordinate offset, in
  work coordinates, that the ``WCO`` field reports), ``M3``-``M5``/``M7``-``M9`` (no spindle or
  coolant on a turntable: accepted, no effect), ``N``, ``S``, ``T``. GRBL's other words fail with the
  code GRBL gives for the same mistake (1, 2, 4, 20, 21, 23, 24, 25, 26, 27, 36); G-codes GRBL knows
  but this model does not (arcs, G4, G10, G28, probing, G20 ...) answer ``error:20``. Y and Z words
  are accepted and their coordinates jump (only X is a motor here).
- Status reports follow ``$10``: bit 0 set reports ``MPos``, clear ``WPos`` (MPos - WCO); bit 1
  adds ``Bf:`` (planner blocks free of 15, serial bytes free of 128). ``WCO:`` comes on the first
  report after a reset and an offset change, then every 10 reports idle / 30 busy; ``Ov:`` on the
  report after it and every 10 / 20 (GRBL's report.c counters).
- Motion: each block runs a trapezoidal profile (:class:`~.motion.Trapezoid`) from rest to rest at
  ``min(F, $110)`` and ``$120``; consecutive blocks do not blend (GRBL's junction speeds are not
  modelled) and the planner queue is unbounded. Position is quantised to ``$100`` steps per degree
  when reported.
- States: Idle, Run, Hold:1 (decelerating) / Hold:0 (stopped), Home, Alarm. With homing enabled
  (``$22=1``, the default) power-up is locked in Alarm (``[MSG:'$H'|'$X' to unlock]``); with it
  disabled ``$H`` answers ``error:5``. A status query during a homing cycle is answered when the
  cycle ends. A soft reset while moving or decelerating sends ``ALARM:3`` (``ALARM:6`` while
  homing), then the banner, and locks; G-code then answers ``error:9`` until ``$X``/``$H``. An
  alarm survives a soft reset.
- Settings: :data:`DEFAULT_SETTINGS` are a configured turntable's (fast, homing on, an index
  switch); ``factory=True`` starts from :data:`FACTORY_SETTINGS`, GRBL 1.1h's own defaults with a
  fresh EEPROM (``error:7`` and a ``$$`` dump before the first banner) and no switch wired, so a
  homing cycle fails as grbl-sim's does.

Fault hooks (set by :class:`~.simulator.SimulatedTurntable`): ``stall_at_deg`` / :meth:`stall`
freeze the platter while the state stays Run, ``drop_ok`` swallows that many ``ok`` lines,
``noise`` emits that many garbage bursts around status reports, ``disconnect_at_deg`` asks the
server to pull the cable when the platter passes that angle, :meth:`raise_alarm` pushes an
``ALARM:N`` at once, ``homing_alarm`` makes every homing cycle fail with that alarm (8: the switch
never clears on pull-off, as grbl-sim's inputs that always read triggered; 9: no switch found
within 1.5 x ``$130``): ``ALARM:N``, then the ``ok`` of ``$H``, then a reset banner, locked, lines
sent behind ``$H`` lost. ``hung`` makes the controller answer nothing at all until its next
power-up (a crashed microcontroller behind a USB adapter that stays plugged in; reopening the port
reboots it). ``corrupt`` damages the next status reports, one :data:`CORRUPTIONS` kind each
(:func:`corrupt_report`).
"""

from __future__ import annotations

import math
import random
import re
from collections import deque
from dataclasses import dataclass

from . import grbl
from .motion import Trapezoid

VERSION = "1.1h"
BUILD_DATE = "20190830"
BANNER = f"\r\nGrbl {VERSION} ['$' for help]\r\n".encode("ascii")
UNLOCK_HINT = b"[MSG:'$H'|'$X' to unlock]\r\n"
HELP = b"[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]\r\n"
LINE_LIMIT = 80  # characters per line (GRBL's LINE_BUFFER_SIZE)

#: GRBL 1.1 settings (numbers and defaults) as a turntable would be configured: X in degrees,
#: 100 steps/deg, 3600 deg/min max rate, 30 deg/s^2 acceleration, homing enabled.
DEFAULT_SETTINGS: dict[int, float] = {
    0: 10,
    1: 25,
    2: 0,
    3: 0,
    4: 0,
    5: 0,
    6: 0,
    10: 1,
    11: 0.010,
    12: 0.002,
    13: 0,
    20: 0,
    21: 0,
    22: 1,
    23: 0,
    24: 100.0,
    25: 1800.0,
    26: 250,
    27: 1.0,
    30: 1000,
    31: 0,
    32: 0,
    100: 100.0,
    101: 250.0,
    102: 250.0,
    110: 3600.0,
    111: 500.0,
    112: 500.0,
    120: 30.0,
    121: 10.0,
    122: 10.0,
    130: 360.0,
    131: 200.0,
    132: 200.0,
}
#: GRBL 1.1h's own defaults (defaults.h, DEFAULTS_GENERIC), what a fresh EEPROM holds: X reads as
#: 250 steps/deg, 500 deg/min, 10 deg/s^2, homing off; a 360-degree turn takes at least 44 s.
FACTORY_SETTINGS: dict[int, float] = {
    0: 10,
    1: 25,
    2: 0,
    3: 0,
    4: 0,
    5: 0,
    6: 0,
    10: 1,
    11: 0.010,
    12: 0.002,
    13: 0,
    20: 0,
    21: 0,
    22: 0,
    23: 0,
    24: 25.0,
    25: 500.0,
    26: 250,
    27: 1.0,
    30: 1000,
    31: 0,
    32: 0,
    100: 250.0,
    101: 250.0,
    102: 250.0,
    110: 500.0,
    111: 500.0,
    112: 500.0,
    120: 10.0,
    121: 10.0,
    122: 10.0,
    130: 200.0,
    131: 200.0,
    132: 200.0,
}
_INTEGER_SETTINGS = {0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32}
PLANNER_BLOCKS = 15  # blocks free in an empty planner ([OPT:V,15,128])
RX_BYTES = 128  # serial input bytes free when empty

# G-codes GRBL 1.1 accepts, by modal group; only the `_MODELLED` ones do something here.
_G_GROUPS: dict[float, str] = {
    **{g: "motion" for g in (0, 1, 2, 3, 38.2, 38.3, 38.4, 38.5, 80)},
    **{g: "nonmodal" for g in (4, 10, 28, 28.1, 30, 30.1, 53, 92, 92.1)},
    17: "plane",
    18: "plane",
    19: "plane",
    90: "distance",
    91: "distance",
    91.1: "arc_distance",
    93: "feed_mode",
    94: "feed_mode",
    20: "units",
    21: "units",
    40: "cutter",
    43.1: "tool_length",
    49: "tool_length",
    **{g: "wcs" for g in (54, 55, 56, 57, 58, 59)},
    61: "control",
}
_G_MODELLED = {0, 1, 17, 21, 54, 90, 91, 92, 92.1, 94}
_M_GROUPS: dict[int, str] = {
    0: "stop",
    1: "stop",
    2: "stop",
    30: "stop",
    3: "spindle",
    4: "spindle",
    5: "spindle",
    7: "coolant",
    8: "coolant",
    9: "coolant",
}
_M_MODELLED = {3, 4, 5, 7, 8, 9}
_WORD = re.compile(r"([A-Z])([+-]?(?:\d+\.?\d*|\.\d+))?")
_FLOAT_PREFIX = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)")


#: Ways :func:`corrupt_report` damages a status report (the ``corrupt`` fault hook).
CORRUPTIONS = ("byte", "cut", "digit")
_REPORT_X = re.compile(rb"^<[A-Za-z]+(?::\d)?\|[MW]Pos:-?(?=\d)")


def corrupt_report(report: bytes, kind: str) -> bytes:
    """``report`` (a status line with its ``\\r\\n``) damaged as line noise would damage it:
    ``byte`` puts a non-printable byte in its middle, ``cut`` loses its second half (the line end
    survives), ``digit`` prefixes the X value with a 7, a well-formed report 700 or more degrees
    away (an angle no platter can reach between two polls)."""
    body = report.rstrip(b"\r\n")
    if kind == "byte":
        return body[: len(body) // 2] + b"\x9c" + body[len(body) // 2 :] + b"\r\n"
    if kind == "cut":
        return body[: len(body) // 2] + b"\r\n"
    if kind == "digit":
        m = _REPORT_X.match(body)
        return body[: m.end()] + b"7" + body[m.end() :] + b"\r\n" if m else report
    raise ValueError(f"unknown corruption {kind!r} (one of {', '.join(CORRUPTIONS)})")


def _axes(values) -> str:
    """Axis values as GRBL prints them: ``0.000,0.000,0.000``."""
    return ",".join(f"{v:.3f}" for v in values)


class _Fail(Exception):
    """Internal: a command failed with GRBL error ``code``."""

    def __init__(self, code: int):
        self.code = code


@dataclass
class _Block:
    """One queued move: absolute X target (deg) at ``rate`` (deg/s)."""

    target: float
    rate: float


@dataclass
class _Segment:
    """The profile being executed: starts at sim time ``t0`` at angle ``x0`` going ``sign``."""

    kind: str  # "move" or "hold" (the deceleration of a feed hold)
    t0: float
    x0: float
    sign: float
    profile: Trapezoid

    @property
    def t_end(self) -> float:
        return self.t0 + self.profile.duration

    def x_at(self, t: float) -> float:
        return self.x0 + self.sign * self.profile.position(t - self.t0)

    def crossing(self, angle: float, t_from: float, t_to: float) -> float | None:
        """Sim time in (t_from, t_to] at which this segment passes ``angle``, if it does."""
        a, b = self.x_at(t_from), self.x_at(t_to)
        lo, hi = min(a, b), max(a, b)
        if not (lo < angle <= hi or (a == angle and t_from == self.t0 and b != a)):
            return None
        return self.t0 + self.profile.time_at(abs(angle - self.x0))


class Firmware:
    """The state of one simulated GRBL 1.1 controller (see the module docstring).

    All times are simulated seconds; callers pass ``now`` and must never pass a smaller value than
    before. Not thread-safe: the owner serialises calls.
    """

    def __init__(self, settings: dict[int, float] | None = None, *, seed: int = 0, factory: bool = False):
        self.settings: dict[int, float] = dict(FACTORY_SETTINGS if factory else DEFAULT_SETTINGS)
        if settings:
            self.settings.update(settings)
        self.build_text = "" if factory else "Layerscan simulated turntable"
        self.rng = random.Random(seed)
        # A fresh EEPROM: the first power-up reports the failed read and dumps the defaults.
        self._fresh_eeprom = factory
        # Fault hooks (see module docstring).
        self.stall_at_deg: float | None = None
        self.disconnect_at_deg: float | None = None
        self.disconnect_requested = False
        self.drop_ok = 0
        self.noise = 0
        self.homing_alarm: int | None = 8 if factory else None  # no switch wired at the factory
        self.hung = False
        self.corrupt: deque[str] = deque()  # damage kinds for the next status reports
        self.power_on(0.0)

    # ------------------------------------------------------------------ state

    def power_on(self, now: float) -> bytes:
        """Power-up: position 0, empty planner, Alarm if homing is enabled. Returns the banner
        (after ``error:7`` and a settings dump on the first power-up with a fresh EEPROM)."""
        self.x = 0.0  # deg, position while no segment runs (else the segment's start)
        self.y = self.z = 0.0
        self.hung = False  # a reboot cures a crashed board
        self.alarm = bool(self.settings[22])
        self.stalled_x: float | None = None  # frozen angle while stalled
        self._segment: _Segment | None = None
        self._block: _Block | None = None
        self._blocks: deque[_Block] = deque()
        self._hold: str | None = None  # None, "decel" (Hold:1) or "done" (Hold:0)
        self._homing_until: float | None = None
        self._deferred: deque[str | None] = deque()  # lines received while homing
        self._status_deferred = False  # a `?` came during the homing cycle
        self._line = bytearray()
        self._overflow = False
        self._now = now
        self._reset_modal()
        self._wco_counter = self._ovr_counter = 0  # report.c's refresh counters
        boot = b""
        if self._fresh_eeprom:
            self._fresh_eeprom = False
            boot = self._error(7) + self._settings_dump()
        return boot + BANNER + (UNLOCK_HINT if self.alarm else b"")

    def _reset_modal(self) -> None:
        # gc_init(): what a reset restores (it zeroes the G92 offset too).
        self.g92 = [0.0, 0.0, 0.0]  # G92 coordinate offset per axis (deg for X)
        self.feed = 0.0  # deg/min
        self.motion_mode = 0
        self.absolute = True
        self.planned_x = self.position(self._now)

    @property
    def moving(self) -> bool:
        """True while a block runs (including a stalled one) or a hold decelerates."""
        return self._segment is not None or self.stalled_x is not None

    def position(self, now: float) -> float:
        """True platter angle (deg) at sim time ``now`` (not quantised)."""
        if self.stalled_x is not None:
            return self.stalled_x
        if self._segment is not None:
            return self._segment.x_at(now)
        return self.x

    def velocity(self, now: float) -> float:
        """Speed the step generator runs at (deg/s, >= 0) at sim time ``now``."""
        if self._segment is None:
            return 0.0
        if self.stalled_x is not None:
            # A stalled motor: the steps keep coming, the platter does not move.
            return self._segment.profile.peak
        return self._segment.profile.velocity(now - self._segment.t0)

    def state_name(self) -> str:
        """The state as a status report prints it: Idle, Run, Hold:0, Hold:1, Home, Alarm."""
        if self._homing_until is not None:
            return "Home"
        if self.alarm:
            return "Alarm"
        if self._hold == "decel":
            return "Hold:1"
        if self._hold == "done":
            return "Hold:0"
        if self._segment is not None or self._block is not None or self._blocks:
            return "Run"
        return "Idle"

    def next_event(self) -> float | None:
        """Sim time of the next event that produces output or needs action by the server."""
        times = []
        if self._homing_until is not None:
            times.append(self._homing_until)
        seg = self._segment
        if seg is not None and self.stalled_x is None and self.disconnect_at_deg is not None:
            t = seg.crossing(self.disconnect_at_deg, self._now, seg.t_end)
            if t is not None:
                times.append(t)
        return min(times) if times else None

    def stall(self, now: float, on: bool = True) -> None:
        """Freeze the platter now while the controller keeps reporting Run (``on=False`` frees it:
        the rest of the block then runs as a new move from rest)."""
        self.advance(now)
        if on:
            if self._segment is not None and self.stalled_x is None:
                self.stalled_x = self.position(now)
            elif self._segment is None:
                self.stall_at_deg = self.x  # stall as soon as the next move starts
        elif self.stalled_x is not None:
            self.x, self.stalled_x = self.stalled_x, None
            if self._segment is not None and self._block is not None:
                self._start_move(now, self._block.target, self._block.rate)

    # ------------------------------------------------------------------ time

    def advance(self, now: float) -> bytes:
        """Run the model forward to sim time ``now``; returns any output that became due."""
        out = bytearray()
        now = max(now, self._now)
        while True:
            if self._homing_until is not None:
                if self._homing_until > now:
                    break
                self._now = self._homing_until
                out += self._end_homing()
                continue
            seg = self._segment
            if seg is None or self.stalled_x is not None:
                break
            end = min(seg.t_end, now)
            if self.stall_at_deg is not None and seg.kind == "move":
                t = seg.crossing(self.stall_at_deg, self._now, end)
                if t is not None:
                    self.stalled_x, self.stall_at_deg = self.stall_at_deg, None
                    self._now = t
                    break
            if self.disconnect_at_deg is not None:
                if seg.crossing(self.disconnect_at_deg, self._now, end) is not None:
                    self.disconnect_at_deg = None
                    self.disconnect_requested = True
            if seg.t_end > now:
                break
            # The segment ended at t_end; what follows starts from rest at that instant.
            self._now = seg.t_end
            self.x = seg.x_at(seg.t_end)
            self._segment = None
            if seg.kind == "hold":
                self._hold = "done"
                break
            self.x = self._block.target if self._block else self.x
            self._block = None
            self._start_next(seg.t_end)
        self._now = now
        return b"" if self.hung else bytes(out)

    def _start_next(self, t: float) -> None:
        while self._blocks and self._segment is None and self._hold is None:
            block = self._blocks.popleft()
            self._block = block
            if not self._start_move(t, block.target, block.rate):
                self._block = None

    def _start_move(self, t: float, target: float, rate: float) -> bool:
        distance = abs(target - self.x)
        if distance < 1e-9:
            self.x = target
            return False
        profile = Trapezoid(distance, rate, self.settings[120])
        self._segment = _Segment("move", t, self.x, math.copysign(1.0, target - self.x), profile)
        return True

    # ------------------------------------------------------------------ input

    def receive(self, data: bytes, now: float) -> bytes:
        """Feed one burst of bytes from the host at sim time ``now``; returns GRBL's answer bytes.

        Like GRBL's serial interrupt, the whole burst is taken in before the main loop runs: ``!``
        and ``~`` act at once, ``?`` is answered at the main loop's next check (one report however
        many came), which comes before it executes the burst's lines, and Ctrl-X resets at once,
        flushing every line byte still buffered.
        """
        if self.hung:
            return b""
        out = bytearray(self.advance(now))
        status = False
        lines: list[str | None] = []  # complete lines; None for one past the line limit
        for byte in data:
            char = bytes((byte,))
            if char == grbl.STATUS_QUERY:
                status = True
            elif char == grbl.FEED_HOLD:
                self._feed_hold(now)
            elif char == grbl.CYCLE_START:
                self._resume(now)
            elif char == grbl.SOFT_RESET:
                return bytes(out + self.soft_reset(now))  # the rest of the burst is flushed too
            elif byte >= 0x80:
                pass  # extended-ASCII real-time overrides: accepted, not modelled
            elif char in b"\r\n":
                lines.append(None if self._overflow else self._line.decode("ascii"))
                self._line.clear()
                self._overflow = False
            elif byte <= 0x20:
                pass  # whitespace and control characters are dropped by GRBL's reader
            elif len(self._line) >= LINE_LIMIT:
                self._overflow = True
            else:
                self._line.append(byte)
        if status:
            if self._homing_until is None:
                out += self._status(now)
            else:
                self._status_deferred = True  # the homing cycle checks it at its end
        for line in lines:
            if self._homing_until is not None:
                self._deferred.append(line)  # GRBL reads nothing while homing
            else:
                out += self._line_answer(line)
        return bytes(out)

    def _line_answer(self, line: str | None) -> bytes:
        return self._error(11) if line is None else self._execute(line)

    def soft_reset(self, now: float) -> bytes:
        """Ctrl-X: stop at once, flush the planner, restore G-code modes, print the banner.

        Resetting while the platter moves (or decelerates, or homes) loses steps: GRBL reports
        ``ALARM:3`` (``ALARM:6`` while homing) and locks until ``$X`` / ``$H``.
        """
        if self.hung:
            return b""
        self.advance(now)
        out = bytearray()
        if self._homing_until is not None:
            out += b"ALARM:6\r\n"
            self.alarm = True
        elif self.moving or self._hold == "decel":
            out += b"ALARM:3\r\n"
            self.alarm = True
        return bytes(out + self._reset(now))

    def _reset(self, now: float) -> bytes:
        """What every reset does once the alarm (if any) is set: stop, flush, print the banner."""
        self.x = self.position(now)
        self.stalled_x = None
        self.stall_at_deg = None
        self._segment = None
        self._block = None
        self._blocks.clear()
        self._hold = None
        self._homing_until = None
        self._deferred.clear()
        self._status_deferred = False
        self._line.clear()
        self._overflow = False
        self._reset_modal()
        self._wco_counter = self._ovr_counter = 0
        return BANNER + (UNLOCK_HINT if self.alarm else b"")

    def raise_alarm(self, code: int, now: float) -> bytes:
        """An asynchronous alarm (e.g. 1: a hard limit switch hit): halt at once, report
        ``ALARM:<code>`` and lock. Limit alarms add ``[MSG:Reset to continue]``; GRBL's refusal to
        answer anything until that reset is not modelled (status and ``$X`` keep working)."""
        self.advance(now)
        self.x = self.position(now)
        self.stalled_x = None
        self._segment = None
        self._block = None
        self._blocks.clear()
        self._hold = None
        self.planned_x = self.x
        self.alarm = True
        return f"ALARM:{code}\r\n".encode("ascii") + (b"[MSG:Reset to continue]\r\n" if code in (1, 2) else b"")

    def _feed_hold(self, now: float) -> None:
        if self.alarm or self._homing_until is not None or self._hold is not None:
            return
        seg = self._segment
        if seg is None or self.stalled_x is not None:
            # Idle: GRBL still enters Hold (complete). Stalled: nothing to decelerate.
            self._hold = "done"
            return
        v = seg.profile.velocity(now - seg.t0)
        x = seg.x_at(now)
        remaining = abs(self._block.target - x) if self._block else 0.0
        distance = min(v * v / (2 * self.settings[120]), remaining)
        if v <= 0 or distance <= 0:
            self.x, self._segment, self._hold = x, None, "done"
            return
        self._segment = _Segment("hold", now, x, seg.sign, Trapezoid(distance, v, self.settings[120], v0=v))
        self._hold = "decel"

    def _resume(self, now: float) -> None:
        if self._hold != "done":
            return  # GRBL ignores a cycle start until the hold has come to rest
        self._hold = None
        if self.stalled_x is not None:
            return
        if self._block is not None and self._start_move(now, self._block.target, self._block.rate):
            return
        self._block = None
        self._start_next(now)

    # ------------------------------------------------------------------ output

    def _ok(self) -> bytes:
        if self.drop_ok > 0:
            self.drop_ok -= 1
            return b""
        return b"ok\r\n"

    @staticmethod
    def _error(code: int) -> bytes:
        return f"error:{code}\r\n".encode("ascii")

    def _status(self, now: float) -> bytes:
        steps = self.settings[100] or 1.0
        mpos = (round(self.position(now) * steps) / steps, self.y, self.z)
        wco = self.g92  # G54 is all zero here: the work offset is the G92 one
        mask = int(self.settings[10])
        pos = mpos if mask & 1 else tuple(m - w for m, w in zip(mpos, wco))
        state = self.state_name()
        fields = [state, ("MPos:" if mask & 1 else "WPos:") + _axes(pos)]
        if mask & 2:
            queued = len(self._blocks) + (self._block is not None)
            fields.append(f"Bf:{max(0, PLANNER_BLOCKS - queued)},{RX_BYTES}")
        fields.append(f"FS:{self.velocity(now) * 60.0:.0f},0")
        # report.c: WCO when its counter runs out (at once after a reset or an offset change,
        # then every 10 reports idle, 30 busy), the overrides on the report after it and then
        # every 10 / 20.
        busy = state not in ("Idle", "Alarm")
        if self._wco_counter > 0:
            self._wco_counter -= 1
        else:
            self._wco_counter = (30 if busy else 10) - 1
            self._ovr_counter = self._ovr_counter or 1
            fields.append("WCO:" + _axes(wco))
        if self._ovr_counter > 0:
            self._ovr_counter -= 1
        else:
            self._ovr_counter = (20 if busy else 10) - 1
            fields.append("Ov:100,100,100")
        report = ("<" + "|".join(fields) + ">\r\n").encode("ascii")
        if self.corrupt:
            return corrupt_report(report, self.corrupt.popleft())
        if self.noise > 0:
            self.noise -= 1
            return self._garbage(report)
        return report

    def _garbage(self, report: bytes) -> bytes:
        """Line noise around a status report: a junk line before it, or the report itself mangled
        by a non-printable byte (so it can never parse as a position)."""
        junk_bytes = [b for b in range(256) if b not in (0x0A, 0x0D) and not 0x20 <= b <= 0x7E]
        junk = bytes(self.rng.choice(junk_bytes) for _ in range(self.rng.randint(1, 8)))
        if self.rng.random() < 0.5:
            return junk + b"\r\n" + report
        cut = self.rng.randint(1, len(report) - 3)
        return report[:cut] + junk + report[cut:]

    # ------------------------------------------------------------------ lines

    def _execute(self, raw: str) -> bytes:
        line = re.sub(r"\([^)]*\)|;.*", "", raw).replace(" ", "").upper()
        try:
            if line == "":
                return self._ok()
            if line.startswith("$"):
                text = self._system(line)
                # None: the answer comes later (`$H` says ok when the homing cycle ends).
                return b"" if text is None else text + self._ok()
            if self.alarm:
                raise _Fail(9)
            self._gcode(line)
            return self._ok()
        except _Fail as fail:
            return self._error(fail.code)

    def _system(self, line: str) -> bytes | None:
        state = self.state_name()
        idle_or_alarm = state in ("Idle", "Alarm")
        cmd = line[1:]
        if cmd == "":
            return HELP
        if cmd.startswith("J"):
            if state not in ("Idle",):
                raise _Fail(8)
            raise _Fail(3)  # jogging not modelled
        if cmd[0] in "$GCX":
            if len(cmd) != 1:
                raise _Fail(3)
            if cmd == "$":
                if state.startswith(("Run", "Hold")):
                    raise _Fail(8)
                return self._settings_dump()
            if cmd == "G":
                return (
                    f"[GC:G{self.motion_mode} G54 G17 G21 G{90 if self.absolute else 91} G94 "
                    f"M5 M9 T0 F{self.feed:g} S0]\r\n"
                ).encode("ascii")
            if cmd == "C":
                raise _Fail(3)  # check mode not modelled
            if self.alarm:  # $X
                self.alarm = False
                return b"[MSG:Caution: Unlocked]\r\n"
            return b""
        if not idle_or_alarm:
            raise _Fail(8)
        if cmd == "#":
            names = ["G54", "G55", "G56", "G57", "G58", "G59", "G28", "G30"]
            text = "".join(f"[{n}:0.000,0.000,0.000]\r\n" for n in names)
            text += f"[G92:{_axes(self.g92)}]\r\n"
            return (text + "[TLO:0.000]\r\n[PRB:0.000,0.000,0.000:0]\r\n").encode("ascii")
        if cmd[0] == "H":
            if not self.settings[22]:
                raise _Fail(5)  # homing disabled: GRBL checks this before anything else
            if len(cmd) != 1:
                raise _Fail(3)
            self._start_homing()
            return None
        if cmd[0] == "I":
            if len(cmd) == 1:
                return (f"[VER:{VERSION}.{BUILD_DATE}:{self.build_text}]\r\n[OPT:V,15,128]\r\n").encode("ascii")
            if cmd[1] != "=":
                raise _Fail(3)
            self.build_text = cmd[2:]  # upper-cased, as GRBL stores it
            return b""
        if cmd == "N":
            return b"$N0=\r\n$N1=\r\n"
        if cmd[0] in "NSR":
            raise _Fail(3)  # startup lines, sleep and restore not modelled
        return self._store_setting(cmd)

    def _store_setting(self, cmd: str) -> bytes:
        m = _FLOAT_PREFIX.match(cmd)
        if not m:
            raise _Fail(2)
        rest = cmd[m.end() :]
        if not rest.startswith("="):
            raise _Fail(3)
        v = _FLOAT_PREFIX.fullmatch(rest[1:])
        if not v:
            raise _Fail(2)
        number, value = float(m.group()), float(v.group())
        if number > 255 or number != int(number) or int(number) not in self.settings:
            raise _Fail(3)
        number = int(number)
        if value < 0:
            raise _Fail(4)
        if number == 0 and value < 3:
            raise _Fail(6)
        if number == 20 and value and not self.settings[22]:
            raise _Fail(10)
        if number in (100, 110, 120) and value <= 0:
            raise _Fail(3)
        self.settings[number] = int(value) if number in _INTEGER_SETTINGS else value
        return b""

    def _settings_dump(self) -> bytes:
        lines = []
        for number, value in sorted(self.settings.items()):
            if number in _INTEGER_SETTINGS:
                lines.append(f"${number}={int(value)}\r\n")
            else:
                lines.append(f"${number}={value:.3f}\r\n")
        return "".join(lines).encode("ascii")

    def _start_homing(self) -> None:
        s = self.settings
        if self.homing_alarm == 9:
            # No switch: the search gives up after 1.5 x max travel ($130) at the seek rate.
            seconds = 1.5 * s[130] / (s[25] / 60.0)
        elif self.homing_alarm is not None:
            # A switch that never clears: it "finds" it at once, then fails the $27 pull-off.
            seconds = s[27] / (s[24] / 60.0) + s[26] / 1000.0
        else:
            # The platter seeks back to its index switch at $25 (deg/min), then locates it at $24
            # over twice the $27 pull-off, plus the $26 debounce (ms): GRBL's two-phase cycle.
            travel = abs(math.fmod(self.position(self._now), 360.0))
            seconds = travel / (s[25] / 60.0) + 2 * s[27] / (s[24] / 60.0) + 2 * s[26] / 1000.0
        self._homing_until = self._now + seconds

    def _end_homing(self) -> bytes:
        """The homing cycle's end (at ``self._now``): the ``ok`` of ``$H`` and the lines that
        waited behind it, or, when it fails, the alarm, that ``ok`` and a reset that loses them."""
        self._homing_until = None
        if self.homing_alarm is not None:
            self.alarm = True
            out = f"ALARM:{self.homing_alarm}\r\n".encode("ascii") + self._ok()
            return out + self._reset(self._now)
        self.x = self.planned_x = 0.0
        self.alarm = False
        out = bytearray()
        if self._status_deferred:  # mc_homing_cycle's last real-time check answers it
            self._status_deferred = False
            out += self._status(self._now)
        out += self._ok()
        while self._deferred and self._homing_until is None:
            out += self._line_answer(self._deferred.popleft())
        return bytes(out)

    def _gcode(self, line: str) -> None:
        words: dict[str, float] = {}
        g_groups: dict[str, float] = {}
        m_groups: dict[str, int] = {}
        pos = 0
        while pos < len(line):
            m = _WORD.match(line, pos)
            if not m or m.start() != pos:
                raise _Fail(1)  # a word must start with a letter
            letter, number = m.group(1), m.group(2)
            if number is None:
                raise _Fail(2)
            value = float(number)
            pos = m.end()
            if letter == "G":
                code = round(value, 1)
                if code not in _G_GROUPS:
                    raise _Fail(23 if code != int(code) and int(code) in _G_GROUPS else 20)
                group = _G_GROUPS[code]
                if group in g_groups:
                    raise _Fail(21)
                g_groups[group] = code
            elif letter == "M":
                if value != int(value) or int(value) not in _M_GROUPS:
                    raise _Fail(20)
                group = _M_GROUPS[int(value)]
                if group in m_groups:
                    raise _Fail(21)
                m_groups[group] = int(value)
            elif letter in "FIJKLNPRSTXYZ":
                if letter in words:
                    raise _Fail(25)
                words[letter] = value
            else:
                raise _Fail(20)
        if "N" in words and not (words["N"] == int(words["N"]) and 0 <= words["N"] <= 9999999):
            raise _Fail(27)
        if "F" in words and words["F"] < 0:
            raise _Fail(4)
        if "T" in words and words["T"] < 0:
            raise _Fail(4)
        if set(words) & set("IJKLPR"):
            raise _Fail(36)
        for code in g_groups.values():
            if code not in _G_MODELLED:
                raise _Fail(20)
        for code in m_groups.values():
            if code not in _M_MODELLED:
                raise _Fail(20)
        self._run_block(words, g_groups)

    def _run_block(self, words: dict[str, float], g_groups: dict[str, float]) -> None:
        """Execute one parsed block. Everything is validated before any state changes: GRBL
        blocks are all-or-nothing."""
        feed = words.get("F", self.feed)
        motion = int(g_groups.get("motion", self.motion_mode))
        absolute = {90: True, 91: False}.get(int(g_groups.get("distance", 0)), self.absolute)
        axes = [a for a in "XYZ" if a in words]
        offset = g_groups.get("nonmodal")  # 92 (set the G92 offset) or 92.1 (clear it)
        if offset == 92:
            if not axes:
                raise _Fail(26)  # G92 needs axis words
            if "motion" in g_groups:
                raise _Fail(24)  # both G92 and the motion would use the axis words
        elif axes and motion == 1 and feed <= 0:
            raise _Fail(22)
        self.feed, self.motion_mode, self.absolute = feed, motion, absolute
        if offset is not None:
            self._set_offset(words if offset == 92 else None)
            if offset == 92:
                return
        planned = [self.planned_x, self.y, self.z]
        for i, a in enumerate("XYZ"):
            if a in words:  # work coordinates in G90 (machine = work + offset), relative in G91
                planned[i] = words[a] + self.g92[i] if absolute else planned[i] + words[a]
        self.y, self.z = planned[1], planned[2]
        if "X" in words:
            max_rate = self.settings[110] / 60.0
            rate = max_rate if motion == 0 else min(feed / 60.0, max_rate)
            self.planned_x = planned[0]
            self._blocks.append(_Block(planned[0], rate))
            if self._segment is None and self._block is None and self._hold is None:
                self._start_next(self._now)

    def _set_offset(self, words: dict[str, float] | None) -> None:
        """G92 (``words``: the work coordinates the planned position is to have; always absolute)
        or G92.1 (``None``: clear). The next status report carries the new WCO."""
        planned = (self.planned_x, self.y, self.z)
        for i, a in enumerate("XYZ"):
            if words is None:
                self.g92[i] = 0.0
            elif a in words:
                self.g92[i] = planned[i] - words[a]
        self._wco_counter = 0
