"""The station under faults (issue 20): its live fusion killed or hung mid-capture, a session
deleted while its Scan is still being finished, the daemon stopped then, its worker killed.  A real
`station serve` with the virtual booth and its embedded worker (SQLite)."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from station.bench.harness import FAST, StationProcess, admin_token, wait_for


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


@pytest.fixture(scope="module")
def settings(tmp_path_factory):
    d = tmp_path_factory.mktemp("faults")
    return {**FAST, "data_dir": d / "data", "fusion_live_deadline": 120.0, "job_lease_seconds": 20.0}


@pytest.fixture(scope="module")
def station(settings, tmp_path_factory):
    token = admin_token(settings)
    st = StationProcess(settings, tmp_path_factory.mktemp("faults-log") / "station.log").start()
    yield st, token
    st.stop()


def _staging(settings) -> list[str]:
    root = settings["data_dir"] / "artifacts" / ".staging"
    return sorted(p.name for p in root.iterdir()) if root.is_dir() else []


def _capture_with(api, name: str, fault) -> tuple[dict, int]:
    """Capture layer 0 of a new session; ``fault(pid)`` is done to the live fusion process once it
    has frames.  Returns (the scan once its capture ended, the live fusion's pid)."""
    sid = api.post("/sessions", json={"name": name}).json()["id"]
    r = api.post(f"/sessions/{sid}/captures", json={"layer": 0})
    assert r.status_code == 202, r.text
    scan_id = r.json()["scan"]["id"]
    cur = wait_for(
        lambda: (
            (c := api.get("/devices").json()["current"]) and c.get("live_fusion_pid") and c.get("frames", 0) >= 3 and c
        ),
        300,
        "live fusion with frames",
    )
    pid = cur["live_fusion_pid"]
    fault(pid)
    scan = wait_for(
        lambda: (s := api.get(f"/scans/{scan_id}").json())["state"] != "capturing" and s, 120, "the capture to end"
    )
    return scan, pid


def _fuse_job(api, scan_id: int) -> dict:
    jobs = api.get("/jobs", params={"scan_id": scan_id, "kind": "fuse"}).json()["items"]
    assert jobs, api.get("/jobs", params={"scan_id": scan_id}).json()
    return jobs[0]


def test_a_half_written_answer_from_a_dead_fusion_process_is_end_of_file():
    """The reader of the fusion process's answers is given a message header promising 1 MB, ten
    bytes of it, then the writer dies: the reader ends (end-of-file) instead of waiting for the
    rest for ever -- the capture thread's hang of the issue."""
    import multiprocessing

    from station.live_fusion import LiveFusion

    ctx = multiprocessing.get_context("spawn")
    reader_end, writer_end = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_half_message, args=(writer_end,))
    p.start()
    writer_end.close()  # as LiveFusion does: only the child holds the write end
    lf = LiveFusion.__new__(LiveFusion)
    lf._outbox, lf._changed, lf._preview, lf._error, lf._result, lf._ended = (
        reader_end,
        threading.Condition(),
        None,
        None,
        None,
        False,
    )
    t = threading.Thread(target=lf._read, daemon=True)
    t.start()
    t.join(20)
    p.join(10)
    assert not t.is_alive() and lf._ended and lf._result is None


def _half_message(conn) -> None:
    import struct

    os.write(conn.fileno(), struct.pack("!i", 1 << 20) + b"0123456789")
    os._exit(0)


def test_live_fusion_killed_mid_capture_hands_the_scan_to_a_worker(station, settings):
    """SIGKILL to the live fusion process while the platter turns: the capture is stored, and the
    fuse job is done by a worker from the stored rotation (or fails with a reason) within a
    minute of the turn's end -- not left at 90 % for good."""
    st, token = station
    with st.client(token) as api:
        scan, pid = _capture_with(api, "live fusion killed", lambda pid: os.kill(pid, signal.SIGKILL))
        assert scan["state"] != "failed", scan
        t = time.monotonic()
        job = wait_for(
            lambda: (j := _fuse_job(api, scan["id"]))["state"] in ("succeeded", "failed") and j,
            60,
            "the fuse job to end",
        )
        assert job["state"] == "succeeded" or job["error"], job
        assert job["worker"] is None and time.monotonic() - t < 60
        events = api.get(
            "/events/log", params={"session_id": scan["session_id"], "type": "job.requeued", "limit": 20}
        ).json()["items"]
        assert any("live fusion failed" in e["data"]["message"] for e in events), events
        assert not _alive(pid)
        wait_for(
            lambda: not [n for n in _staging(settings) if n.startswith(f"capture-scan{scan['id']}-")],
            30,
            "the capture's staging folder to go",
        )


def test_deleting_the_session_removes_the_live_fusion_spool(station, settings):
    """The live fusion hangs (SIGSTOP) during the capture, so after the turn its Scan waits to be
    finished, the spool of the subject's frames on disk; DELETE of the session then kills it and
    removes the spool and the capture's staging folder at once."""
    st, token = station
    with st.client(token) as api:
        scan, pid = _capture_with(api, "live fusion hung, then deleted", lambda pid: os.kill(pid, signal.SIGSTOP))
        prefix = f"capture-scan{scan['id']}-"
        job = wait_for(
            lambda: (
                (j := _fuse_job(api, scan["id"]))["state"] == "running" and "finishing the mesh" in j["message"] and j
            ),
            60,
            "the live fusion to be finishing",
        )
        spool = [
            p
            for n in _staging(settings)
            if n.startswith(prefix)
            for p in (settings["data_dir"] / "artifacts" / ".staging" / n / "live-spool").glob("*")
        ]
        assert spool, "the hung live fusion's spool holds the frames"
        r = api.delete(f"/sessions/{scan['session_id']}")
        assert r.status_code == 200, r.text
        assert not [n for n in _staging(settings) if n.startswith(prefix)], _staging(settings)
        wait_for(lambda: not _alive(pid), 10, "the hung fusion process to be killed")
        assert api.get(f"/jobs/{job['id']}").status_code == 404


def test_a_dead_worker_is_not_shown_running_and_its_jobs_go_back_at_once(station):
    """SIGKILL to the embedded worker: /system shows it lost (not running) within seconds, a new
    one is started, and the dead one's running job is requeued without waiting for its lease."""
    st, token = station
    with st.client(token) as api:
        pid = wait_for(lambda: api.get("/system").json()["embedded_worker"]["pid"], 30, "the embedded worker")
        wait_for(
            lambda: any(w["pid"] == pid and w["state"] == "running" for w in api.get("/system").json()["workers"]),
            30,
            "its record",
        )
        os.kill(pid, signal.SIGKILL)
        t = time.monotonic()
        rec = wait_for(
            lambda: [w for w in api.get("/system").json()["workers"] if w["pid"] == pid and w["state"] != "running"],
            15,
            "the dead worker shown not running",
        )
        assert rec[0]["state"] == "lost" and not rec[0]["alive"] and time.monotonic() - t < 15
        wait_for(
            lambda: (w := api.get("/system").json()["embedded_worker"]["pid"]) and w != pid, 30, "a new embedded worker"
        )


def test_the_daemon_stops_on_sigterm_within_10_s_while_its_live_fusion_hangs(station, settings, tmp_path):
    """The live fusion hangs (SIGSTOP) after a capture; SIGTERM to the daemon: it exits 0 within
    10 s, the hung process is gone, and after a restart a worker makes the Scan (nothing lost)."""
    st, token = station
    with st.client(token) as api:
        scan, pid = _capture_with(api, "live fusion hung, daemon stopped", lambda pid: os.kill(pid, signal.SIGSTOP))
        wait_for(
            lambda: (
                (j := _fuse_job(api, scan["id"]))["state"] == "running" and "finishing the mesh" in j["message"] and j
            ),
            60,
            "the live fusion to be finishing",
        )
    t = time.monotonic()
    st.proc.send_signal(signal.SIGTERM)
    st.proc.wait(timeout=30)
    took = time.monotonic() - t
    assert st.proc.returncode == 0 and took < 10.0, (st.proc.returncode, took, st.log()[-3000:])
    wait_for(lambda: not _alive(pid), 10, "the hung fusion process to be gone")
    assert "Traceback" not in st.log(), st.log()[-5000:]
    again = StationProcess(settings, tmp_path / "station-again.log").start()
    try:
        with again.client(token) as api:
            job = wait_for(
                lambda: (j := _fuse_job(api, scan["id"]))["state"] in ("succeeded", "failed") and j,
                120,
                "the fuse job after the restart",
            )
            assert job["state"] == "succeeded", job
    finally:
        assert again.stop() == 0


def test_a_worker_silent_for_15_s_loses_its_jobs_before_its_lease_runs_out(tmp_path):
    """A worker on another host killed outright (nobody sees it die): once its heartbeat is 15 s
    old the reaper records it lost and puts its running job back, although the job's lease (30
    min here) has long to run; a live worker's job is left alone."""
    import datetime as dt

    import sqlalchemy as sa

    from station.service.db import Database, migrate, utcnow
    from station.service.jobs import claim, reap
    from station.service.models import Job, SubjectSession, WorkerRecord

    db = Database(f"sqlite:///{tmp_path / 'station.db'}")
    migrate(db)
    with db.write() as s:
        sess = SubjectSession(name="x", garments=[])
        s.add(sess)
        s.flush()
        ids = []
        for k in range(2):
            j = Job(
                kind="fuse",
                session_id=sess.id,
                layer=0,
                state="queued",
                inputs={},
                inputs_key=str(k) * 64,
                params={},
                max_attempts=3,
            )
            s.add(j)
            s.flush()
            ids.append(j.id)
        old = utcnow() - dt.timedelta(seconds=40)
        s.add_all([WorkerRecord(id="worker:far:1:a", kind="worker", host="far", pid=1, last_seen_at=old),
                   WorkerRecord(id="worker:near:2:b", kind="worker", host="near", pid=2)])  # fmt: skip
    with db.write() as s:
        claim(s, ids[0], "worker:far:1:a", 1800.0)
        claim(s, ids[1], "worker:near:2:b", 1800.0)
    with db.write() as s:
        assert reap(s, 60.0) == [ids[0]]
    with db.read() as s:
        a, b = s.get(Job, ids[0]), s.get(Job, ids[1])
        assert a.state == "queued" and "is gone (no heartbeat)" in a.message and b.state == "running"
        assert s.scalar(sa.select(WorkerRecord.state).where(WorkerRecord.id == "worker:far:1:a")) == "lost"
    db.dispose()
