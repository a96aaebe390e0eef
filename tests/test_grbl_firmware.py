"""The turntable driver's protocol against real GRBL 1.1h (grbl-sim) and the project's simulator.

Every test runs twice (the ``controller`` fixture, :mod:`turntable_controllers`): once against
the project's simulated firmware, once against the real GRBL 1.1h compiled for the host, both
booted with GRBL's factory settings on a pseudo-terminal. grbl-sim runs at its own clock, a
fraction of real time on a busy host, so the tests check protocol behaviour and angles against
the firmware's own reports, never wall-clock timing; timeouts only turn a hang into a failure.
"""

from __future__ import annotations

import functools

import pytest

from drivers.turntable import GrblAlarm, GrblError, TurntableError
from drivers.turntable.codes import ALARMS, ERRORS
from turntable_controllers import RawPort, assert_consistent, until

FAST = {110: 1800.0, 120: 100.0}  # deg/min, deg/s^2: a quick platter for short tests
STEP = 1.0 / 250.0  # deg: one step at the factory $100
_until = functools.partial(until, timeout=30.0)  # grbl-sim runs at a fraction of real time


@pytest.fixture
def raw(controller):
    port = RawPort(controller.port)
    port.banner()
    yield port
    port.close()


@pytest.fixture
def table(controller):
    tt = controller.connect()
    yield tt
    tt.close()


def test_status_report_overtakes_an_ok(raw):
    """Wrote `$I?` then the line's end in one write: GRBL picks a real-time `?` out of the byte
    stream the moment it arrives, so the status report comes back first, ahead of the answer to
    the line it was sent inside, then `[VER:1.1h...]`, `[OPT:...]`, `ok`.  (Sent after the line
    end, `$I\n?`, the order depends on whether the main loop reached the line first: grbl-sim
    feeds its input byte by byte, and on a busy host either comes first.)"""
    raw.write(b"$I?\n")
    first = raw.line()
    assert first.startswith("<Idle|MPos:0.000,"), first
    assert raw.line().startswith("[VER:1.1h.20190830:")
    assert raw.line().startswith("[OPT:")
    assert raw.line() == "ok"


def test_handshake_when_every_answer_is_late(controller):
    """Connected with a zero ack timeout, so every command of the handshake and after it goes
    through the `$G` re-sync while status reports overtake answers: the build info and factory
    settings are read right, no answer is taken as lost, and later commands stay in step."""
    table = controller.connect(ack_timeout=0.0)
    try:
        assert table.build_info.version == "1.1h" and table.build_info.build_date == "20190830"
        s = table.settings
        assert (s[100], s[110], s[120], s[22]) == (250.0, 500.0, 10.0, 0.0)
        assert table.state == "Idle" and table.lost_acks == 0
        for _ in range(3):
            assert table.command("$G")[0].startswith("[GC:G0 G54 G17 G21 G90 G94")
            assert table.read_settings() == s
        assert table.lost_acks == 0
    finally:
        table.close()


def test_settings_are_written_read_back_and_refusals_named(table):
    """Wrote `$110`/`$120`: read back by `$$`, the driver plans with them. An impossible value is
    refused before anything is written; the controller's own refusal (soft limits without homing:
    error:10) comes back as a named GrblError and changes nothing."""
    back = table.write_settings({110: 1440, 120: 50.5})
    assert back[110] == 1440.0 and back[120] == 50.5 and table.settings[110] == 1440.0
    for bad in ({22: 2}, {999: 1}, {110: 0}, {10: 1.5}, {0: 2}):
        with pytest.raises(ValueError):
            table.write_settings(bad)
    with pytest.raises(GrblError) as info:
        table.write_settings({20: 1})
    assert info.value.code == 10 and info.value.name == ERRORS[10].message
    assert table.read_settings()[20] == 0 and table.read_settings()[110] == 1440.0


def test_factory_settings_refuse_a_capture_turn_naming_the_fix(table):
    """With factory settings (500 deg/min, 10 deg/s^2) a 360-degree turn in 30 s is impossible:
    the refusal says so and names `station turntable configure` with the rate needed; after
    writing that rate the same turn is accepted (and stopped again)."""
    with pytest.raises(ValueError) as info:
        table.start_rotation(360.0, 30.0)
    text = str(info.value)
    assert "shortest is 44.0" in text and "station turntable configure" in text
    assert "--max-rate 752" in text  # 751.3 deg/min needed at 10 deg/s^2
    table.write_settings({110: 752})
    job = table.start_rotation(360.0, 30.0)
    _until(lambda: (table.angle_deg or 0.0) > 1.0, what="the platter to move")
    table.stop()
    with pytest.raises(TurntableError):
        job.wait(timeout=30.0)


def test_a_move_ends_where_the_firmware_says(table, controller):
    """Turned 90 degrees in 4 s (controller clock): complete once the firmware reports Idle at
    90 deg within a step; every angle the driver recorded is one the firmware reported, in
    order and inside [0, 90]."""
    table.write_settings(FAST)
    record = table.rotate(90.0, 4.0, timeout=60.0)
    assert record.complete and record.samples[-1].state == "Idle"
    assert record.end_angle_deg == pytest.approx(90.0, abs=STEP)
    assert any(s.state == "Run" for s in record.samples)
    assert_consistent(record.samples, 0.0, 90.0)
    reported = controller.reported_angles()
    if reported is not None:  # real GRBL: the bridge saw every report
        assert set(s.angle_deg for s in record.samples) <= set(reported)
    true = controller.true_angle()
    if true is not None:  # the simulator: its motor
        assert true == pytest.approx(90.0, abs=1e-6)


def test_hold_and_resume(table):
    """Held a 180-degree turn past 20 deg: Hold:1 while decelerating, then Hold:0 with the angle
    fixed over several reports; resumed: the turn completes, Hold reports in its record."""
    table.write_settings(FAST)
    job = table.start_rotation(180.0, 8.0)
    _until(lambda: (table.angle_deg or 0.0) > 20.0, what="the platter to pass 20 deg")
    held = table.hold(timeout=20.0)
    assert table.state == "Hold:0"
    n = len(table.history())
    _until(lambda: len(table.history()) >= n + 3, what="three more reports")
    assert all(s.angle_deg == held and s.state == "Hold:0" for s in table.history()[n:])
    assert not job.done()
    table.resume(timeout=20.0)
    record = job.wait(timeout=60.0)
    assert record.complete and record.end_angle_deg == pytest.approx(180.0, abs=STEP)
    assert any(s.state.startswith("Hold") for s in record.samples)
    assert_consistent(record.samples, 0.0, 180.0)


def test_ctrl_x_while_moving_alarms_and_loses_the_line_sent_with_it(raw):
    """Sent Ctrl-X and `$G` together while the platter turned: `ALARM:3`, the banner, the unlock
    hint, and never an answer to `$G` (GRBL flushed it with its input buffer); then G-code is
    refused with error:9 until `$X`."""
    assert raw.send("$110=1800") == ["ok"]
    assert raw.send("G91 G1 X360 F1800")[-1] == "ok"
    _until(lambda: raw.state() == "Run", what="Run")
    raw.write(b"\x18$G\n")
    assert raw.line() == "ALARM:3"
    assert raw.line() == "Grbl 1.1h ['$' for help]"
    assert raw.line() == "[MSG:'$H'|'$X' to unlock]"
    assert raw.state() == "Alarm"  # the $G would have answered before this report
    assert [x for x in raw.send("G1 X10 F100") if not x.startswith("<")] == ["error:9"]
    assert [x for x in raw.send("$X") if not x.startswith("<")] == ["[MSG:Caution: Unlocked]", "ok"]
    assert raw.state() == "Idle"


def test_stop_while_moving_then_error_9_and_unlock(table):
    """stop() during a turn: the turn fails, GRBL raises ALARM:3 (position lost) and locks, a
    rotation is refused with the named error:9, unlock() frees it and a turn completes."""
    table.write_settings(FAST)
    job = table.start_rotation(180.0, 8.0)
    _until(lambda: (table.angle_deg or 0.0) > 20.0, what="the platter to pass 20 deg")
    table.stop()
    with pytest.raises(TurntableError, match="stop"):
        job.wait(timeout=30.0)
    _until(lambda: table.state == "Alarm", what="the ALARM:3 lock")
    assert not table.position_known and table.lost_state.startswith("ALARM:3")
    with pytest.raises(GrblError) as info:
        table.rotate(10.0, 2.0)
    assert info.value.code == 9 and info.value.name == ERRORS[9].message
    table.unlock()
    start = table.angle_deg
    record = table.rotate(10.0, 2.0, timeout=60.0)
    assert record.complete and record.end_angle_deg == pytest.approx(start + 10.0, abs=STEP)


def test_homing_disabled_is_a_named_error_5(table):
    """`$H` with homing off (factory `$22=0`): GrblError 5, named, and the message says how to
    turn homing on; nothing else changed (still Idle, position still unknown)."""
    with pytest.raises(GrblError) as info:
        table.home()
    assert info.value.code == 5 and info.value.name == ERRORS[5].message
    assert "--homing on" in str(info.value)
    assert table.state == "Idle" and not table.position_known


def test_failed_homing_cycle_raises_alarm_8(table):
    """Homing on (`$22=1`) with no switch that clears: GRBL says `ALARM:8`, then `ok`, then
    resets. home() raises GrblAlarm 8 (named, position lost) after the reset, so the next
    command is not lost in it: unlock() works at once."""
    table.write_settings({22: 1})
    with pytest.raises(GrblAlarm) as info:
        table.home(timeout=120.0)
    assert info.value.code == 8 and info.value.name == ALARMS[8].message
    assert "homing failed" in str(info.value) and info.value.position_lost
    assert not table.position_known
    _until(lambda: table.state == "Alarm", what="the Alarm lock")
    table.unlock()
    _until(lambda: table.state == "Idle", what="Idle after unlock")


def test_status_mask_work_positions_and_buffer_state(table):
    """`$10=0` (WPos) with a G92 offset of 10 deg: reports carry WPos and, when it changes, WCO;
    the driver's angle stays the machine angle (MPos = WPos + WCO) through a turn. `$10=3` adds
    `Bf:` (15 planner blocks, 128 serial bytes free when idle) and a turn back still completes."""
    table.write_settings({10: 0, **FAST})
    table.command("G92 X10")  # work zero 10 deg behind the machine angle
    _until(lambda: table.status.wco is not None and table.status.wco[0] == -10.0, what="WCO")
    assert table.status.mpos is None and table.status.wpos[0] == 10.0 and table.angle_deg == 0.0
    record = table.rotate(90.0, 4.0, timeout=60.0)
    assert record.complete and record.end_angle_deg == pytest.approx(90.0, abs=STEP)
    _until(lambda: table.status.state == "Idle")
    assert table.status.wpos[0] == pytest.approx(100.0, abs=STEP)
    table.write_settings({10: 3})
    _until(lambda: table.status.buffer is not None, what="a Bf field")
    assert table.status.buffer == (15, 128) and table.status.mpos is not None
    record = table.rotate(-90.0, 4.0, timeout=60.0)
    assert record.complete and record.end_angle_deg == pytest.approx(0.0, abs=STEP)


def test_corrupted_status_lines_never_become_angles(table, controller):
    """Damaged five status reports during a turn (a non-printable byte, a cut line, two X values
    700 degrees off, another byte): each is dropped and counted, the turn completes, and no
    angle outside the turn was ever recorded."""
    table.write_settings(FAST)
    job = table.start_rotation(180.0, 8.0)
    _until(lambda: (table.angle_deg or 0.0) > 10.0, what="the platter to pass 10 deg")
    before = table.protocol_errors
    controller.corrupt("byte", "cut", "digit", "digit", "byte")
    record = job.wait(timeout=60.0)
    assert record.complete and record.end_angle_deg == pytest.approx(180.0, abs=STEP)
    _until(lambda: table.protocol_errors >= before + 5, what="the damaged reports")
    assert_consistent(record.samples, 0.0, 180.0)
    assert_consistent(table.history(), 0.0, 180.0)
    assert table.position_known is False and table.lost_state == "not homed since connecting"
