"""The test and benchmark harness: a real station in child processes (:class:`StationProcess`,
:class:`WorkerProcess`, :func:`admin_token` of :mod:`station.service.processes`, imported from here
by the tests and ``station bench api``), :data:`FAST` settings, :func:`serve_for_tests`, a session
with a virtual character (:func:`virtual_character`), :func:`wait_for`; :func:`postgres_url` and
:func:`redis_url` say whether the local servers can be used.
"""

from __future__ import annotations

import contextlib
import os
import time
import uuid
from pathlib import Path
from typing import Any

from station.service.processes import StationProcess, WorkerProcess, admin_token, free_port

__all__ = [
    "FAST",
    "StationProcess",
    "WorkerProcess",
    "admin_token",
    "drop_postgres",
    "free_port",
    "postgres_url",
    "redis_url",
    "serve_for_tests",
    "virtual_character",
    "wait_for",
]

PG_ADMIN_URL = os.environ.get("LAYERSCAN_TEST_POSTGRES", "postgresql://postgres@127.0.0.1:5432/test")
REDIS_URL = os.environ.get("LAYERSCAN_TEST_REDIS", "redis://127.0.0.1:6379/0")

# Small, fast captures and fusion: a few seconds each on two cores.
FAST = {
    "time_scale": 20.0,
    "fps": 5.0,
    "capture_seconds": 12.0,
    "fusion_voxel_size": 0.006,
    "fusion_frame_step": 1,
    "fusion_target_vertices": 8000,
    "virtual_subject_layers": "tshirt",
    "virtual_subject_seed": 3,
    "job_lease_seconds": 5.0,  # short, so a killed worker is replaced quickly; long enough for a busy host
    "job_retry_delay": 0.5,
    "log_level": "info",
    "webhook_allow": '["127.0.0.1"]',  # the tests' receivers listen on loopback
}


def serve_for_tests(settings: dict[str, Any], folder: Path):
    """A pytest fixture's body: a station on ``settings`` (its log in ``folder``) and an admin
    token; yields (station, token), then stops it and checks it stopped cleanly, with no
    traceback in its log."""
    token = admin_token(settings)
    st = StationProcess(settings, Path(folder) / "station.log").start()
    yield st, token
    code = st.stop()
    log = st.log()
    assert code == 0, log[-3000:]
    assert "Traceback" not in log, log[-5000:]


def virtual_character(
    settings: dict[str, Any], name: str = "animation subject", layers: tuple[str, ...] = ("tshirt",), seed: int = 3
) -> dict[str, int]:
    """A session whose dressed character is a virtual subject's exact garments (what ``station
    character`` writes), put straight into the station's database and artifact store (migrating
    first) the way the dress job records its result: for tests of what follows the character (the
    animation) without scanning, fitting, extracting and approving every layer first.

    Returns:
        {"session_id", "artifact_id"} of the new session and its ``character`` artifact.
    """
    import hashlib
    import shutil

    from pipeline.formats.character import save_character
    from pipeline.synth.character import character_from_subject
    from pipeline.synth.subject import make_subject
    from station.service.db import Database, migrate
    from station.service.jobs import record_artifact
    from station.service.models import SubjectSession
    from station.service.settings import load_settings
    from station.service.storage import ArtifactStore

    s = load_settings(**{k: v for k, v in settings.items() if k in ("data_dir", "database_url")})
    character = character_from_subject(make_subject(seed, list(layers)))
    store = ArtifactStore(s.artifacts_dir)
    staging = store.staging("virtual-character")
    try:
        save_character(character, staging / "character")
        stored = store.ingest(staging / "character", "character")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    db = Database(s.resolved_database_url)
    try:
        migrate(db)
        with db.write() as session:
            sess = SubjectSession(
                name=name,
                subject_ref=None,
                notes=f"virtual subject {seed}: the character is its exact garments",
                garments=list(layers),
            )
            session.add(sess)
            session.flush()
            files = {"doc": "character.json", "body": "body.npz", "mesh": "body.ply"} | {
                f"layer_{i}": f"layer_{i}_{t}.ply" for i, t in enumerate(layers, start=1)
            }
            art, _ = record_artifact(session, session_id=sess.id, scan_id=None, layer=len(layers), kind="character", stored=stored,
                                     inputs_key=hashlib.sha256(f"virtual-character:{stored.content_hash}".encode()).hexdigest(),
                                     meta={"source": f"virtual subject {seed}", "layers": [{"index": i, "type": t} for i, t in enumerate(layers, start=1)], "files": files},
                                     job_id=None)  # fmt: skip
            out = {"session_id": sess.id, "artifact_id": art.id}
    finally:
        db.dispose()
    return out


def wait_for(fn, timeout: float, what: str, interval: float = 0.2):
    """Call ``fn`` until it returns something truthy; AssertionError naming ``what`` on time-out."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = fn()
        if last:
            return last
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}; last: {last!r}")


def postgres_url() -> str | None:
    """A fresh PostgreSQL database URL on the local server, or None if it cannot be reached."""
    try:
        import psycopg
    except ImportError:
        return None
    try:
        with psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=3) as c:
            name = f"layerscan_test_{uuid.uuid4().hex[:10]}"
            c.execute(f'CREATE DATABASE "{name}"')
    except Exception:
        return None
    return PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + name


def drop_postgres(url: str) -> None:
    import psycopg

    name = url.rsplit("/", 1)[1]
    with contextlib.suppress(Exception), psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=3) as c:
        c.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def redis_url() -> str | None:
    try:
        import redis
    except ImportError:
        return None
    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2).ping()
    except Exception:
        return None
    return REDIS_URL
