"""Turntable driver: a GRBL 1.1 stepper controller on a serial port, the platter on its X axis.

``Turntable(port)`` opens ``port`` with ``serial.serial_for_url`` (a device or pty path such as
``/dev/ttyUSB0``, or a ``socket://host:port`` / ``loop://`` URL) at 115200 8N1 and talks GRBL 1.1
(see :mod:`.grbl` for the wire format and the degrees-for-millimetres convention).

Angles are degrees in the controller's machine coordinates (MPos X); times are host
``time.monotonic()`` seconds; durations passed to the controller (``seconds`` of a rotation) are
the controller's seconds, which equal host seconds on real hardware and are ``time_scale`` times
shorter in host time when driving the simulator.

Threads: one reader thread per open link reads and parses every line, polls ``?`` at ``poll_hz``
(5-10 Hz) and watches the running rotation; callers block on events it sets, never on the port.
Every blocking call has a timeout.

Failures it detects and how it reports them:

- ``error:N`` -> :class:`GrblError` (named); ``ALARM:N`` -> :class:`GrblAlarm` (named) for the
  rotation it ends; garbage on the line -> the line is dropped with a warning
  (:attr:`Turntable.protocol_errors`), and a run of garbage fails the operation with
  :class:`ProtocolError`; an angle that would need more than the max rate is dropped the same way.
- the cable pulled (read/write fails, EOF, or no status report for ``status_timeout`` s while
  at least :attr:`Turntable.watchdog_queries` ``?`` queries went out unanswered) ->
  :class:`TurntableDisconnected` for whatever was waiting; then it reopens the port in the
  background until it reappears, and reports the position as unknown (:attr:`position_known`,
  :attr:`lost_state`, ``on_event("reconnected", ...)``). A rotation cut by a disconnect has failed.
- the platter not advancing while the controller says Run for ``stall_timeout`` s ->
  :class:`TurntableStalled`; the motor is stopped with a soft reset.
- a lost ``ok`` (no answer within ``ack_timeout``) -> it re-syncs with a ``$G`` probe: GRBL
  answers lines strictly in order, so if the probe's ``[GC:...]`` comes while the line still waits,
  that line's answer was lost (:attr:`lost_acks`); no answer to either -> :class:`TurntableTimeout`.
  (A status report proves nothing here: GRBL answers ``?`` at once, ahead of lines still in its
  input buffer, so a report can come before the ``ok`` of a line sent earlier.)
- a homing cycle that fails (``ALARM:8``/``ALARM:9``, then the ``ok`` of ``$H``, then a reset
  banner) -> :class:`GrblAlarm` from :meth:`Turntable.home`, once the reset is over.
- the link watchdog counts unanswered ``?`` queries, not wall time: a reader thread starved of
  the interpreter lock sends no queries and so is never taken for a dead controller.

A rotation is complete only when status reports show MPos X advanced by the commanded amount and the
state back to Idle.
"""

from __future__ import annotations

import concurrent.futures
import logging
import re
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Mapping, NamedTuple

import numpy as np
import serial

from . import grbl
from .errors import (
    GrblAlarm,
    GrblError,
    ProtocolError,
    TurntableDisconnected,
    TurntableError,
    TurntableStalled,
    TurntableTimeout,
)
from .motion import cruise_for_duration
from .platter import PlatterLimits

log = logging.getLogger(__name__)

#: Called with (angle_deg, fraction in [0, 1]) on each status report during a rotation.
ProgressCallback = Callable[[float, float], None]
#: Called with (kind, detail): "disconnected", "reconnected", "position_lost", "alarm",
#: "protocol_error", "lost_ack".
EventCallback = Callable[[str, str], None]

_MAX_LINE = 256  # bytes without a line end before the buffer is declared garbage
_GARBAGE_RUN = 10  # consecutive bad lines (1 s of polls) that fail the running operation
_HISTORY = 200_000  # samples kept (about 5.5 h at 10 Hz)
# Host seconds a wait for the controller lasts at most while the link is polled. The watchdog ends
# such waits when the link dies (by unanswered queries); this only cuts off a reader that died.
# It is long because a reader starved of the interpreter lock may take seconds to read a reply.
_BACKSTOP = 30.0


class AngleSample(NamedTuple):
    """One status report: host time (s, monotonic), MPos X (deg), state (e.g. "Run", "Hold:0"),
    and the host seconds from our '?' to the reply being read (NaN when unknown): the time stamp
    is uncertain by about half of it (a host too busy to read the reply at once)."""

    t: float
    angle_deg: float
    state: str
    latency: float = float("nan")


@dataclass(frozen=True)
class RotationRecord:
    """What happened during one rotation.

    ``commanded_deg`` is the signed move sent (deg), ``seconds`` the requested duration (controller
    seconds), ``feed_deg_per_min`` the F word that achieves it with the ramps. Angles are MPos X
    (deg), times host monotonic seconds. ``samples`` are the status reports received while it ran.
    ``complete`` is True only when the platter reached the target and the controller went Idle;
    otherwise ``failure`` says why.
    """

    commanded_deg: float
    seconds: float
    feed_deg_per_min: float
    start_angle_deg: float
    end_angle_deg: float | None
    t_start: float
    t_end: float | None
    samples: tuple[AngleSample, ...]
    complete: bool
    failure: str | None = None


class RotationJob:
    """A rotation in progress (from :meth:`Turntable.start_rotation`); :meth:`wait` for its end."""

    def __init__(
        self,
        turntable: "Turntable",
        degrees: float,
        seconds: float,
        feed: float,
        start: AngleSample,
        progress: ProgressCallback | None,
    ):
        self.degrees = degrees
        self.seconds = seconds
        self.feed_deg_per_min = feed
        self.start_angle_deg = start.angle_deg
        self.target_deg = start.angle_deg + degrees
        self._tt = turntable
        self._progress = progress
        self._future: concurrent.futures.Future[RotationRecord] = concurrent.futures.Future()
        self._samples: list[AngleSample] = []
        self._t_start = time.monotonic()
        steps = turntable.settings.get(grbl.SETTING_STEPS_PER_DEG, 100.0) or 100.0
        # Reports carry 3 decimals of whole steps: accept the target within two steps.
        self._tolerance = max(0.01, 2.0 / steps)
        self._stall_eps = self._tolerance
        self._acked = False
        self._idle_after_ack = 0
        self._seen_run = False
        self._best = 0.0  # furthest advance seen (deg toward the target)
        self._best_t = self._t_start
        self._still = 0  # Run reports since the last progress
        self._hold_time = 0.0
        self._last: AngleSample | None = None
        host_seconds = seconds / turntable.time_scale
        # Generous: only a hang should reach it. Holds extend it by their length, and it never
        # ends a turn that is still advancing (see _overdue).
        self._deadline = self._t_start + 1.5 * host_seconds + 2.0 + turntable.ack_timeout + turntable.status_timeout

    # -- public

    def done(self) -> bool:
        """True once the rotation completed or failed."""
        return self._future.done()

    @property
    def fraction(self) -> float:
        """How much of the commanded angle the platter has turned so far, in [0, 1]."""
        return min(1.0, max(0.0, self._best / abs(self.degrees)))

    def snapshot(self) -> RotationRecord:
        """The record so far (``complete`` False): the status reports received up to now, for
        consumers that work on the frames while the platter still turns."""
        return self._record(False, None)

    def wait(self, timeout: float | None = None) -> RotationRecord:
        """Block until the rotation ends; return its record (``complete`` is True).

        Raises what ended it (:class:`TurntableStalled`, :class:`TurntableDisconnected`,
        :class:`GrblAlarm`, :class:`TurntableTimeout`, ...; its ``rotation`` attribute holds the
        failed record). ``timeout`` (host s, default: the job's own deadline) only stops waiting:
        the platter keeps turning, call :meth:`Turntable.stop` to stop it.
        """
        limit = None if timeout is None else time.monotonic() + timeout
        # Waited on with futures.wait, not result(timeout=): the job's own TurntableTimeout is a
        # TimeoutError too, and must not be taken for "still running".
        while not concurrent.futures.wait([self._future], timeout=0.25).done:
            now = time.monotonic()
            if limit is not None and now > limit:
                raise TurntableTimeout(f"rotation still running after {timeout:.1f} s")
            if self._overdue(now - 5.0):
                # The reader thread enforces the deadline; this is the backstop if it died.
                raise TurntableTimeout("rotation did not finish and the driver stopped watching it")
        return self._future.result()

    # -- called by the turntable's reader thread, under its lock

    def _record(self, complete: bool, failure: str | None) -> RotationRecord:
        samples = tuple(self._samples)  # one copy: the reader thread may append meanwhile
        last = samples[-1] if samples else None
        return RotationRecord(
            commanded_deg=self.degrees,
            seconds=self.seconds,
            feed_deg_per_min=self.feed_deg_per_min,
            start_angle_deg=self.start_angle_deg,
            end_angle_deg=last.angle_deg if last else None,
            t_start=self._t_start,
            t_end=last.t if last else None,
            samples=samples,
            complete=complete,
            failure=failure,
        )

    def _finish(self) -> None:
        if not self._future.done():
            self._future.set_result(self._record(True, None))
        self._tt._job_ended(self)

    def _fail(self, error: TurntableError) -> None:
        if not self._future.done():
            error.rotation = self._record(False, str(error))
            self._future.set_exception(error)
        self._tt._job_ended(self)

    def _on_sample(self, s: AngleSample) -> list[Callable[[], None]]:
        if self._future.done():
            return []
        if self._last is not None and self._last.state.startswith("Hold"):
            self._hold_time += s.t - self._last.t
        self._last = s
        self._samples.append(s)
        state = s.state
        sign = 1.0 if self.degrees > 0 else -1.0
        advanced = (s.angle_deg - self.start_angle_deg) * sign
        actions: list[Callable[[], None]] = []
        if advanced > self._best + self._stall_eps:
            self._best, self._best_t = advanced, s.t
            self._still = 0
        elif state == "Run":
            self._still += 1
        if self._progress is not None:
            fraction = min(1.0, max(0.0, advanced / abs(self.degrees)))
            actions.append(lambda cb=self._progress, a=s.angle_deg, f=fraction: cb(a, f))
        if state == "Run":
            self._seen_run = True
            stalled_for = s.t - self._best_t
            # Evidence, not silence: reports that keep saying Run at the same angle for longer
            # than stall_timeout (missing reports are the link watchdog's business).
            if self._still >= 2 and stalled_for > self._tt.stall_timeout:
                error = TurntableStalled(
                    f"turntable stalled at {s.angle_deg:.3f} deg ({self._best:.3f} of "
                    f"{abs(self.degrees):.3f} deg turned): no progress for {stalled_for:.1f} s "
                    f"while the controller reported Run; motor stopped by soft reset, position lost",
                    s.angle_deg,
                )
                self._fail(error)
                return actions + self._tt._stop_after_stall()
        elif state.startswith("Hold"):
            self._best_t, self._still = s.t, 0  # a hold is not a stall
        elif state == "Idle":
            if abs(s.angle_deg - self.target_deg) <= self._tolerance:
                self._finish()
            elif self._seen_run or self._idle_after_ack >= 3:
                self._fail(
                    TurntableError(
                        f"the controller went Idle at {s.angle_deg:.3f} deg after {advanced:.3f} of "
                        f"{abs(self.degrees):.3f} deg: rotation not complete"
                    )
                )
            elif self._acked:
                self._idle_after_ack += 1
        elif state == "Alarm":
            self._fail(TurntableError("the controller entered Alarm during the rotation"))
        else:
            self._fail(TurntableError(f"unexpected controller state {state} during the rotation"))
        return actions

    def _overdue(self, now: float) -> bool:
        """Past the deadline (holds not counted) and no progress for ``stall_timeout`` s: a
        controller whose clock runs slow (grbl-sim on a busy host, a feed override) still
        advancing is left to finish."""
        return now > self._deadline + self._hold_time and now - self._best_t > max(self._tt.stall_timeout, 1.0)

    def _check(self, now: float) -> list[Callable[[], None]]:
        if self._future.done():
            return []
        if self._overdue(now):
            self._fail(
                TurntableTimeout(
                    f"rotation of {self.degrees:.3f} deg in {self.seconds:.1f} s not finished by its "
                    f"deadline ({self._best:.3f} deg turned, none for {now - self._best_t:.1f} s)"
                )
            )
        return []


@dataclass
class _Pending:
    """A line command awaiting its ok/error, and the feedback lines that came before it.

    ``future`` gets ``(lines, lost)``: ``lost`` is True when a ``$G`` probe proved the answer
    lost. ``probe`` marks the driver's own ``$G`` re-sync probe (its result is not awaited).
    """

    line: str
    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)
    lines: list = field(default_factory=list)
    probe: bool = False

    def owns_gc(self) -> bool:
        """True if a ``[GC:...]`` line now is this command's own answer (a ``$G`` without one)."""
        mine = self.probe or self.line.replace(" ", "").upper() == "$G"
        return mine and not any(isinstance(m, grbl.Feedback) and m.kind == "GC" for m in self.lines)


class _Link:
    """One open serial connection and the state its reader thread keeps."""

    def __init__(self, port: serial.SerialBase):
        self.serial = port
        self.stop = threading.Event()
        self.thread: threading.Thread | None = None
        self.banners = 0
        self.polling = False
        self.handshaken = False
        self.last_poll_t: float | None = None
        self.last_status_t = time.monotonic()
        self.garbage_run = 0
        self.garbage_seen = 0
        self.implausible_run = 0
        self.unanswered = 0  # '?' queries sent since the last status report


class Turntable:
    """A GRBL 1.1 turntable on ``port`` (see the module docstring).

    Parameters (seconds are host seconds):
        port: device path or pyserial URL.
        time_scale: controller seconds per host second (1.0 for hardware; the simulator's factor).
        poll_hz: status query rate, 5-10 Hz is what GRBL is comfortable with.
        ack_timeout: wait for an ``ok`` before re-syncing with a status query.
        status_timeout: silence (no status report while polling, and
            :attr:`watchdog_queries` queries sent unanswered) that counts as a disconnect.
        stall_timeout: no progress while the controller says Run that counts as a stall.
        boot_wait: wait for the banner a controller prints when the port opens (an Arduino resets
            on open and boots in 1-2 s) before soft-resetting it to get one.
        connect_timeout: whole handshake limit.
        reconnect: reopen the port in the background after a disconnect.
        on_event: called with (kind, detail) from the driver's threads; keep it short.
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = 115200,
        time_scale: float = 1.0,
        poll_hz: float = 10.0,
        ack_timeout: float = 2.0,
        status_timeout: float = 2.0,
        stall_timeout: float = 2.0,
        boot_wait: float = 2.5,
        connect_timeout: float = 10.0,
        reconnect: bool = True,
        on_event: EventCallback | None = None,
    ):
        if not 0 < poll_hz <= 50:
            raise ValueError(f"poll_hz must be in (0, 50], got {poll_hz}")
        if time_scale <= 0:
            raise ValueError(f"time_scale must be positive, got {time_scale}")
        self.port = port
        self.baudrate = baudrate
        self.time_scale = time_scale
        self.poll_hz = poll_hz
        self.ack_timeout = ack_timeout
        self.status_timeout = status_timeout
        self.stall_timeout = stall_timeout
        self.boot_wait = boot_wait
        self.connect_timeout = connect_timeout
        self.reconnect = reconnect
        self.on_event = on_event
        #: Unanswered ``?`` queries (as well as ``status_timeout`` s of silence) that make the
        #: watchdog declare the link dead: most of the queries the timeout spans, at least 5.
        self.watchdog_queries = max(5, round(0.8 * poll_hz * status_timeout))
        #: GRBL settings read with `$$` at connect ($110 deg/min, $120 deg/s^2, ...).
        self.settings: dict[int, float] = {}
        #: What `$I` reported at connect.
        self.build_info: grbl.BuildInfo | None = None
        #: Lines dropped as garbage (or as impossible angles) so far.
        self.protocol_errors = 0
        #: Commands whose ok never came (recovered by a status re-sync) so far.
        self.lost_acks = 0
        #: Successful reconnects after a disconnect so far.
        self.reconnects = 0
        self._cond = threading.Condition(threading.RLock())
        self._cmd_lock = threading.RLock()  # one line command in flight (GRBL answers in order)
        self._write_lock = threading.Lock()
        self._closed = threading.Event()
        self._link: _Link | None = None
        self._connected = False
        self._pending: deque[_Pending] = deque()  # in the order GRBL will answer them
        self._samples: deque[AngleSample] = deque(maxlen=_HISTORY)
        self._status: grbl.StatusReport | None = None
        self._status_seq = 0
        self._wco: tuple[float, ...] | None = None
        self._spread = 0.0  # how far the latest sample's stamp may be off (host s)
        self._version: str | None = None
        self._reset_expected = False
        self._homing = False
        self._alarms = 0  # ALARM:N lines seen so far
        self._last_alarm = 0  # the N of the latest
        self._job: RotationJob | None = None
        self._position_known = False
        self._lost_state: str | None = "not homed since connecting"
        self._events: list[tuple[str, str]] = []
        self._reconnect_thread: threading.Thread | None = None

    # ------------------------------------------------------------------ public: state

    @property
    def connected(self) -> bool:
        """True while the link is up and the handshake is done."""
        return self._connected

    @property
    def position_known(self) -> bool:
        """True when the absolute angle is trustworthy: homed, and not lost since (disconnect,
        reset while moving, stall, position-losing alarm). Relative angles within one rotation are
        valid either way."""
        return self._position_known

    @property
    def lost_state(self) -> str | None:
        """Why the position is not known (e.g. "disconnected: ..."), ``None`` when it is."""
        return None if self._position_known else self._lost_state

    @property
    def angle_deg(self) -> float | None:
        """Latest reported MPos X (deg), ``None`` before the first report on this link."""
        with self._cond:
            return self._samples[-1].angle_deg if self._samples else None

    @property
    def state(self) -> str | None:
        """Latest reported controller state ("Idle", "Run", "Hold:0", "Alarm", ...)."""
        with self._cond:
            return self._status.full_state if self._status else None

    @property
    def status(self) -> grbl.StatusReport | None:
        """The latest status report as parsed (e.g. its ``wpos``, ``wco`` or ``buffer`` fields,
        which follow the controller's ``$10``), ``None`` before the first on this link."""
        with self._cond:
            return self._status

    def history(self) -> list[AngleSample]:
        """Status samples (t host s, angle deg, state) in time order, since the position frame
        last changed (connect, home, or position lost)."""
        with self._cond:
            return list(self._samples)

    def angle_at(self, t: float | np.ndarray) -> float | np.ndarray:
        """MPos X (deg) at host time ``t`` (s), linearly interpolated between status samples.

        Accepts a scalar or an array of times. Raises ``ValueError`` for a time outside the sampled
        span (no extrapolation: the angle beyond the last report is not known).
        """
        with self._cond:
            samples = list(self._samples)
        if len(samples) == 0:
            raise ValueError("no angle samples yet")
        ts = np.fromiter((s.t for s in samples), dtype=np.float64, count=len(samples))
        angles = np.fromiter((s.angle_deg for s in samples), dtype=np.float64, count=len(samples))
        tq = np.asarray(t, dtype=np.float64)
        if tq.size and (tq.min() < ts[0] or tq.max() > ts[-1]):
            raise ValueError(f"time outside the sampled span [{ts[0]:.3f}, {ts[-1]:.3f}] s")
        out = np.interp(tq, ts, angles)
        return float(out) if out.ndim == 0 else out

    def wait_connected(self, timeout: float) -> bool:
        """Block until connected (e.g. after a reconnect) or ``timeout`` s pass; True if connected."""
        with self._cond:
            return self._cond.wait_for(lambda: self._connected or self._closed.is_set(), timeout) and self._connected

    # ------------------------------------------------------------------ public: commands

    def connect(self, timeout: float | None = None) -> grbl.BuildInfo:
        """Open the port and handshake: wait for the ``Grbl 1.1x ['$' for help]`` banner (soft-
        resetting the controller if none comes within ``boot_wait``), check the version is 1.1,
        read ``$I`` and ``$$``, start polling. Returns the build info.

        Raises :class:`TurntableTimeout` (no banner), :class:`ProtocolError` (garbage or another
        firmware), :class:`TurntableDisconnected` (the port cannot be opened).
        """
        if self._connected:
            assert self.build_info is not None
            return self.build_info
        self._closed.clear()
        try:
            self._open_and_handshake(self.connect_timeout if timeout is None else timeout)
        except TurntableError:  # TurntableTimeout is an OSError too: keep it as it is
            raise
        except (serial.SerialException, OSError) as e:
            raise TurntableDisconnected(f"cannot open {self.port}: {e}") from e
        finally:
            self._flush_events()
        assert self.build_info is not None
        return self.build_info

    def close(self) -> None:
        """Stop polling and close the port (the platter is not stopped: call :meth:`stop`)."""
        self._closed.set()
        with self._cond:
            link = self._link
            self._fail_waiters(TurntableDisconnected("turntable driver closed"))
            self._connected = False
            self._cond.notify_all()
        if link is not None:
            self._drop_link(link)
        thread = self._reconnect_thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)

    def __enter__(self) -> "Turntable":
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def command(self, line: str, timeout: float | None = None) -> list[str]:
        """Send one line (G-code or ``$`` command) and wait for its ``ok``.

        Returns the feedback lines that came with it (e.g. ``[GC:...]``) as text. Raises
        :class:`GrblError` for ``error:N``. ``timeout`` (s) defaults to ``ack_timeout``.
        """
        messages = self._command(line, timeout=timeout)
        setting = re.fullmatch(r"\s*\$(\d+)\s*=\s*([-+]?[\d.]+)\s*", line)
        if setting:  # keep the copy rotate() plans with ($110, $120) in step with the controller
            self.settings[int(setting[1])] = float(setting[2])
        return [_render(m) for m in messages]

    def read_settings(self, timeout: float | None = None) -> dict[int, float]:
        """``$$``: every setting the controller holds ($N -> value; X in degrees, see
        :mod:`.grbl`), also kept in :attr:`settings` for planning rotations."""
        dump = self._command("$$", timeout=timeout)
        settings = {m.number: m.value for m in dump if isinstance(m, grbl.Setting)}
        if not settings:
            raise ProtocolError(f"the controller on {self.port} answered $$ with no settings")
        self.settings = settings
        return dict(settings)

    def write_settings(self, changes: Mapping[int, float], timeout: float | None = None) -> dict[int, float]:
        """Write GRBL settings (``{110: 1440.0}`` sends ``$110=1440``), in order of number, then
        read them all back with ``$$`` and check each holds its new value (GRBL prints 3 decimals).
        Returns the settings read back.

        Raises ``ValueError`` before writing anything when a value is one GRBL 1.1 cannot hold or
        would truncate (:func:`.grbl.check_setting`); :class:`GrblError` (named, e.g. error 8
        "not idle" while the platter turns) when the controller refuses one, the ones before it
        written; :class:`TurntableError` when a value read back differs.
        """
        checked = {int(n): grbl.check_setting(int(n), v) for n, v in changes.items()}
        for number in sorted(checked):
            self.command(grbl.format_setting(number, checked[number]), timeout=timeout)
        back = self.read_settings(timeout)
        wrong = {
            n: back.get(n)
            for n, v in checked.items()
            if back.get(n) is None or abs(back[n] - v) > 0.0005 + 1e-9 * abs(v)
        }
        if wrong:
            detail = ", ".join(f"${n} wrote {checked[n]:g}, reads {v}" for n, v in wrong.items())
            raise TurntableError(f"the controller on {self.port} did not keep its settings: {detail}")
        return back

    def unlock(self, timeout: float | None = None) -> None:
        """``$X``: leave Alarm without homing. The position stays unknown (GRBL's caution)."""
        self._command("$X", timeout=timeout)

    def home(self, timeout: float = 60.0) -> None:
        """``$H``: run the homing cycle (up to ``timeout`` s); afterwards MPos X is 0 at the index
        and the position is known. GRBL sends no status reports while homing.

        Raises :class:`GrblError` 5 when homing is disabled (``$22=0``), and :class:`GrblAlarm`
        (e.g. ``ALARM:8``, ``ALARM:9``) when the cycle fails: GRBL then still answers ``ok`` and
        resets; this returns only after the reset banner, so that the next line is not lost in it.
        The position stays unknown.
        """
        link = self._require_connected()
        with self._cond:
            self._homing = True
            self._samples.clear()  # the angle frame restarts at the index
            alarms, banners = self._alarms, link.banners
        try:
            self._command("$H", timeout=timeout, resync=False)
        except GrblError as e:
            if e.code != 5:
                raise
            raise GrblError(
                5,
                "$H",
                hint=f"homing is off ($22=0); turn it on with `station "
                f"turntable configure {self.port} --homing on` (it needs an index "
                "switch), or unlock() to work without homing",
            ) from None
        except TurntableError:
            if self._alarms == alarms:
                raise
        finally:
            with self._cond:
                self._homing = False
                if self._link is not None:
                    self._link.last_status_t = time.monotonic()
                    self._link.unanswered = 0
        if self._alarms != alarms:
            self._wait(lambda: link.banners > banners or self._link is not link, _BACKSTOP)
            raise GrblAlarm(self._last_alarm, "homing failed")
        with self._cond:
            self._position_known = True
            self._lost_state = None
        self._fresh_sample(_BACKSTOP)

    def rotate(
        self,
        degrees: float = 360.0,
        seconds: float = 30.0,
        *,
        progress: ProgressCallback | None = None,
        timeout: float | None = None,
    ) -> RotationRecord:
        """Turn the platter by ``degrees`` (sign = direction) in ``seconds`` (controller seconds,
        ramps included) and block until it has; returns the record (``complete`` True).

        Sends ``G91 G1 X<degrees> F<feed>`` with the feed (deg/min) chosen so that the trapezoidal
        profile at the controller's ``$120`` acceleration lasts ``seconds``, then ``G90``.
        ``progress(angle_deg, fraction)`` is called on each status report. Raises ``ValueError``
        when ``$110``/``$120`` make that duration impossible, and the errors of
        :meth:`RotationJob.wait`.
        """
        job = self.start_rotation(degrees, seconds, progress=progress)
        return job.wait(timeout)

    def start_rotation(
        self, degrees: float = 360.0, seconds: float = 30.0, *, progress: ProgressCallback | None = None
    ) -> RotationJob:
        """Start a rotation like :meth:`rotate` and return at once with its :class:`RotationJob`
        (e.g. to stream camera frames while it turns)."""
        if degrees == 0:
            raise ValueError("degrees must be non-zero")
        self._require_connected()
        accel = self.settings.get(grbl.SETTING_ACCELERATION)
        max_rate = self.settings.get(grbl.SETTING_MAX_RATE)
        if not accel or not max_rate:
            raise ProtocolError("the controller did not report $110 and $120")
        try:
            cruise = cruise_for_duration(degrees, seconds, accel, max_rate / 60.0)
        except ValueError as e:
            raise ValueError(f"{e}; {self._faster_hint(degrees, seconds, accel, max_rate)}") from None
        with self._cmd_lock:
            start = self._fresh_sample(_BACKSTOP)
            if start.state not in ("Idle", "Alarm"):
                # Alarm is left to GRBL: it refuses the move with a named error:9.
                raise TurntableError(f"cannot start a rotation while the controller is {start.state}")
            degrees = round(degrees, 3)  # what the G-code line carries
            job = RotationJob(self, degrees, seconds, cruise * 60.0, start, progress)
            with self._cond:
                if self._job is not None:
                    raise TurntableError("a rotation is already running")
                self._job = job
            try:
                self._command(f"G91 G1 X{degrees:.3f} F{cruise * 60.0:.3f}")
            except TurntableError as e:
                with self._cond:
                    job._fail(e)
                raise
            job._acked = True
            try:
                self._command("G90")  # back to absolute mode for anyone else's commands
            except TurntableError as e:
                log.warning("G90 after a rotation failed (%s); the controller stays in G91", e)
        self._flush_events()
        return job

    def _faster_hint(self, degrees: float, seconds: float, accel: float, max_rate: float) -> str:
        """How to let the controller make a turn of ``degrees`` in ``seconds``: the command with
        the ``$110`` (deg/min) it needs at this ``$120`` (deg/s^2), or a ``$120`` too."""
        limits = PlatterLimits(
            self.settings.get(grbl.SETTING_STEPS_PER_DEG, 100.0),
            max_rate,
            accel,
            bool(self.settings.get(grbl.SETTING_HOMING_ENABLE, 0)),
        )
        need_accel, need_rate = limits.needs(degrees, seconds) or (accel, max_rate)
        return (
            f"let it turn faster with `station turntable configure {self.port} "
            f"{limits.configure_options(degrees, seconds)}` (this turn needs $110 >= "
            f"{need_rate:g} deg/min at $120={need_accel:g} deg/s^2)"
        )

    def hold(self, timeout: float = 5.0) -> float:
        """Feed hold ``!``: decelerate and stop (controller state Hold:0). Returns the angle (deg)."""
        link = self._require_connected()
        with self._cond:
            seq = self._status_seq
        self._write(link, grbl.FEED_HOLD)
        if not self._wait(
            lambda: (
                self._status_seq > seq and self._status is not None and self._status.full_state in ("Hold:0", "Alarm")
            ),
            timeout,
        ):
            raise TurntableTimeout(f"no Hold:0 within {timeout:.1f} s of a feed hold")
        return self.angle_deg  # type: ignore[return-value]

    def resume(self, timeout: float = 5.0) -> None:
        """Cycle start ``~`` after a hold (waits for the hold to come to rest first)."""
        link = self._require_connected()
        if not self._wait(lambda: self._status is not None and self._status.full_state != "Hold:1", timeout):
            raise TurntableTimeout(f"hold still decelerating after {timeout:.1f} s")
        with self._cond:
            if self._status is None or self._status.state != "Hold":
                return
            seq = self._status_seq
        self._write(link, grbl.CYCLE_START)
        if not self._wait(
            lambda: self._status_seq > seq and self._status is not None and self._status.state != "Hold", timeout
        ):
            raise TurntableTimeout(f"still in Hold {timeout:.1f} s after a resume")

    def stop(self, timeout: float = 5.0) -> None:
        """Soft reset (Ctrl-X): stop the motor at once and flush the controller's queue.

        A running rotation fails ("aborted by stop()"). If the platter was moving GRBL raises
        ALARM:3 and locks (position lost: :meth:`home` or :meth:`unlock` next).
        """
        link = self._require_link()
        with self._cond:
            if self._job is not None:
                self._job._fail(TurntableError("rotation aborted by stop()"))
            self._reset_expected = True
            banners = link.banners
        self._write(link, grbl.SOFT_RESET)
        if not self._wait(lambda: link.banners > banners or self._link is not link, timeout):
            raise TurntableTimeout(f"no banner within {timeout:.1f} s of a soft reset")
        self._flush_events()

    # ------------------------------------------------------------------ connection

    def _open_and_handshake(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        port = serial.serial_for_url(
            self.port,
            baudrate=self.baudrate,
            bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE,
            timeout=0.05,  # the reader's wake-up period when the line is quiet
            write_timeout=2.0,
            # An advisory lock: a second driver (another station process, `station devices`)
            # then cannot open the port and steal the answers meant for this one.
            exclusive=True,
        )
        link = _Link(port)
        with self._cond:
            if self._closed.is_set():  # close() ran while a reconnect was opening the port
                port.close()
                raise TurntableDisconnected("turntable driver closed")
            self._link = link
            self._connected = False
            self._samples.clear()
            self._status = None
            self._pending.clear()  # a lost link failed them already
        link.thread = threading.Thread(
            target=self._reader, args=(link,), name=f"turntable reader {self.port}", daemon=True
        )
        link.thread.start()
        try:
            self._handshake(link, deadline)
        except BaseException:
            self._drop_link(link)
            raise

    def _handshake(self, link: _Link, deadline: float) -> None:
        def remaining() -> float:
            return max(0.0, deadline - time.monotonic())

        if not self._wait(lambda: link.banners > 0 or link.stop.is_set(), min(self.boot_wait, remaining())):
            # No boot banner (no DTR reset, or it was flushed on open): ask for one.
            with self._cond:
                self._reset_expected = True
            self._write(link, grbl.SOFT_RESET)
            if not self._wait(lambda: link.banners > 0 or link.stop.is_set(), remaining()):
                if link.garbage_seen:
                    raise ProtocolError(f"{self.port} sends garbage, not GRBL (wrong baud rate?)")
                raise TurntableTimeout(f"no GRBL banner from {self.port}")
        if link.stop.is_set():
            raise TurntableDisconnected(f"{self.port} went away during the handshake")
        version = self._version or ""
        if not version.startswith("1.1"):
            raise ProtocolError(f"controller runs Grbl {version}; this driver speaks GRBL 1.1")
        for attempt in range(2):  # a late second banner (boot after our reset) voids one answer
            try:
                info = self._command("$I", link=link, timeout=min(self.ack_timeout, remaining()))
                break
            except TurntableError as e:
                if attempt or isinstance(e, GrblError):
                    raise
        self.build_info = grbl.parse_build_info(info)
        dump = self._command("$$", link=link, timeout=min(self.ack_timeout, remaining()))
        settings = {m.number: m.value for m in dump if isinstance(m, grbl.Setting)}
        for number in (grbl.SETTING_MAX_RATE, grbl.SETTING_ACCELERATION):
            if not settings.get(number):
                raise ProtocolError(f"the controller's $$ lacks ${number}")
        self.settings = settings
        with self._cond:
            link.last_status_t = time.monotonic()
            link.unanswered = 0
            link.polling = True
            seq = self._status_seq
        if not self._wait(lambda: self._status_seq > seq or link.stop.is_set(), remaining()):
            raise TurntableTimeout(f"no status report from {self.port}")
        with self._cond:
            if link.stop.is_set() or self._link is not link:
                raise TurntableDisconnected(f"{self.port} went away during the handshake")
            link.handshaken = True
            self._connected = True
            self._cond.notify_all()
        log.info("connected to Grbl %s on %s (%s)", version, self.port, self.build_info)

    def _drop_link(self, link: _Link) -> None:
        link.stop.set()
        with self._cond:
            if self._link is link:
                self._link = None
                self._connected = False
        try:
            link.serial.close()
        except Exception:  # closing a dead port can fail in many ways; it is gone either way
            pass
        if link.thread is not None and link.thread is not threading.current_thread():
            link.thread.join(timeout=2.0)

    def _link_lost(self, link: _Link, reason: str) -> None:
        with self._cond:
            if self._link is not link:
                return
            self._link = None
            self._connected = False
            self._homing = False
            self._lose_position(f"disconnected: {reason}")
            self._fail_waiters(TurntableDisconnected(f"turntable disconnected: {reason}"))
            self._events.append(("disconnected", reason))
            self._cond.notify_all()
        log.warning("turntable on %s disconnected: %s", self.port, reason)
        link.stop.set()
        try:
            link.serial.close()
        except Exception:  # the port is already dead
            pass
        self._flush_events()
        if self.reconnect and not self._closed.is_set():
            self._reconnect_thread = threading.Thread(
                target=self._reconnect_loop, name=f"turntable reconnect {self.port}", daemon=True
            )
            self._reconnect_thread.start()

    def _reconnect_loop(self) -> None:
        while not self._closed.is_set():
            try:
                self._open_and_handshake(self.connect_timeout)
            except (serial.SerialException, OSError, TurntableError) as e:
                log.debug("reconnect to %s failed: %s", self.port, e)
                if self._closed.wait(0.25):
                    return
                continue
            self.reconnects += 1
            with self._cond:
                self._events.append(
                    ("reconnected", f"position unknown ({self._lost_state}); home() before relying on absolute angles")
                )
            self._flush_events()
            return

    # ------------------------------------------------------------------ reader thread

    def _reader(self, link: _Link) -> None:
        buf = bytearray()
        period = 1.0 / self.poll_hz
        next_poll = 0.0
        reason: str | None = None
        while not link.stop.is_set():
            try:
                data = link.serial.read(max(1, link.serial.in_waiting))
            except Exception as e:  # SerialException, OSError, or a port closed under us
                reason = f"read failed: {e}"
                break
            now = time.monotonic()
            if data:
                buf += data
                while (end := buf.find(b"\n")) >= 0:
                    line = bytes(buf[:end])
                    del buf[: end + 1]
                    self._on_line(link, line, now)
                if len(buf) > _MAX_LINE:
                    self._on_garbage(link, ProtocolError("line too long", bytes(buf[:64])))
                    buf.clear()
            actions: list[Callable[[], None]] = []
            with self._cond:
                homing = self._homing
                if homing:
                    link.last_status_t = now  # GRBL does not report while homing
                    link.unanswered = 0
                else:
                    reason = self._watchdog(link, now)
                if self._job is not None and not link.stop.is_set():
                    actions = self._job._check(now)
            if reason:
                break
            for action in actions:
                action()
            if link.polling and not homing and now >= next_poll:
                try:
                    self._write(link, grbl.STATUS_QUERY)
                except TurntableDisconnected as e:
                    reason = str(e)
                    break
                link.last_poll_t = now
                link.unanswered += 1
                # From now, not from the missed slots: a reader that wakes late sends one query.
                next_poll = now + period
            self._flush_events()
        if reason and not link.stop.is_set():
            self._link_lost(link, reason)

    def _watchdog(self, link: _Link, now: float) -> str | None:
        """Under the lock: why the link counts as dead, or ``None``. Silence alone proves nothing
        (a reader starved of the interpreter lock sends no queries, so none can be answered);
        dead is ``watchdog_queries`` queries actually sent without a reply, over more than
        ``status_timeout`` s. (Several ``?`` close together may get one reply: hence a count
        since the last reply, not a balance of queries and replies.)"""
        if not link.polling or link.unanswered < self.watchdog_queries:
            return None
        silent = now - link.last_status_t
        if silent <= self.status_timeout:
            return None
        reason = f"no status report for {silent:.1f} s ({link.unanswered} queries unanswered)"
        if link.garbage_run:
            reason += f" ({link.garbage_run} garbled lines instead)"
        return reason

    def _on_line(self, link: _Link, raw: bytes, now: float) -> None:
        try:
            msg = grbl.parse_line(raw)
        except ProtocolError as e:
            self._on_garbage(link, e)
            return
        if msg is None:
            return
        link.garbage_run = 0
        if isinstance(msg, grbl.StatusReport):
            self._on_status(link, msg, now)
        elif isinstance(msg, (grbl.Ok, grbl.Error)):
            self._on_answer(msg)
        elif isinstance(msg, grbl.Alarm):
            self._on_alarm(msg)
        elif isinstance(msg, grbl.Welcome):
            self._on_welcome(link, msg)
        else:
            if isinstance(msg, grbl.Feedback) and msg.kind == "MSG":
                log.info("turntable says: %s", msg.text)
            with self._cond:
                self._on_feedback(msg)

    def _on_garbage(self, link: _Link, error: ProtocolError) -> None:
        self.protocol_errors += 1
        link.garbage_run += 1
        link.garbage_seen += 1
        log.warning("dropped a garbled line from the turntable: %s (%r)", error, error.line[:40])
        with self._cond:
            self._events.append(("protocol_error", str(error)))
            if link.garbage_run >= _GARBAGE_RUN:
                self._fail_waiters(
                    ProtocolError(
                        f"{link.garbage_run} garbled lines in a row from {self.port}: wrong baud rate "
                        f"or not a GRBL controller?",
                        error.line,
                    )
                )

    def _on_status(self, link: _Link, report: grbl.StatusReport, now: float) -> None:
        if report.wco is not None:
            self._wco = report.wco
        x = report.machine_x(self._wco)
        if x is None:
            self._on_garbage(link, ProtocolError("WPos report before any WCO: angle unknown"))
            return
        # GRBL samples its position between our '?' and its reply: the midpoint is the better
        # time stamp (the reply latency is a few ms; at speed that matters at 0.1 deg). A reply
        # read late (a busy host) is stamped when read, uncertain by the whole wait.
        t, latency = now, float("nan")
        spread = 0.0 if link.last_poll_t is None else now - link.last_poll_t
        if link.last_poll_t is not None and now - link.last_poll_t < 0.25:
            t, latency = 0.5 * (link.last_poll_t + now), now - link.last_poll_t
            spread = 0.5 * latency
        actions: list[Callable[[], None]] = []
        with self._cond:
            prev = self._samples[-1] if self._samples else None
            if prev is not None:
                t = max(t, prev.t + 1e-6)
                if self._implausible(link, prev, x, t - prev.t + spread + self._spread):
                    return
            link.implausible_run = 0
            self._spread = spread
            link.last_status_t = now
            link.unanswered = 0
            sample = AngleSample(t, x, report.full_state, latency)
            self._samples.append(sample)
            self._status = report
            self._status_seq += 1
            if self._job is not None:
                actions = self._job._on_sample(sample)
            self._cond.notify_all()
        for action in actions:
            try:
                action()
            except Exception:  # a caller's progress callback must not kill the reader
                log.exception("turntable progress callback failed")

    def _on_feedback(self, msg: grbl.Message) -> None:
        """Under the lock: a feedback line belongs to the oldest command awaiting its answer,
        except a ``[GC:...]`` that is not that command's own: it is the answer of a ``$G`` probe
        behind it, and since GRBL answers in order, the command's own answer was lost."""
        while self._pending:
            head = self._pending[0]
            if (
                not (isinstance(msg, grbl.Feedback) and msg.kind == "GC")
                or head.owns_gc()
                or not any(p.probe for p in self._pending)
            ):
                head.lines.append(msg)
                return
            self._pending.popleft()
            if not head.future.done():
                head.future.set_result((list(head.lines), True))
            self._cond.notify_all()

    def _implausible(self, link: _Link, prev: AngleSample, x: float, window: float) -> bool:
        """Under the lock: True if the angle ``x`` (deg) is to be dropped as a corrupted report.
        No real platter turns faster than ``$110``: a jump larger than that over ``window`` (the
        host seconds the two reports can lie apart, stamp uncertainties included) is noise, until
        three reports in a row agree on it (then the position really jumped, e.g. set by GRBL)."""
        max_speed = self.settings.get(grbl.SETTING_MAX_RATE, 3600.0) / 60.0 * self.time_scale
        if abs(x - prev.angle_deg) <= 1.5 * max_speed * (window + 0.05) + 0.05:
            return False
        link.implausible_run += 1
        if link.implausible_run >= 3:
            self._lose_position(f"position jumped from {prev.angle_deg:.3f} to {x:.3f} deg")
            return False
        self.protocol_errors += 1
        log.warning("dropped an impossible angle %.3f deg (%.3f deg %.3f s before)", x, prev.angle_deg, window)
        self._events.append(("protocol_error", f"impossible angle {x:.3f} deg"))
        return True

    def _on_answer(self, msg: grbl.Ok | grbl.Error) -> None:
        with self._cond:
            if not self._pending:
                # e.g. an ok we gave up on arriving late: GRBL answers in order, so it is stale.
                log.info("unsolicited %s from the turntable ignored", msg)
                return
            pending = self._pending.popleft()
            if pending.future.done():
                pass  # its caller gave up on it
            elif isinstance(msg, grbl.Ok):
                pending.future.set_result((list(pending.lines), False))
            else:
                pending.future.set_exception(GrblError(msg.code, pending.line))
            self._cond.notify_all()

    def _on_alarm(self, msg: grbl.Alarm) -> None:
        alarm = GrblAlarm(msg.code)
        log.warning("turntable %s", alarm)
        with self._cond:
            self._alarms += 1
            self._last_alarm = msg.code
            if self._homing:
                self._reset_expected = True  # GRBL resets after a failed homing cycle
            if alarm.position_lost:
                self._lose_position(str(alarm))
            if self._job is not None:
                self._job._fail(alarm)
            self._events.append(("alarm", str(alarm)))
            self._cond.notify_all()

    def _on_welcome(self, link: _Link, msg: grbl.Welcome) -> None:
        with self._cond:
            link.banners += 1
            self._version = msg.version
            expected, self._reset_expected = self._reset_expected, False
            self._homing = False
            # GRBL empties its serial buffer on reset: a line in flight is never answered.
            while self._pending:
                pending = self._pending.popleft()
                if not pending.future.done():
                    pending.future.set_exception(
                        TurntableError(
                            f"the controller reset before answering {pending.line!r} (a line sent "
                            "while GRBL resets is lost)"
                        )
                    )
            if link.handshaken and not expected:
                self._lose_position("the controller reset unexpectedly")
                if self._job is not None:
                    self._job._fail(TurntableError("the controller reset during the rotation"))
            self._cond.notify_all()

    # ------------------------------------------------------------------ helpers

    def _command(
        self, line: str, *, timeout: float | None = None, link: _Link | None = None, resync: bool = True
    ) -> list:
        """Send a line command, return the messages before its ``ok``; see the module docstring
        for the lost-ok re-sync. ``link`` is given only by the handshake (before `connected`)."""
        wait = self.ack_timeout if timeout is None else timeout
        with self._cmd_lock:
            with self._cond:
                target = link if link is not None else self._link
                if target is None or (link is None and not self._connected):
                    raise TurntableDisconnected(f"turntable on {self.port} is not connected")
            pending = self._send_line(target, line)
            # (futures.wait: an answer that failed with a TurntableTimeout is an answer)
            if concurrent.futures.wait([pending.future], timeout=wait).done:
                return pending.future.result()[0]
            if not resync:
                error = TurntableTimeout(f"no answer to {line!r} within {wait:.1f} s")
                # Left queued, failed: its answer may still come, and must not be taken for the
                # next command's.
                with self._cond:
                    if not pending.future.done():
                        pending.future.set_exception(error)
                return pending.future.result()[0]  # the answer, if it came just now
            return self._resync(target, pending, wait)

    def _send_line(self, link: _Link, line: str, probe: bool = False) -> _Pending:
        """Queue a :class:`_Pending` for ``line`` and write it (``\\n`` only: ``\\r\\n`` would be
        two lines to GRBL, two answers)."""
        pending = _Pending(line, probe=probe)
        with self._cond:
            self._pending.append(pending)
        try:
            self._write(link, (line + "\n").encode("ascii"))
        except TurntableError:
            with self._cond:  # never sent: nothing will answer it
                if pending in self._pending:
                    self._pending.remove(pending)
            raise
        return pending

    def _resync(self, link: _Link, pending: _Pending, waited: float) -> list:
        """No answer to ``pending`` within ``waited`` s: probe with ``$G``. Its ``[GC:...]`` comes
        only after every earlier line's answer, so if it comes first the answer was lost; if the
        answer comes, it was only late (the probe's own answer is then consumed when it comes)."""
        with self._cond:
            seq, t0, polled = self._status_seq, time.monotonic(), link.polling
        self._send_line(link, "$G", probe=True)

        def settled() -> bool:
            # Given up once the controller sent a watchdog's worth of reports (it is alive and
            # read) over status_timeout without answering: a reader starved of the lock reads
            # few reports, and keeps waiting.
            alive = self._status_seq - seq >= self.watchdog_queries and time.monotonic() - t0 > self.status_timeout
            return pending.future.done() or self._link is not link or alive

        self._wait(settled, _BACKSTOP if polled else self.status_timeout)
        if not pending.future.done():
            with self._cond:
                self._pending.clear()  # neither answered: nothing queued can be matched any more
            raise TurntableTimeout(
                f"no answer to {pending.line!r} within {waited:.1f} s nor to a "
                f"$G probe within {time.monotonic() - t0:.1f} s more"
            )
        lines, lost = pending.future.result()  # raises GrblError for a late error:N
        if lost:
            with self._cond:
                self.lost_acks += 1
                self._events.append(("lost_ack", pending.line))
            log.warning(
                "no answer to %r within %.1f s and a $G probe sent after it was answered: "
                "taking the acknowledgement as lost",
                pending.line,
                waited,
            )
            self._flush_events()
        return lines

    def _write(self, link: _Link, data: bytes) -> None:
        with self._write_lock:
            try:
                link.serial.write(data)
            except Exception as e:  # SerialException, OSError, or a port closed under us
                raise TurntableDisconnected(f"write to {self.port} failed: {e}") from e

    def _wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        with self._cond:
            return bool(self._cond.wait_for(predicate, timeout))

    def _require_link(self) -> _Link:
        with self._cond:
            if self._link is None:
                raise TurntableDisconnected(f"turntable on {self.port} is not connected")
            return self._link

    def _require_connected(self) -> _Link:
        with self._cond:
            if not self._connected or self._link is None:
                raise TurntableDisconnected(f"turntable on {self.port} is not connected")
            return self._link

    def _fresh_sample(self, timeout: float) -> AngleSample:
        """The first status sample received after now (waits at most ``timeout`` s, less if the
        link is lost meanwhile)."""
        with self._cond:
            seq = self._status_seq
            arrived = self._cond.wait_for(lambda: self._status_seq > seq or not self._connected, timeout)
            if not self._connected:
                raise TurntableDisconnected(f"turntable on {self.port} is not connected")
            if not arrived or not self._samples:
                raise TurntableTimeout(f"no status report within {timeout:.1f} s")
            return self._samples[-1]

    def _lose_position(self, reason: str) -> None:
        """Under the lock: the absolute angle is no longer trustworthy; restart the history."""
        if self._position_known or self._lost_state != reason:
            self._events.append(("position_lost", reason))
        self._position_known = False
        self._lost_state = reason
        self._samples.clear()

    def _fail_waiters(self, error: TurntableError) -> None:
        """Under the lock: fail the commands in flight and the running rotation with ``error``."""
        while self._pending:
            pending = self._pending.popleft()
            if not pending.future.done():
                pending.future.set_exception(error)
        if self._job is not None:
            self._job._fail(type(error)(*error.args))  # its own instance: it gets `.rotation`

    def _job_ended(self, job: RotationJob) -> None:
        with self._cond:
            if self._job is job:
                self._job = None
            self._cond.notify_all()

    def _stop_after_stall(self) -> list[Callable[[], None]]:
        """Under the lock: a stalled motor must not keep being driven; returns the reset to send."""
        link = self._link
        self._reset_expected = True
        self._lose_position("the motor stalled")
        if link is None:
            return []

        def reset() -> None:
            try:
                self._write(link, grbl.SOFT_RESET)
            except TurntableDisconnected:
                pass

        return [reset]

    def _flush_events(self) -> None:
        with self._cond:
            events, self._events = self._events, []
        for kind, detail in events:
            log.info("turntable event %s: %s", kind, detail)
            if self.on_event is not None:
                try:
                    self.on_event(kind, detail)
                except Exception:  # a caller's callback must not break the driver
                    log.exception("turntable event callback failed")


def _render(message: object) -> str:
    """A feedback message back as the text GRBL sent."""
    if isinstance(message, grbl.Feedback):
        return f"[{message.kind}:{message.text}]"
    if isinstance(message, grbl.Setting):
        return f"${message.number}={message.value:g}"
    if isinstance(message, grbl.StartupLine):
        return f"$N{message.index}={message.line}"
    return str(message)
