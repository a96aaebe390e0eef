"""Crashes and restarts of the real station processes (SIGKILL: no chance to clean up)."""

from __future__ import annotations

import os
import signal

import pytest

from station.bench.harness import FAST, StationProcess, admin_token, wait_for


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers; look at its state
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False


@pytest.fixture()
def settings(tmp_path):
    return {**FAST, "data_dir": tmp_path / "data"}


def test_a_worker_killed_mid_job_is_replaced_and_the_job_completes(settings, tmp_path):
    """SIGKILL the embedded worker while it fuses: the daemon sees it die, puts its job back in the
    queue at once and starts a new worker, which takes the job over; the job succeeds on its second attempt and makes one artifact.
    (Live fusion off: with it the booth, not a worker, makes the Scan.)"""
    settings = {**settings, "fusion_live": False}
    token = admin_token(settings)
    st = StationProcess(settings, tmp_path / "station.log").start()
    try:
        with st.client(token) as api:
            sid = api.post("/sessions", json={"name": "crash"}).json()["id"]
            scan = api.post(f"/sessions/{sid}/captures", json={"layer": 0}).json()["scan"]

            def fusing():
                jobs = api.get("/jobs", params={"scan_id": scan["id"], "kind": "fuse"}).json()["items"]
                return jobs[0] if jobs and jobs[0]["state"] == "running" and jobs[0]["progress"] >= 0.15 else None

            job = wait_for(fusing, 120, "the fusion to be under way")
            first = api.get("/system").json()["embedded_worker"]["pid"]
            assert job["worker"].split(":")[2] == str(first)
            os.kill(first, signal.SIGKILL)

            def finished():
                j = api.get(f"/jobs/{job['id']}").json()
                return j if j["state"] in ("succeeded", "failed") else None

            done = wait_for(finished, 120, "the job to finish after the worker was killed")
            assert done["state"] == "succeeded" and done["attempts"] == 2, done
            system = api.get("/system").json()
            assert system["embedded_worker"]["restarts"] == 1 and system["embedded_worker"]["pid"] not in (None, first)
            requeued = api.get("/events/log", params={"type": "job.requeued", "session_id": sid}).json()["items"]
            # The daemon saw its worker die and put the job back at once (no wait for the lease).
            assert any(e["data"]["id"] == job["id"] and "died" in e["data"]["message"] for e in requeued), requeued
            arts = api.get("/artifacts", params={"session_id": sid, "kind": "scan"}).json()["items"]
            assert len(arts) == 1 and arts[0]["job_id"] == job["id"]
            # the naked layer is fitted after it is fused; the scan is ready when both stages are done
            ready = wait_for(
                lambda: (s := api.get(f"/scans/{scan['id']}").json())["state"] in ("ready", "failed") and s,
                300,
                "the scan to be fitted after its fusion",
            )
            assert ready["state"] == "ready", ready
            assert api.get(f"/artifacts/{arts[0]['id']}/files/scan.ply").status_code == 200
        staging = settings["data_dir"] / "artifacts" / ".staging"
        assert not [p.name for p in staging.iterdir() if p.name.startswith(f"job{job['id']}-")]
    finally:
        assert st.stop() == 0, st.log()[-3000:]


def test_a_daemon_killed_mid_capture_marks_the_capture_failed_on_restart(settings, tmp_path):
    """SIGKILL the daemon while the platter turns: its worker goes with it; the next daemon fails the
    scan and its job with the reason and removes the partial rotation; the booth works again, and
    an operator's abort fails that capture naming who aborted it."""
    token = admin_token(settings)
    st = StationProcess(settings, tmp_path / "station.log").start()
    with st.client(token) as api:
        sid = api.post("/sessions", json={"name": "power cut"}).json()["id"]
        r = api.post(f"/sessions/{sid}/captures", json={"layer": 0})
        scan, job = r.json()["scan"], r.json()["job"]
        current = wait_for(
            lambda: (c := api.get("/devices").json()["current"] or {}).get("frames", 0) > 3 and c,
            60,
            "frames to arrive",
        )
        worker_pid = api.get("/system").json()["embedded_worker"]["pid"]
    st.kill()
    wait_for(lambda: not _alive(worker_pid), 10, "the orphaned worker to stop")
    wait_for(lambda: not _alive(current["live_fusion_pid"]), 10, "the orphaned live fusion process to stop")
    staging = settings["data_dir"] / "artifacts" / ".staging"
    assert [p for p in staging.iterdir() if p.name.startswith("capture-")], "the killed capture left its partial files"

    st2 = StationProcess({**settings, "port": None}, tmp_path / "station2.log").start()
    try:
        with st2.client(token) as api:
            s = api.get(f"/scans/{scan['id']}").json()
            assert s["state"] == "failed" and s["failure_reason"].startswith("interrupted: the station daemon"), s
            assert "capture the layer again" in s["failure_reason"]
            j = api.get(f"/jobs/{job['id']}").json()
            assert j["state"] == "failed" and "interrupted" in j["error"]
            assert api.get("/artifacts", params={"session_id": sid}).json()["items"] == []
            assert scan["id"] in api.get("/system").json()["daemon"]["recovered_scans"]
            assert not [p for p in staging.iterdir() if p.name.startswith("capture-")]

            # The booth works again: capture the layer anew, and abort it.
            r = api.post(f"/sessions/{sid}/captures", json={"layer": 0})
            assert r.status_code == 202, r.text
            assert r.json()["scan"]["version"] == 2
            wait_for(
                lambda: (api.get("/devices").json()["current"] or {}).get("frames", 0) > 0,
                60,
                "the new capture to turn",
            )
            assert api.post("/devices/abort").status_code == 200
            s2 = wait_for(
                lambda: (x := api.get(f"/scans/{r.json()['scan']['id']}").json())["state"] == "failed" and x,
                30,
                "the abort",
            )
            assert s2["failure_reason"] == "aborted by test (token 1)"
            assert api.post("/devices/abort").status_code == 409  # nothing runs now
    finally:
        assert st2.stop() == 0, st2.log()[-3000:]


def test_a_daemon_killed_while_its_live_fusion_finishes_leaves_the_scan_to_a_worker(settings, tmp_path):
    """SIGKILL the daemon after the rotation is stored, while its live fusion finishes the mesh:
    the rotation is kept, the next daemon's reaper hands the fuse job (its lease run out) to a
    worker, which fuses the stored rotation; one Scan, and the layer is fitted as usual."""
    token = admin_token(settings)
    st = StationProcess(settings, tmp_path / "station.log").start()
    with st.client(token) as api:
        sid = api.post("/sessions", json={"name": "power cut after the turn"}).json()["id"]
        scan = api.post(f"/sessions/{sid}/captures", json={"layer": 0}).json()["scan"]

        def finishing():
            jobs = api.get("/jobs", params={"scan_id": scan["id"], "kind": "fuse"}).json()["items"]
            return (
                jobs[0]
                if jobs and jobs[0]["state"] == "running" and "finishing the mesh" in (jobs[0]["message"] or "")
                else None
            )

        job = wait_for(finishing, 120, "the live fusion to finish the mesh", interval=0.05)
        assert job["worker"] == api.get("/system").json()["daemon"]["id"], job  # the booth's, not a worker's
        assert [a["kind"] for a in api.get("/artifacts", params={"session_id": sid}).json()["items"]] == ["rotation"]
    st.kill()

    st2 = StationProcess({**settings, "port": None}, tmp_path / "station2.log").start()
    try:
        with st2.client(token) as api:
            done = wait_for(
                lambda: (j := api.get(f"/jobs/{job['id']}").json())["state"] in ("succeeded", "failed") and j,
                180,
                "the fuse job to finish on a worker",
            )
            assert done["state"] == "succeeded" and done["attempts"] == 2 and "fused live" not in done["message"], done
            requeued = api.get("/events/log", params={"type": "job.requeued", "session_id": sid}).json()["items"]
            assert any(
                e["data"]["id"] == job["id"] and "stopped renewing its lease" in e["data"]["message"] for e in requeued
            )
            arts = api.get("/artifacts", params={"session_id": sid, "kind": "scan"}).json()["items"]
            assert len(arts) == 1 and arts[0]["job_id"] == job["id"] and "live" not in arts[0]["meta"]
            ready = wait_for(
                lambda: (s := api.get(f"/scans/{scan['id']}").json())["state"] in ("ready", "failed") and s,
                300,
                "the scan to be fitted",
            )
            assert ready["state"] == "ready", ready
    finally:
        assert st2.stop() == 0, st2.log()[-3000:]


def test_a_second_daemon_on_the_same_data_directory_is_refused(settings, tmp_path):
    st = StationProcess(settings, tmp_path / "one.log").start()
    try:
        second = StationProcess({**settings, "port": None}, tmp_path / "two.log")
        with pytest.raises(RuntimeError, match="another station daemon"):
            second.start(timeout=60)
        assert f"pid {st.pid}" in second.log()
    finally:
        assert st.stop() == 0
