"""The station scaled out: metadata in PostgreSQL, the queue on Redis, `station worker` processes
of their own (the local servers on 127.0.0.1:5432 and :6379; skipped where they do not run)."""

from __future__ import annotations

import os
import signal
import uuid

import pytest

from station.bench.harness import (
    FAST,
    StationProcess,
    WorkerProcess,
    admin_token,
    drop_postgres,
    postgres_url,
    redis_url,
    wait_for,
)


@pytest.fixture()
def scaled(tmp_path):
    redis = redis_url()
    if redis is None:
        pytest.skip("Redis is not reachable on 127.0.0.1:6379 (set LAYERSCAN_TEST_REDIS to use another)")
    pg = postgres_url()
    if pg is None:
        pytest.skip(
            "PostgreSQL is not reachable on 127.0.0.1:5432 with trust auth (set LAYERSCAN_TEST_POSTGRES to use another)"
        )
    name = f"layerscan-test-{uuid.uuid4().hex[:8]}"
    # Live fusion off: the fusion is to run on the separate workers (one of which is killed mid-job).
    settings = {
        **FAST,
        "data_dir": tmp_path / "shared",
        "database_url": pg,
        "queue_url": redis,
        "queue_name": name,
        "embedded_worker": False,
        "fusion_live": False,
    }
    yield settings
    drop_postgres(pg)
    import redis as redis_lib

    r = redis_lib.Redis.from_url(redis)
    for key in r.scan_iter(f"*{name}*"):
        r.delete(key)


def test_a_session_on_postgres_and_redis_with_separate_workers(scaled, tmp_path):
    """Capture naked and in one garment; the fusion's worker is killed mid-job and another
    `station worker` finishes it; both meshes download; the queue really lives in Redis."""
    token = admin_token(scaled)
    st = StationProcess(scaled, tmp_path / "station.log").start()
    w1 = WorkerProcess(scaled, tmp_path / "worker1.log").start()
    w2 = None
    try:
        with st.client(token) as api:
            health = wait_for(
                lambda: (h := api.get("/health").json())["checks"].get("workers") == 1 and h,
                60,
                "the worker to register",
            )
            assert health["status"] == "ok"
            sid = api.post("/sessions", json={"name": "scaled out", "garments": ["tshirt"]}).json()["id"]
            scan0 = api.post(f"/sessions/{sid}/captures", json={"layer": 0}).json()["scan"]

            def fusing():
                jobs = api.get("/jobs", params={"scan_id": scan0["id"], "kind": "fuse"}).json()["items"]
                return jobs[0] if jobs and jobs[0]["state"] == "running" and jobs[0]["progress"] >= 0.15 else None

            job = wait_for(fusing, 120, "the fusion to be under way")
            assert job["worker"].split(":")[2] == str(w1.pid)
            os.kill(w1.pid, signal.SIGKILL)
            w1.proc.wait()
            w2 = WorkerProcess(scaled, tmp_path / "worker2.log").start()

            s0 = wait_for(
                lambda: (s := api.get(f"/scans/{scan0['id']}").json())["state"] in ("ready", "failed") and s,
                150,
                "layer 0 after the worker was killed",
            )
            assert s0["state"] == "ready", s0
            j = api.get(f"/jobs/{job['id']}").json()
            assert j["state"] == "succeeded" and j["attempts"] == 2 and j["worker"] is None

            scan1 = api.post(f"/sessions/{sid}/captures", json={"layer": 1}).json()["scan"]
            s1 = wait_for(
                lambda: (s := api.get(f"/scans/{scan1['id']}").json())["state"] in ("in_review", "failed") and s,
                150,
                "layer 1",
            )
            assert s1["state"] == "in_review" and s1["garment"] == "tshirt", s1
            for s in (s0, s1):
                mesh = s["artifacts"]["scan"]
                r = api.get(f"/artifacts/{mesh['id']}/files/scan.ply")
                assert (
                    r.status_code == 200
                    and r.content.startswith(b"ply")
                    and len(r.content)
                    == next(
                        f["size"]
                        for f in api.get(f"/artifacts/{mesh['id']}").json()["files"]
                        if f["path"] == "scan.ply"
                    )
                )
            assert len(api.get("/artifacts", params={"session_id": sid, "kind": "scan"}).json()["items"]) == 2
            system = api.get("/system").json()
            assert system["settings"]["database_url"].startswith("postgresql+psycopg://") and system["settings"][
                "queue_url"
            ].startswith("redis://")
            assert system["embedded_worker"] is None
            workers = {w["pid"]: w for w in system["workers"] if w["kind"] == "worker"}
            assert workers[w2.pid]["alive"] and not workers[w1.pid]["alive"]
    finally:
        codes = [p.stop() for p in (w2, st) if p is not None]
        w1.kill()
    assert codes == [0] * len(codes), (w2.log()[-2000:] if w2 else "") + st.log()[-2000:]
    # The metadata is in PostgreSQL and the queue in Redis: no SQLite file was made for either.
    assert not (scaled["data_dir"] / "station.db").exists() and not (scaled["data_dir"] / "queue.db").exists()
    import psycopg

    with psycopg.connect(scaled["database_url"]) as c:
        assert c.execute("SELECT state FROM scans ORDER BY layer").fetchall() == [("ready",), ("in_review",)]
