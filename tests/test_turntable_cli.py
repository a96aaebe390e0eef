"""``station turntable configure`` and ``station devices`` against real GRBL 1.1h and the simulator.

Both controllers boot with GRBL's factory settings (500 deg/min, 10 deg/s^2, homing off), with
which a capture's 30 s turn is impossible; the commands run as a user runs them, in a subprocess.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest


REPO = Path(__file__).resolve().parents[1]


def _station(*args: str, stdin=subprocess.DEVNULL) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "station.cli", *args], cwd=REPO, stdin=stdin, capture_output=True, text=True, timeout=120
    )


def test_configure_shows_the_settings_then_writes_and_reads_them_back(controller):
    """`configure PORT`: the four platter settings with their meaning and why a 30 s turn does
    not fit; `--max-rate 1440 --yes`: the change, written and read back; afterwards the driver
    accepts a capture-length turn on the same controller."""
    r = _station("turntable", "configure", controller.port)
    assert r.returncode == 0, r.stderr
    assert "GRBL 1.1h (build 20190830)" in r.stdout
    for text in ("$100 = 250 steps/deg", "$110 = 500 deg/min", "$120 = 10 deg/s^2", "$22  = 0"):
        assert text in r.stdout, r.stdout
    assert "shortest 360-degree turn 44.0 s: a 30 s turn needs $110 >= 752 deg/min" in r.stdout
    r = _station("turntable", "configure", controller.port, "--max-rate", "1440", "--yes")
    assert r.returncode == 0, r.stderr
    assert "$110=500 -> $110=1440" in r.stdout and "a 30 s turn is possible" in r.stdout
    assert "written and read back: $110=1440" in r.stdout
    table = controller.connect()
    try:
        assert table.settings[110] == 1440.0
        job = table.start_rotation(360.0, 30.0)  # refused before the change
        table.stop()
        with pytest.raises(Exception):
            job.wait(timeout=30.0)
    finally:
        table.close()


def test_configure_asks_before_writing(controller):
    """Without --yes: refuses outright when there is no terminal to ask on; on a terminal it
    asks, and "n" writes nothing while "y" writes."""
    r = _station("turntable", "configure", controller.port, "--acceleration", "60")
    assert r.returncode == 2 and "--yes" in r.stderr and "written" not in r.stdout
    for answer, code in ((b"n\n", 1), (b"y\n", 0)):
        master, slave = os.openpty()
        try:
            os.write(master, answer)
            r = _station("turntable", "configure", controller.port, "--acceleration", "60", stdin=slave)
        finally:
            os.close(slave)
            os.close(master)
        assert r.returncode == code, (r.stdout, r.stderr)
        assert "write 1 setting(s)" in r.stdout
    assert "written and read back: $120=60" in r.stdout
    r = _station("turntable", "configure", controller.port)
    assert "$120 = 60 deg/s^2" in r.stdout


def test_configure_refuses_values_grbl_cannot_hold(tmp_path):
    """`--max-rate 0`, `--steps-per-degree -5`, `--homing maybe`: refused with the reason before
    the port is even opened (this one does not exist)."""
    port = str(tmp_path / "no-such-port")
    r = _station("turntable", "configure", port, "--max-rate", "0", "--yes")
    assert r.returncode == 2 and "$110" in r.stderr and "> 0" in r.stderr
    r = _station("turntable", "configure", port, "--steps-per-degree", "-5", "--yes")
    assert r.returncode == 2 and "$100" in r.stderr and ">= 0" in r.stderr
    r = _station("turntable", "configure", port, "--homing", "maybe", "--yes")
    assert r.returncode == 2 and "on or off" in r.stderr


def test_devices_finds_the_controller_on_a_named_port(controller, tmp_path):
    """`station devices --port PTY`: the controller is found with its firmware version and platter
    settings, and the fix for a capture's turn names `station turntable configure`; a port with
    nothing behind it is listed as an error, not a controller."""
    silent = tmp_path / "nothing"
    silent.write_text("")
    r = _station("devices", "--port", controller.port, "--port", str(silent))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    found = [i for i, line in enumerate(lines) if line.startswith("found   turntable GRBL 1.1h")]
    assert len(found) == 1 and controller.port in lines[found[0]], r.stdout
    assert "$110 = 500 deg/min" in r.stdout and "shortest 360-degree turn 44.0 s" in r.stdout
    assert f"station turntable configure {controller.port} --max-rate 752" in r.stdout
    assert any(line.startswith("ERROR   turntable") and str(silent) in line for line in lines)
