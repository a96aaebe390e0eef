"""GRBL 1.1 protocol of the simulated turntable, spoken over a real pseudo-terminal with pyserial.

The transcript tests talk to the simulator exactly as a serial terminal would (no driver code), and
check the raw lines. Rates are checked against *simulated* time (the simulator's clock, sampled
around each query), never against a wall-clock budget, so a slow machine widens the bounds but
cannot make them fail. The parser, code-table and motion-profile tests are plain unit tests.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from drivers.turntable import GrblAlarm, GrblError, ProtocolError, SimulatedTurntable
from drivers.turntable import codes, grbl
from drivers.turntable.motion import Trapezoid, cruise_for_duration

K = 10.0  # simulated seconds per host second
REPO = Path(__file__).resolve().parents[1]
STATUS = re.compile(
    r"<(?P<state>[A-Za-z]+(?::\d)?)\|MPos:(?P<x>-?\d+\.\d{3}),(?P<y>-?\d+\.\d{3}),"
    r"(?P<z>-?\d+\.\d{3})\|FS:(?P<feed>\d+),(?P<speed>\d+)(?:\|[A-Za-z]+:[^|>]*)*>"
)


class Terminal:
    """A pyserial terminal on the simulator's pty: send lines, read the raw answers."""

    def __init__(self, sim: SimulatedTurntable):
        self.sim = sim
        self.port = serial.serial_for_url(sim.port, baudrate=115200, timeout=0.05)
        self.buffer = b""

    def close(self) -> None:
        self.port.close()

    def line(self, timeout: float = 5.0) -> str:
        """Next line (without \\r\\n); fails the test after ``timeout`` host seconds of silence."""
        deadline = time.monotonic() + timeout
        while b"\n" not in self.buffer:
            assert time.monotonic() < deadline, f"no line within {timeout} s (have {self.buffer!r})"
            self.buffer += self.port.read(max(1, self.port.in_waiting))
        raw, self.buffer = self.buffer.split(b"\n", 1)
        assert raw.endswith(b"\r"), f"GRBL ends lines with \\r\\n, got {raw!r}"
        return raw[:-1].decode("ascii")

    def nonempty_line(self, timeout: float = 5.0) -> str:
        while (text := self.line(timeout)) == "":
            pass
        return text

    def banner(self) -> list[str]:
        """The boot banner the board prints when the port opens (Arduino-style reset), or, if that
        was flushed by the open, the one a soft reset prints."""
        try:
            first = self.nonempty_line(timeout=2.0)
        except AssertionError:
            self.port.write(grbl.SOFT_RESET)
            first = self.nonempty_line()
        lines = [first]
        if self.sim.firmware.alarm:
            lines.append(self.nonempty_line())
        return lines

    def send(self, command: str) -> list[str]:
        """Send a line, return every line up to and including its ok / error:N."""
        self.port.write(command.encode("ascii") + b"\n")
        lines = []
        while True:
            text = self.nonempty_line()
            lines.append(text)
            if text == "ok" or text.startswith("error:"):
                return lines

    def status(self) -> tuple[re.Match, float, float]:
        """Query ``?``; returns the parsed report and the simulated times just before the query
        and just after the answer (the report was generated in between)."""
        before = self.sim.sim_time()
        self.port.write(b"?")
        text = self.nonempty_line()
        after = self.sim.sim_time()
        m = STATUS.fullmatch(text)
        assert m, f"not a GRBL status report: {text!r}"
        return m, before, after


@pytest.fixture
def sim(tmp_path):
    with SimulatedTurntable(tmp_path / "ttyGRBL", time_scale=K) as sim:
        yield sim


@pytest.fixture
def term(sim):
    t = Terminal(sim)
    assert t.banner() == ["Grbl 1.1h ['$' for help]", "[MSG:'$H'|'$X' to unlock]"]
    yield t
    t.close()


def _wait_state(term: Terminal, state: str, timeout: float = 5.0) -> re.Match:
    deadline = time.monotonic() + timeout
    while True:
        m, _, _ = term.status()
        if m["state"] == state:
            return m
        assert time.monotonic() < deadline, f"state {m['state']} never became {state}"
        time.sleep(0.02)


def test_banner_build_info_and_settings(term):
    """Opened the port (banner checked by the fixture: power-up locks in Alarm with homing on),
    sent `$I` and `$$`: build info lines then ok, every setting as `$N=value` then ok, with the
    turntable's X-axis rate and acceleration present."""
    lines = term.send("$I")
    assert re.fullmatch(r"\[VER:1\.1h\.\d{8}:.*\]", lines[0])
    assert re.fullmatch(r"\[OPT:[A-Z*$#]*,\d+,\d+\]", lines[1])
    assert lines[2:] == ["ok"]
    dump = term.send("$$")
    assert dump[-1] == "ok"
    settings = dict(re.fullmatch(r"\$(\d+)=([\d.]+)", line).groups() for line in dump[:-1])
    assert settings["110"] == "3600.000" and settings["120"] == "30.000" and settings["22"] == "1"
    assert term.send("$") == ["[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]", "ok"]


def test_bad_commands_get_grbl_error_codes(term):
    """Sent malformed and unsupported lines, in Alarm and after `$X`: each gets the error code GRBL
    gives for it, nothing moves, and a valid setting write is then read back."""
    assert term.send("G1 X10 F100") == ["error:9"]  # locked at power-up
    assert term.send("$Q") == ["error:2"]
    assert term.send("$XX") == ["error:3"]
    assert term.send("$110=-5") == ["error:4"]
    assert term.send("$999=1") == ["error:3"]
    assert term.send("$X") == ["[MSG:Caution: Unlocked]", "ok"]
    assert term.send("123") == ["error:1"]
    assert term.send("G1 X") == ["error:2"]
    assert term.send("G5 X1") == ["error:20"]
    assert term.send("W7") == ["error:20"]
    assert term.send("G0 G1 X1") == ["error:21"]
    assert term.send("X1 X2") == ["error:25"]
    assert term.send("G1 X1 F-3") == ["error:4"]
    assert term.send("G0 X" + "1" * 90) == ["error:11"]
    m, _, _ = term.status()
    assert m["state"] == "Idle" and float(m["x"]) == 0.0
    assert term.send("$120=45") == ["ok"]
    assert "$120=45.000" in term.send("$$")


def test_move_without_feed_is_error_22(term):
    """Unlocked, then sent G1 with no F ever set (GRBL resets F to 0): `error:22`, the platter
    stays; the same move with a feed is accepted."""
    term.send("$X")
    assert term.send("G1 X10") == ["error:22"]
    m, _, _ = term.status()
    assert m["state"] == "Idle" and m["x"] == "0.000"
    assert term.send("G1 X10 F600") == ["ok"]


def test_status_reports_move_at_the_commanded_rate(term):
    """Commanded G91 G1 X3600 F720 (12 deg/s), then took two status reports half a host second
    apart during the cruise: both say Run with FS:720, and the MPos advance divided by the
    simulated time between them brackets 12 deg/s (each report's simulated time is bounded by the
    simulator clock read just before the query and just after the answer)."""
    term.send("$X")
    assert term.send("G91 G1 X3600 F720") == ["ok"]
    first = _wait_state(term, "Run")
    while first["feed"] != "720":  # still on the ramp (30 deg/s^2: 0.4 s simulated)
        first, b1, a1 = term.status()
    first, b1, a1 = term.status()
    time.sleep(0.5)
    second, b2, a2 = term.status()
    assert first["state"] == second["state"] == "Run"
    assert first["feed"] == second["feed"] == "720"
    assert first["speed"] == "0"
    advance = float(second["x"]) - float(first["x"])
    quantum = 0.01 + 0.001  # one step (1/100 deg) plus rounding to 3 decimals, per report
    slowest = (advance - 2 * quantum) / (a2 - b1)
    fastest = (advance + 2 * quantum) / (b2 - a1)
    assert slowest <= 12.0 <= fastest, (slowest, fastest)
    term.port.write(grbl.SOFT_RESET)


def test_hold_and_resume(term):
    """During a move sent `!`: the state goes to Hold (Hold:0 once decelerated) and MPos stops; a
    `~` while at rest resumes Run and MPos advances again."""
    term.send("$X")
    term.send("G91 G1 X3600 F1200")
    _wait_state(term, "Run")
    term.port.write(grbl.FEED_HOLD)
    held = _wait_state(term, "Hold:0")
    assert held["feed"] == "0"
    time.sleep(0.2)
    still, _, _ = term.status()
    assert still["state"] == "Hold:0" and still["x"] == held["x"]
    term.port.write(grbl.CYCLE_START)
    moving = _wait_state(term, "Run")
    time.sleep(0.1)
    later, _, _ = term.status()
    assert float(later["x"]) > float(held["x"]) and float(later["x"]) >= float(moving["x"])


def test_reset_while_moving_alarms_and_locks_until_unlock(term):
    """Soft reset (Ctrl-X) while moving: `ALARM:3`, the banner and the unlock hint; status says
    Alarm; G-code answers `error:9`; `$X` unlocks; a reset while idle prints only the banner."""
    term.send("$X")
    term.send("G91 G1 X3600 F720")
    _wait_state(term, "Run")
    term.port.write(grbl.SOFT_RESET)
    assert term.nonempty_line() == "ALARM:3"
    assert term.nonempty_line() == "Grbl 1.1h ['$' for help]"
    assert term.nonempty_line() == "[MSG:'$H'|'$X' to unlock]"
    m, _, _ = term.status()
    assert m["state"] == "Alarm"
    assert term.send("G1 X10 F100") == ["error:9"]
    assert term.send("G0 X0") == ["error:9"]
    assert term.send("$X") == ["[MSG:Caution: Unlocked]", "ok"]
    assert _wait_state(term, "Idle")
    term.port.write(grbl.SOFT_RESET)
    assert term.nonempty_line() == "Grbl 1.1h ['$' for help]"
    assert term.send("G1 X1 F600") == ["ok"]  # not locked: no alarm for an idle reset


def test_homing_answers_ok_when_done_and_zeroes_the_angle(term):
    """Sent `$H` with a `?` in the same write: as GRBL does, the `?` is answered at once, ahead of
    the `$H` still in the input buffer (Idle at 90 deg); then no report during the cycle, its ok
    when it ends, and the next report is Idle at MPos 0."""
    term.send("$X")
    term.send("G1 X90 F3600")
    _wait_state(term, "Idle")
    term.port.write(b"$H\n?")
    assert STATUS.fullmatch(term.nonempty_line())["x"] == "90.000"
    assert term.nonempty_line() == "ok"
    m, _, _ = term.status()
    assert m["state"] == "Idle" and m["x"] == "0.000"


def test_link_survives_restart_and_disappears_on_stop(tmp_path):
    """Started a simulator, pulled its cable for 0.3 s (link removed, then back at the same path,
    firmware rebooted into Alarm with a banner on open), stopped it (link removed)."""
    link = tmp_path / "tty"
    sim = SimulatedTurntable(link, time_scale=K).start()
    try:
        assert link.is_symlink() and os.readlink(link).startswith("/dev/pts/")
        sim.inject(disconnect=0.3)
        assert not link.exists()
        deadline = time.monotonic() + 5
        while not link.exists():
            assert time.monotonic() < deadline
            time.sleep(0.02)
        t = Terminal(sim)
        assert t.banner() == ["Grbl 1.1h ['$' for help]", "[MSG:'$H'|'$X' to unlock]"]
        t.close()
    finally:
        sim.stop()
    assert not link.exists() and not link.is_symlink()


def test_module_main_serves_until_sigterm(tmp_path):
    """Ran `python -m drivers.turntable.simulator --link PATH --time-scale 5`, talked to it over
    the link (banner, `$I`), sent SIGTERM: it exits 0 and removes the link."""
    link = tmp_path / "tty"
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivers.turntable.simulator", "--link", str(link), "--time-scale", "5"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 20
        while not link.exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "simulator never created its link"
            time.sleep(0.05)
        port = serial.serial_for_url(str(link), baudrate=115200, timeout=3)
        text = port.read_until(b"unlock]\r\n")
        if b"Grbl 1.1h" not in text:  # boot banner flushed by the open: ask for one
            port.write(grbl.SOFT_RESET)
            text = port.read_until(b"unlock]\r\n")
        assert b"Grbl 1.1h ['$' for help]" in text
        port.write(b"$I\n")
        assert port.read_until(b"ok\r\n").startswith(b"[VER:1.1h.")
        port.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err.decode()
    assert b"turntable at" in out
    assert not link.exists()


# ---------------------------------------------------------------------------- parser and tables


@pytest.mark.parametrize(
    "line, expected",
    [
        (b"ok\r\n", grbl.Ok()),
        (b"error:22\r\n", grbl.Error(22)),
        (b"ALARM:3\r\n", grbl.Alarm(3)),
        (b"Grbl 1.1h ['$' for help]\r\n", grbl.Welcome("1.1h")),
        (b"[MSG:Caution: Unlocked]", grbl.Feedback("MSG", "Caution: Unlocked")),
        (b"[VER:1.1h.20190830:]", grbl.Feedback("VER", "1.1h.20190830:")),
        (b"$120=30.000", grbl.Setting(120, 30.0)),
        (b"$N0=G54", grbl.StartupLine(0, "G54")),
        (b">G54G20:ok", grbl.StartupResult("G54G20", "ok")),
        (b"\r\n", None),
    ],
)
def test_parser_accepts_grbl_messages(line, expected):
    """Parsed one of each GRBL 1.1 message type: each comes back as its typed message."""
    assert grbl.parse_line(line) == expected


def test_parser_reads_status_fields():
    """Parsed status reports with MPos, WPos + WCO, Bf, Ov, Pn, Ln, F/FS and A fields: positions
    in degrees, substates, and the machine angle derived from WPos + WCO."""
    s = grbl.parse_line(b"<Run|MPos:12.345,0.000,0.000|FS:720,0>\r\n")
    assert s == grbl.StatusReport("Run", mpos=(12.345, 0.0, 0.0), feed=720.0, spindle=0.0)
    s = grbl.parse_line(b"<Hold:1|WPos:10.000,1.000,2.000|Bf:15,128|Ov:100,100,100|Pn:XP|Ln:7|F:300>")
    assert (s.state, s.substate, s.full_state) == ("Hold", 1, "Hold:1")
    assert s.buffer == (15, 128) and s.overrides == (100, 100, 100) and s.pins == "XP"
    assert s.line_number == 7 and s.feed == 300.0 and s.machine_x() is None
    assert s.machine_x(wco=(2.5, 0, 0)) == 12.5
    s = grbl.parse_line(b"<Idle|WPos:1.000,0.000,0.000|WCO:-1.000,0.000,0.000|A:SF>")
    assert s.machine_x() == 0.0 and s.accessories == "SF"


@pytest.mark.parametrize(
    "line",
    [
        b"o\x07k",
        b"\x00\xff\x13",
        b"<Run|MPos:12.3\x0045,0.000,0.000|FS:720,0>",
        b"<Run|MPos:1.000,2.000|FS:0,0>",
        b"<Walk|MPos:0.000,0.000,0.000>",
        b"<Idle>",
        b"<Idle|FS:0,0|MPos:0.000,0.000,0.000>",
        b"<Idle|MPos:1.0.0,0.000,0.000>",
        b"<Idle|MPos:0.000,0.000,0.000|XX:1>",
        b"<Idle|MPos:0.000,0.000,0.000|FS:1,2|FS:1,2>",
        b"<Idle|MPos:0.000,0.000,0.000",
        b"error:abc",
        b"ALARM:",
        b"hello",
        b"[FOO:bar]",
        b"Grbl 0.9j ['$' for help]x",
        "ok\u00e9".encode("utf-8"),
    ],
)
def test_parser_rejects_garbage(line):
    """Fed non-printable bytes, truncated or malformed reports, unknown states / fields / message
    kinds: each raises ProtocolError (so noise can never become an angle)."""
    with pytest.raises(ProtocolError):
        grbl.parse_line(line)


def test_error_and_alarm_tables_are_complete_and_named():
    """Looked up every GRBL 1.1 error (1-17, 20-38) and alarm (1-10): all present with names;
    spot-checked the official messages; the exceptions carry code and name."""
    assert sorted(codes.ERRORS) == list(range(1, 18)) + list(range(20, 39))
    assert sorted(codes.ALARMS) == list(range(1, 11))
    assert codes.ERRORS[9].message == "G-code locked out during alarm or jog state"
    assert codes.ERRORS[22].message == "Feed rate has not yet been set or is undefined."
    assert codes.ALARMS[1].short == "Hard limit"
    assert codes.ALARMS[3].message.startswith("Reset while in motion.")
    e = GrblError(22, "G1 X10")
    assert (e.code, e.name, e.short) == (22, codes.ERRORS[22].message, "Undefined feed rate")
    assert "error:22" in str(e) and "G1 X10" in str(e)
    a = GrblAlarm(3)
    assert (a.code, a.short, a.position_lost) == (3, "Abort during cycle", True)
    assert not GrblAlarm(2).position_lost
    assert GrblError(99).name.startswith("Unknown")


def test_feed_for_a_duration_accounts_for_acceleration():
    """Asked for the cruise speed that turns 360 deg in 30 s at 30 deg/s^2 (max 60 deg/s): the
    trapezoid at that speed lasts 30 s including both ramps; a too-short duration is refused."""
    v = cruise_for_duration(360.0, 30.0, 30.0, 60.0)
    assert v > 12.0  # faster than 360/30, to make up for the ramps
    assert Trapezoid(360.0, v, 30.0).duration == pytest.approx(30.0, abs=1e-9)
    assert cruise_for_duration(-90.0, 10.0, 5.0, 60.0) == pytest.approx(cruise_for_duration(90.0, 10.0, 5.0, 60.0))
    with pytest.raises(ValueError, match="shortest"):
        cruise_for_duration(360.0, 5.0, 30.0, 60.0)
    hold = Trapezoid(12.0**2 / 60.0, 12.0, 30.0, v0=12.0)  # a feed hold from 12 deg/s
    assert hold.duration == pytest.approx(0.4) and hold.position(1.0) == pytest.approx(2.4)
    for d in (0.0, 0.1, 1.0, 2.4):
        assert hold.position(hold.time_at(d)) == pytest.approx(d, abs=1e-9)
