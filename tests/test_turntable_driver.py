"""The turntable driver against the simulated GRBL firmware on a real pseudo-terminal.

Each test drives :class:`Turntable` over the simulator's pty at time scale 20 (a 30 s revolution
takes 1.5 host seconds) and injects one fault. Faults are triggered at platter angles, not at host
times, so what happens does not depend on the machine's speed; timeouts are generous and only
there to turn a hang into a failure. No test asserts how fast anything ran.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers.turntable import (
    GrblAlarm,
    GrblError,
    SimulatedTurntable,
    Turntable,
    TurntableDisconnected,
    TurntableError,
    TurntableStalled,
    TurntableTimeout,
)
from drivers.turntable.codes import ALARMS, ERRORS
from drivers.turntable.motion import Trapezoid, cruise_for_duration
from turntable_controllers import assert_consistent, until

K = 20.0


@pytest.fixture
def sim(tmp_path):
    with SimulatedTurntable(tmp_path / "ttyGRBL", time_scale=K) as sim:
        yield sim


class Events(list):
    """on_event recorder: (kind, detail) pairs, with a wait for a kind."""

    def __call__(self, kind: str, detail: str) -> None:
        self.append((kind, detail))

    def kinds(self) -> list[str]:
        return [k for k, _ in self]


@pytest.fixture
def events():
    return Events()


@pytest.fixture
def table(sim, events):
    tt = Turntable(
        sim.port,
        time_scale=K,
        boot_wait=1.0,
        ack_timeout=0.5,
        status_timeout=1.0,
        stall_timeout=0.5,
        connect_timeout=10.0,
        on_event=events,
    )
    tt.connect()
    yield tt
    tt.close()


def test_connect_reads_banner_build_info_and_settings(table, sim):
    """Connected to a freshly booted controller: version 1.1h from `$I`, `$110`/`$120` from `$$`,
    the power-up Alarm state from the first status report, position not yet known."""
    assert table.connected
    assert table.build_info.version == "1.1h" and table.build_info.build_date == "20190830"
    assert table.settings[110] == 3600.0 and table.settings[120] == 30.0
    assert table.state == "Alarm" and table.angle_deg == 0.0
    assert not table.position_known and table.lost_state


def test_full_rotation_completes_and_samples_match(table, sim):
    """Homed, then rotated 360 deg in 30 s (1.5 host s): complete only once MPos advanced 360 and
    the state is Idle; samples are monotonic, inside [0, 360], at 5-10 Hz host polling; progress
    fractions rise to 1; `angle_at` reproduces the samples and interpolates between them; the
    feed is the one that makes the ramped profile last 30 s at `$120`."""
    table.home()
    assert table.position_known and table.angle_deg == 0.0 and table.state == "Idle"
    progress = []
    record = table.rotate(360.0, 30.0, progress=lambda angle, fraction: progress.append((angle, fraction)))
    assert record.complete and record.failure is None
    assert record.start_angle_deg == 0.0
    assert record.end_angle_deg == pytest.approx(360.0, abs=0.02)
    assert sim.position_deg() == pytest.approx(360.0, abs=1e-6)
    assert record.samples[-1].state == "Idle"
    assert any(s.state == "Run" for s in record.samples)
    assert_consistent(record.samples, 0.0, 360.0)
    fractions = [f for _, f in progress]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert record.feed_deg_per_min == pytest.approx(cruise_for_duration(360, 30, 30, 60) * 60)
    assert Trapezoid(360.0, record.feed_deg_per_min / 60, 30.0).duration == pytest.approx(30.0, abs=1e-3)
    a, b = record.samples[2], record.samples[3]
    assert table.angle_at(a.t) == pytest.approx(a.angle_deg)
    mid = table.angle_at(0.5 * (a.t + b.t))
    assert a.angle_deg <= mid <= b.angle_deg
    ts = np.array([s.t for s in record.samples])
    assert np.allclose(table.angle_at(ts), [s.angle_deg for s in record.samples])
    with pytest.raises(ValueError):
        table.angle_at(record.samples[-1].t + 3600.0)


def test_changed_acceleration_is_used_for_the_feed(table, sim):
    """Set `$120=5` through the driver, rotated 90 deg in 10 s: the feed is recomputed for the
    slower ramps (still lasting 10 s) and the rotation completes at the new acceleration."""
    table.unlock()
    table.command("$120=5")
    assert table.settings[120] == 5.0 and sim.firmware.settings[120] == 5.0
    record = table.rotate(90.0, 10.0)
    assert record.complete
    assert Trapezoid(90.0, record.feed_deg_per_min / 60, 5.0).duration == pytest.approx(10.0, abs=1e-3)
    assert record.feed_deg_per_min > cruise_for_duration(90, 10, 30, 60) * 60
    with pytest.raises(ValueError, match="shortest"):
        table.rotate(360.0, 2.0)


def test_stall_raises_and_rotation_is_not_complete(table, sim, events):
    """Armed a stall at 120 deg, rotated 360: the platter froze while the status said Run, the
    driver raised TurntableStalled near 120 deg, stopped the motor (soft reset -> ALARM:3, locked)
    and reported the position lost; the failed record is not complete. Then re-homed and a full
    rotation works again."""
    table.home()
    sim.inject(stall_at_deg=120.0)
    with pytest.raises(TurntableStalled) as info:
        table.rotate(360.0, 30.0, timeout=20.0)
    assert info.value.angle_deg == pytest.approx(120.0, abs=0.02)
    rotation = info.value.rotation
    assert rotation is not None and not rotation.complete
    assert rotation.samples[-1].state == "Run"
    assert rotation.end_angle_deg == pytest.approx(120.0, abs=0.02)
    assert not table.position_known and "stall" in table.lost_state
    until(lambda: table.state == "Alarm", what="Alarm after the stall reset")
    assert sim.state() == "Alarm"
    assert "alarm" in events.kinds()
    table.home()
    assert table.rotate(360.0, 30.0).complete


def test_a_rotation_past_its_deadline_raises_its_own_timeout(sim):
    """A stall the stall check would name only later (stall_timeout above the deadline, as the
    grbl-sim tests set it): the reader ends the rotation at its deadline with a TurntableTimeout
    saying how far it got, and wait() raises that one at once. (It used to take the job's own
    TurntableTimeout, a TimeoutError, for "not done yet" and, 5 s later, raise "the driver stopped
    watching it" instead: seen in CI when grbl-sim froze.)"""
    tt = Turntable(
        sim.port,
        time_scale=K,
        boot_wait=1.0,
        ack_timeout=0.5,
        status_timeout=1.0,
        stall_timeout=4.5,
        connect_timeout=10.0,
    )
    tt.connect()
    try:
        tt.home()
        sim.inject(stall_at_deg=30.0)
        job = tt.start_rotation(360.0, 10.0)  # 0.5 host s at K=20: deadline 4.25 s after start
        with pytest.raises(TurntableTimeout) as info:
            job.wait(timeout=30.0)
        assert "not finished by its deadline" in str(info.value)
        assert "30.0" in str(info.value)  # how far it got: 30 of 360 deg
        assert not info.value.rotation.complete
    finally:
        tt.close()


def test_disconnect_mid_rotation_fails_it_reconnects_and_reports_lost_state(table, sim, events):
    """Homed, armed a cable pull at 90 deg for 0.5 s, rotated 360: the rotation failed with
    TurntableDisconnected (never reported complete); the driver reconnected by itself when the link
    came back, reports the position unknown and the controller in its power-up Alarm; after homing,
    a rotation completes."""
    table.home()
    sim.inject(disconnect_at_deg=90.0, outage=0.5)
    with pytest.raises(TurntableDisconnected) as info:
        table.rotate(360.0, 30.0, timeout=20.0)
    rotation = info.value.rotation
    assert rotation is not None and not rotation.complete
    assert rotation.end_angle_deg is None or rotation.end_angle_deg < 360.0
    assert table.wait_connected(timeout=15.0)
    assert table.reconnects == 1 and sim.disconnects == 1
    assert not table.position_known and table.lost_state.startswith("disconnected")
    assert "disconnected" in events.kinds() and "reconnected" in events.kinds()
    until(lambda: table.state is not None)
    assert table.state == "Alarm"
    assert table.angle_deg == 0.0  # a fresh controller: the angle frame restarted
    table.home()
    assert table.position_known
    assert table.rotate(90.0, 5.0).complete


def test_calls_while_disconnected_fail_fast(table, sim):
    """Pulled the cable for 2 s while idle: a rotate() during the outage raises
    TurntableDisconnected at once instead of hanging; the driver is back after the outage."""
    sim.inject(disconnect=2.0)
    until(lambda: not table.connected, what="the disconnect to be seen")
    with pytest.raises(TurntableDisconnected):
        table.rotate(90.0, 5.0)
    with pytest.raises(TurntableDisconnected):
        table.unlock()
    assert table.wait_connected(timeout=15.0)


def test_noise_is_dropped_and_never_gives_a_wrong_angle(table, sim, events):
    """Started a 360 deg rotation, then garbled the next 8 status reports (junk lines and
    non-printable bytes inside reports): every one is dropped with a warning, the rotation still
    completes and every sample kept is consistent with the motion (monotonic, inside the range)."""
    table.home()
    job = table.start_rotation(360.0, 30.0)
    sim.inject(noise=8)
    record = job.wait(timeout=20.0)
    assert record.complete
    assert_consistent(record.samples, 0.0, 360.0)
    until(lambda: table.protocol_errors >= 8, what="the garbled reports to arrive")
    assert "protocol_error" in events.kinds()
    assert_consistent(table.history(), 0.0, 360.0)


def test_lost_ok_is_recovered_by_a_status_resync(table, sim, events):
    """Dropped the ok of `$X`, then of the rotation's G1: each time the driver waited its 0.5 s ack
    timeout, re-synced with `?`, took the ok as lost and carried on; the rotation completes."""
    sim.inject(drop_ok=1)
    table.unlock()
    assert table.lost_acks == 1
    until(lambda: table.state == "Idle")
    sim.inject(drop_ok=1)
    record = table.rotate(180.0, 15.0, timeout=20.0)
    assert record.complete and record.end_angle_deg == pytest.approx(180.0, abs=0.02)
    assert table.lost_acks == 2
    assert events.kinds().count("lost_ack") == 2


def test_errors_and_alarms_carry_their_names(table, sim, events):
    """Rotated while locked -> GrblError 9 with its GRBL name (rotation not complete); a G1 without
    feed -> GrblError 22; a hard-limit ALARM:1 pushed mid-rotation -> GrblAlarm 1 with its name,
    position lost."""
    with pytest.raises(GrblError) as info:
        table.rotate(90.0, 5.0)
    assert info.value.code == 9 and info.value.name == ERRORS[9].message
    assert info.value.rotation is not None and not info.value.rotation.complete
    table.unlock()
    with pytest.raises(GrblError) as info:
        table.command("G1 X10")
    assert info.value.code == 22 and info.value.name == "Feed rate has not yet been set or is undefined."
    table.home()
    job = table.start_rotation(360.0, 120.0)  # long: the alarm must land mid-rotation
    until(lambda: (table.angle_deg or 0.0) > 20.0, what="the platter to pass 20 deg")
    sim.inject(alarm=1)
    with pytest.raises(GrblAlarm) as alarm:
        job.wait(timeout=20.0)
    assert alarm.value.code == 1 and alarm.value.name == ALARMS[1].message
    assert alarm.value.short == "Hard limit" and alarm.value.position_lost
    assert not alarm.value.rotation.complete
    assert not table.position_known
    assert ("alarm", str(alarm.value)) in events


def test_hold_and_resume_during_a_rotation(table, sim):
    """Held a rotation past 30 deg: the state settles at Hold:0 and the angle stays put; resumed:
    the rotation completes (its deadline stretched by the hold) with Hold samples in its record."""
    table.home()
    job = table.start_rotation(360.0, 60.0)  # 3 host s: time to act mid-rotation on a slow machine
    until(lambda: (table.angle_deg or 0.0) > 30.0, what="the platter to pass 30 deg")
    held_at = table.hold()
    assert table.state == "Hold:0"
    time.sleep(0.3)
    assert table.angle_deg == held_at and table.state == "Hold:0"
    assert not job.done()
    table.resume()
    record = job.wait(timeout=20.0)
    assert record.complete
    assert any(s.state.startswith("Hold") for s in record.samples)
    assert_consistent(record.samples, 0.0, 360.0)


def test_stop_aborts_a_rotation(table, sim):
    """Called stop() from another thread during a rotation: rotate() raises (aborted, not
    complete), GRBL reports ALARM:3 for a reset in motion and the position is lost."""
    table.home()
    errors = []

    def run() -> None:
        try:
            table.rotate(360.0, 120.0, timeout=30.0)  # long: stop() must land mid-rotation
        except TurntableError as e:
            errors.append(e)

    worker = threading.Thread(target=run)
    worker.start()
    until(lambda: (table.angle_deg or 0.0) > 30.0, what="the platter to pass 30 deg")
    table.stop()
    worker.join(timeout=20.0)
    assert len(errors) == 1 and "stop()" in str(errors[0])
    assert not errors[0].rotation.complete
    until(lambda: table.state == "Alarm", what="the ALARM:3 lock")
    assert not table.position_known and table.lost_state.startswith("ALARM:3")


def test_connect_without_a_controller_times_out_cleanly(tmp_path):
    """Connected to `loop://` (echoes, never answers) and to a missing path: TurntableTimeout and
    TurntableDisconnected within the given timeouts, instead of hanging."""
    silent = Turntable("loop://", boot_wait=0.2, connect_timeout=0.6, reconnect=False)
    with pytest.raises(TurntableTimeout):
        silent.connect()
    silent.close()
    missing = Turntable(str(tmp_path / "nothing-here"), reconnect=False)
    with pytest.raises(TurntableDisconnected):
        missing.connect()
