"""The booth on a busy host: a capture with four CPU burners running on this two-core machine.

What failed before (load 8-14): the turntable driver's reader, starved of the interpreter lock by
the virtual camera's ray casting in the same process, sent no status query for seconds and
declared the turntable disconnected.  Now the camera renders and the simulated firmware runs in
processes of their own, and the watchdog counts unanswered queries, so the capture completes and
its frame angles still agree with where the motor really was.
"""

from __future__ import annotations

import json
import multiprocessing
import subprocess
import sys

import numpy as np
import pytest

from pipeline.synth.subject import make_subject, write_subject


def _burn() -> None:
    while True:
        pass


@pytest.fixture
def burners():
    """Four processes that each keep a core busy (twice the cores this machine has)."""
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_burn, daemon=True) for _ in range(4)]
    for p in procs:
        p.start()
    yield procs
    for p in procs:
        p.kill()
        p.join(5)


def test_a_capture_completes_with_four_cpu_burners_running(tmp_path, burners):
    """`station capture` (virtual camera, simulated turntable, time scale 4, a 12 s turn at 10
    frames/s) beside four burners: it completes (no false disconnect, no stall), covers the full
    turn, and every frame's recorded angle is within 0.5 degree of the motor's true angle."""
    subject = tmp_path / "s"
    write_subject(make_subject(4, []), subject, preview=False)
    out = tmp_path / "rot"
    r = subprocess.run(
        [sys.executable, "-m", "station.cli", "capture", "--camera", f"virtual:{subject}:0", "--turntable", "simulated",
         "--time-scale", "4", "--seconds", "12", "--fps", "10", "--out", str(out)],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert all(p.is_alive() for p in burners)  # the load was there throughout
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads((out / "manifest.json").read_text())
    a = np.array([f["angle_deg"] for f in m["frames"]])
    truth = np.array([f["truth_angle_deg"] for f in m["frames"]])
    assert m["stats"]["angle_span_deg"] > 358.0 and m["stats"]["dropped_frames"] == 0
    assert np.abs(a - truth).max() < 0.5, np.abs(a - truth).max()
