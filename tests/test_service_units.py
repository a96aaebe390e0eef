"""The station service's parts on a real SQLite file (and PostgreSQL where it runs): settings,
migrations, the artifact store, archive unpacking, tokens, the job lifecycle."""

from __future__ import annotations

import datetime as dt
import io
import os
import tarfile
import zipfile

import pytest
import sqlalchemy as sa

from station.service import auth
from station.service.db import Database, current_revision, head_revision, migrate, utcnow
from station.service.jobs import claim, fail_or_retry, reap, record_artifact, renew
from station.service.models import Artifact, Base, Job, Scan, SubjectSession
from station.service.settings import load_settings
from station.service.storage import ArtifactStore, UnsafePath, folder_hash, safe_relative
from station.service.uploads import ArchiveError, unpack


@pytest.fixture()
def db(tmp_path):
    d = Database(f"sqlite:///{tmp_path / 'station.db'}")
    migrate(d)
    yield d
    d.dispose()


# --- settings --------------------------------------------------------------------------------------


def test_settings_come_from_overrides_then_environment_then_toml(tmp_path, monkeypatch):
    toml = tmp_path / "station.toml"
    toml.write_text('port = 9000\nfps = 12.5\ncamera = "oakd"\ncors_origins = ["http://booth.local"]\n')
    monkeypatch.setenv("LAYERSCAN_FPS", "20")
    s = load_settings(config_file=toml, data_dir=tmp_path / "d", camera="virtual")
    assert (s.port, s.fps, s.camera, s.cors_origins) == (9000, 20.0, "virtual", ["http://booth.local"])
    assert s.resolved_database_url == f"sqlite:///{tmp_path / 'd' / 'station.db'}"
    assert s.resolved_queue_url == f"sqlite:///{tmp_path / 'd' / 'queue.db'}"
    pg = load_settings(database_url="postgresql://me:secret@db.example/layerscan", data_dir=tmp_path)
    assert pg.resolved_database_url.startswith("postgresql+psycopg://me:secret@")
    assert pg.public_dict()["database_url"] == "postgresql+psycopg://me:***@db.example/layerscan"


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"database_url": "mysql://x"}, "use sqlite:///PATH or postgresql://"),
        ({"queue_url": "amqp://x"}, "use sqlite:///PATH or redis://"),
        ({"port": 70000}, "port"),
        ({"turntable": "/dev/ttyACM0", "time_scale": 10.0}, "only applies to the simulated turntable"),
        ({"bootstrap_admin_token": "hunter2"}, "a token reads lsk_"),
        ({"log_level": "loud"}, "log_level"),
        ({"no_such_setting": 1}, "no_such_setting"),
    ],
)
def test_invalid_settings_are_refused_naming_the_field(bad, message, tmp_path):
    with pytest.raises(ValueError, match=message):
        load_settings(data_dir=tmp_path, **bad)


def test_a_missing_config_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        load_settings(config_file=tmp_path / "absent.toml")


# --- migrations -------------------------------------------------------------------------------------


def _schema_diff(database: Database) -> list:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    with database.engine.connect() as c:
        return compare_metadata(MigrationContext.configure(c, opts={"compare_type": True}), Base.metadata)


def test_migrations_build_exactly_the_models_on_sqlite(db, tmp_path):
    assert current_revision(db) == head_revision()
    assert _schema_diff(db) == []
    assert migrate(db) == (head_revision(), head_revision())  # idempotent
    with db.read() as s:
        assert s.execute(sa.text("PRAGMA journal_mode")).scalar() == "wal"
        assert s.execute(sa.text("PRAGMA foreign_keys")).scalar() == 1


def test_migrations_build_exactly_the_models_on_postgres():
    from station.bench.harness import drop_postgres, postgres_url

    url = postgres_url()
    if url is None:
        pytest.skip("PostgreSQL is not reachable on 127.0.0.1:5432")
    d = Database(load_settings(database_url=url, data_dir="/tmp").resolved_database_url)
    try:
        assert migrate(d) == (None, head_revision())
        assert _schema_diff(d) == []
    finally:
        d.dispose()
        drop_postgres(url)


# --- the artifact store -------------------------------------------------------------------------


def test_the_store_is_content_addressed_and_write_once(tmp_path):
    store = ArtifactStore(tmp_path / "artifacts")
    a = store.staging("t")
    (a / "sub").mkdir()
    (a / "sub" / "x.bin").write_bytes(b"hello")
    (a / "y.json").write_text("{}")
    digest = folder_hash(a)[0]
    first = store.ingest(a, "scan")
    assert first.content_hash == digest and first.file_count == 2 and first.size_bytes == 7
    assert not a.exists() and (store.root / first.path / "sub" / "x.bin").read_bytes() == b"hello"
    b = store.staging("t")
    (b / "sub").mkdir()
    (b / "sub" / "x.bin").write_bytes(b"hello")
    (b / "y.json").write_text("{}")
    assert store.ingest(b, "scan") == first and not b.exists()  # identical content: one folder
    c = store.staging("t")
    (c / "y.json").write_text("{ }")
    (c / "sub").mkdir()
    (c / "sub" / "x.bin").write_bytes(b"hello")
    assert store.ingest(c, "scan").content_hash != digest
    d = store.staging("t")
    os.symlink("/etc/passwd", d / "link")
    with pytest.raises(UnsafePath, match="regular files only"):
        store.ingest(d, "scan")


@pytest.mark.parametrize(
    "name", ["../x", "a/../../x", "/etc/passwd", "a\\..\\x", "a\0b", ".hidden", "a/.git/config", "C:/x", "", "./"]
)
def test_member_names_from_requests_are_validated(name):
    with pytest.raises(UnsafePath):
        safe_relative(name)


def test_members_resolve_inside_their_artifact_only(tmp_path):
    store = ArtifactStore(tmp_path / "artifacts")
    s = store.staging("t")
    (s / "scan.ply").write_bytes(b"ply")
    os.symlink(tmp_path, s / "escape")
    with pytest.raises(UnsafePath):  # symlinks are refused at ingest already
        store.ingest(s, "scan")
    (s / "escape").unlink()
    stored = store.ingest(s, "scan")
    assert store.member(stored.path, "scan.ply").read_bytes() == b"ply"
    assert store.member(stored.path, "./scan.ply").name == "scan.ply"
    # a link planted into the store afterwards still cannot lead out
    os.symlink(tmp_path, store.root / stored.path / "planted")
    with pytest.raises(UnsafePath, match="outside the artifact"):
        store.member(stored.path, "planted/artifacts")
    with pytest.raises(FileNotFoundError):
        store.member(stored.path, "nothing.ply")
    with pytest.raises(UnsafePath):
        store.folder("../../etc")


# --- archives -----------------------------------------------------------------------------------


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for k, v in members.items():
            z.writestr(k, v)
    return buf.getvalue()


def test_archives_unpack_with_one_top_folder_stripped(tmp_path):
    (tmp_path / "a.zip").write_bytes(_zip({"rot/manifest.json": b"{}", "rot/depth/000000.png": b"p"}))
    assert unpack(tmp_path / "a.zip", tmp_path / "out", 1000) == 3
    assert sorted(p.relative_to(tmp_path / "out").as_posix() for p in (tmp_path / "out").rglob("*") if p.is_file()) == [
        "depth/000000.png",
        "manifest.json",
    ]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        info = tarfile.TarInfo("intrinsics.json")
        info.size = 2
        t.addfile(info, io.BytesIO(b"{}"))
    (tmp_path / "b.tgz").write_bytes(buf.getvalue())
    unpack(tmp_path / "b.tgz", tmp_path / "out2", 1000)
    assert (tmp_path / "out2" / "intrinsics.json").read_bytes() == b"{}"


def test_archives_that_escape_link_or_explode_are_refused(tmp_path):
    cases = {
        "slip.zip": (_zip({"../../evil": b"x"}), "unsafe archive member"),
        "abs.zip": (_zip({"/tmp/evil": b"x"}), "unsafe archive member"),
        "bomb.zip": (_zip({"big.bin": b"\0" * 5_000_000}), "more than the station accepts"),
        "dup.zip": (_zip({"a/x": b"1", "b/../a/x": b"2"}), "unsafe archive member"),
    }
    for name, (data, msg) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ArchiveError, match=msg):
            unpack(tmp_path / name, tmp_path / f"out-{name}", 1_000_000)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as t:
        link = tarfile.TarInfo("passwd")
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        t.addfile(link)
    (tmp_path / "link.tar").write_bytes(buf.getvalue())
    with pytest.raises(ArchiveError, match="no links"):
        unpack(tmp_path / "link.tar", tmp_path / "out-link", 1000)
    assert not (tmp_path / "evil").exists() and not (tmp_path.parent / "evil").exists()


# --- tokens -------------------------------------------------------------------------------------


def test_tokens_authenticate_until_revoked_or_expired(db):
    with db.write() as s:
        row, token = auth.create_token(s, "booth", "operator")
        _, short = auth.create_token(s, "temp", "asset", expires_in=dt.timedelta(seconds=-1))
    assert token.startswith("lsk_") and len(token) == 4 + 8 + 1 + 32
    with db.write() as s:
        assert auth.authenticate(s, token).role == "operator"
        stored = s.get(type(row), row.id)
        assert token.split("_")[2] not in (stored.secret_hash, stored.prefix) and stored.last_used_at is not None
        with pytest.raises(auth.AuthError, match="expired"):
            auth.authenticate(s, short)
        with pytest.raises(auth.AuthError, match="unknown token"):
            auth.authenticate(s, token[:-1] + ("A" if token[-1] != "A" else "B"))
        with pytest.raises(auth.AuthError, match="malformed"):
            auth.authenticate(s, "Bearer " + token)
        with pytest.raises(auth.AuthError, match="missing"):
            auth.authenticate(s, None)
        auth.revoke(s, row.id)
    with db.write() as s, pytest.raises(auth.AuthError, match="revoked"):
        auth.authenticate(s, token)
    with db.write() as s, pytest.raises(ValueError, match="unknown role"):
        auth.create_token(s, "x", "root")
    # what each role may do
    assert [r for r in ("asset", "reviewer", "operator", "admin") if auth.allowed(r, "operate")] == [
        "operator",
        "admin",
    ]
    assert [r for r in ("asset", "reviewer", "operator", "admin") if auth.allowed(r, "webhooks")] == [
        "admin"
    ]  # a webhook makes the station call a URL
    assert [r for r in ("asset", "reviewer", "operator", "admin") if auth.allowed(r, "review")] == [
        "reviewer",
        "operator",
        "admin",
    ]


def test_an_expired_token_row_is_read_again_by_one_request_while_the_others_go_on(db):
    """Tried: 40 requests of one token arrive just after its cached row expired, while the first
    read of it is held in the database. One reads (the gate sends it to the thread pool), the 39
    others are answered from the row they had without waiting; a revocation through this process
    still takes effect at once, and a row older than twice the cache's life is read again."""
    import threading
    import time

    with db.write() as s:
        row, token = auth.create_token(s, "console", "operator")
    reads, release = [], threading.Event()

    def read_session():
        reads.append(time.monotonic())
        if len(reads) == 2:  # the second read (after the expiry) is slow
            release.wait(5)
        return db.read()

    cache = auth.TokenCache(read_session, ttl=0.2)
    assert not cache.fresh(token) and cache.authenticate(token, read=True)[2] == "operator"
    time.sleep(0.25)  # expired
    assert not cache.fresh(token)  # this one reads
    reader = threading.Thread(target=cache.authenticate, args=(token, True))
    reader.start()
    time.sleep(0.05)
    others = [cache.fresh(token) for _ in range(39)]
    answers = [cache.authenticate(token)[0] for _ in range(39)]
    assert all(others) and answers == [row.id] * 39 and len(reads) == 2, (others, len(reads))
    release.set()
    reader.join(5)
    assert len(reads) == 2 and cache.fresh(token)
    with db.write() as s:
        auth.revoke(s, row.id)
    cache.invalidate(auth.parse_token(token)[0])
    assert not cache.fresh(token)
    with pytest.raises(auth.AuthError, match="revoked"):
        cache.authenticate(token, read=True)
    # a reader that never comes back does not keep an old row alive past twice the cache's life
    time.sleep(0.25)
    assert not cache.fresh(token)  # claimed, and the claimer is never run
    time.sleep(0.2)
    assert not cache.fresh(token), "a row 0.45 s old (ttl 0.2) was still answered from the cache"
    assert all(auth.allowed(r, "read") for r in ("asset", "reviewer", "operator", "admin")) and not auth.allowed(
        "operator", "admin"
    )


# --- the job lifecycle ----------------------------------------------------------------------------


@pytest.fixture()
def job(db):
    with db.write() as s:
        sess = SubjectSession(name="s")
        s.add(sess)
        s.flush()
        scan = Scan(session_id=sess.id, layer=0, version=1, source="capture", state="processing")
        s.add(scan)
        s.flush()
        j = Job(
            kind="fuse",
            session_id=sess.id,
            scan_id=scan.id,
            layer=0,
            state="queued",
            inputs={},
            inputs_key="k" * 64,
            params={},
            max_attempts=2,
        )
        s.add(j)
        s.flush()
        return j.id, scan.id, sess.id


def test_a_job_is_claimed_once_and_its_lease_can_be_lost(db, job):
    jid, _, _ = job
    with db.write() as s:
        assert claim(s, jid, "w1", 30.0).attempts == 1
    with db.write() as s:
        assert claim(s, jid, "w2", 30.0) is None  # w1 holds it
        assert renew(s, jid, "w1", 30.0, 0.5, "half") and not renew(s, jid, "w2", 30.0)
        s.execute(sa.update(Job).where(Job.id == jid).values(lease_expires_at=utcnow() - dt.timedelta(seconds=1)))
    with db.write() as s:
        assert reap(s, 60.0) == [jid]  # w1 died: back to the queue
        j = s.get(Job, jid)
        assert j.state == "queued" and "w1 stopped renewing its lease" in j.message
    with db.write() as s:
        assert claim(s, jid, "w2", 30.0).attempts == 2
        assert not renew(s, jid, "w1", 30.0)  # w1 woke up: the job is not its any more


def test_progress_only_grows_when_the_work_is_revised():
    """pipeline.progress.Work: a total revised up or down mid-way never moves the fraction back,
    the units left share what is left of 0..1, and the last unit reaches 1."""
    from pipeline.progress import Work, part

    seen: list[float] = []
    w = Work(lambda f, m: seen.append(f), 10)
    for _ in range(4):
        w.advance(1, "a")
    assert seen[-1] == pytest.approx(0.4)
    w.revise(24)  # more to do than planned: 20 units left share the remaining 0.6
    w.advance(10, "b")
    assert seen[-1] == pytest.approx(0.4 + 0.6 * 10 / 20)
    w.revise(15)  # less: 1 unit left
    w.advance(1, "c")
    assert seen == sorted(seen) and seen[-1] == pytest.approx(1.0)
    sub: list[float] = []
    half = part(lambda f, m: sub.append(f), 0.5, 0.9)
    half(0.5, "x")
    half(2.0, "beyond")  # clamped to the part's end
    assert sub == pytest.approx([0.7, 0.9])
    with pytest.raises(ValueError):
        part(print, 0.6, 0.5)


def test_the_estimate_comes_from_the_jobs_own_pace():
    """station.service.estimate.Pace: nothing until the fraction moved 2 % over a second past the
    first report that moved it (what came before, a start-up, is not counted); then the time left
    at that pace: exact for an even job."""
    from station.service.estimate import Pace, seconds_until

    t = [0.0]
    pace = Pace(clock=lambda: t[0])
    assert pace.update(0.0) is None  # the start
    t[0] = 30.0  # a 30 s start-up before the first step: spent, not a pace
    assert pace.update(0.1) is None
    t[0] = 30.5
    assert pace.update(0.15) is None  # half a second: too soon
    t[0] = 32.0
    assert pace.update(0.3) == pytest.approx(2.0 * 0.7 / 0.2)  # 0.1 per second since 0.1
    t[0] = 38.0
    assert pace.update(0.9) == pytest.approx(1.0)
    assert pace.update(1.0) is None
    now = utcnow()
    assert seconds_until(now + dt.timedelta(seconds=5), now) == pytest.approx(5.0)
    assert seconds_until(now - dt.timedelta(seconds=5), now) == 0.0 and seconds_until(None, now) is None


def test_a_running_jobs_estimate_is_in_its_row_and_counts_down(db, job):
    """renew() records the estimate with the progress; the job's API form says the seconds left at
    the moment it is read, and nothing once the job is no longer running."""
    from station.service.jobs import job_dict, succeed

    jid, _, _ = job
    with db.write() as s:
        claim(s, jid, "w1", 30.0)
        assert renew(s, jid, "w1", 30.0, 0.4, "working", utcnow() + dt.timedelta(seconds=20))
    with db.read() as s:
        d = job_dict(s.get(Job, jid))
        assert d["progress"] == 0.4 and 19.0 < d["seconds_left"] <= 20.0 and d["expected_end_at"], d
    with db.write() as s:
        assert renew(s, jid, "w1", 30.0, 0.5, "working", None)  # a report without an estimate clears it
        assert job_dict(s.get(Job, jid))["seconds_left"] is None
        renew(s, jid, "w1", 30.0, 0.6, "working", utcnow() + dt.timedelta(seconds=5))
        art = Artifact(session_id=s.get(Job, jid).session_id, layer=0, kind="scan", version=1, content_hash="h" * 64, inputs_key="k" * 64,
                       path="scan/x", size_bytes=1, file_count=1, meta={})  # fmt: skip
        s.add(art)
        s.flush()
        succeed(s, s.get(Job, jid), art, reused=False)
        d = job_dict(s.get(Job, jid))
        assert d["state"] == "succeeded" and d["progress"] == 1.0 and d["seconds_left"] is None


def test_failures_retry_with_backoff_then_fail_the_scan(db, job):
    jid, scan_id, _ = job
    settings = load_settings(data_dir="/tmp", job_retry_delay=30.0)
    with db.write() as s:
        j = claim(s, jid, "w1", 30.0)
        assert fail_or_retry(s, j, "OSError: disk hiccup", False, settings) == 30.0
        assert s.get(Job, jid).state == "queued"
    with db.write() as s:
        assert claim(s, jid, "w1", 30.0) is None  # not due yet
        s.execute(sa.update(Job).where(Job.id == jid).values(run_after=utcnow() - dt.timedelta(seconds=1)))
    with db.write() as s:
        j = claim(s, jid, "w1", 30.0)
        assert j.attempts == 2
        assert fail_or_retry(s, j, "OSError: again", False, settings) is None  # max_attempts = 2
    with db.read() as s:
        j, scan = s.get(Job, jid), s.get(Scan, scan_id)
        assert j.state == "failed" and j.error == "OSError: again"
        assert (
            scan.state == "failed" and scan.failure_reason == "fuse failed (gave up after 2 attempts): OSError: again"
        )


def test_the_same_inputs_record_one_artifact_version(db, job, tmp_path):
    _, scan_id, sid = job
    store = ArtifactStore(tmp_path / "a")
    f = store.staging("x")
    (f / "scan.ply").write_bytes(b"ply 1")
    stored = store.ingest(f, "scan")
    with db.write() as s:
        a1, made = record_artifact(
            s,
            session_id=sid,
            scan_id=scan_id,
            layer=0,
            kind="scan",
            stored=stored,
            inputs_key="i" * 64,
            meta={},
            job_id=None,
        )
        a2, again = record_artifact(
            s,
            session_id=sid,
            scan_id=scan_id,
            layer=0,
            kind="scan",
            stored=stored,
            inputs_key="i" * 64,
            meta={},
            job_id=None,
        )
        a3, other = record_artifact(
            s,
            session_id=sid,
            scan_id=scan_id,
            layer=0,
            kind="scan",
            stored=stored,
            inputs_key="j" * 64,
            meta={},
            job_id=None,
        )
    assert made and not again and other
    assert a1.id == a2.id and (a1.version, a3.version) == (1, 2)
    with db.read() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(Artifact)) == 2


# --- planning the garment layers: review, approval, the dressed character -------------------------


def _complete_jobs(db, settings, session_id: int) -> list[str]:
    """Plan the session and "run" every job it plans (a made-up artifact per job), until none is left; the kinds run."""
    import hashlib

    from station.service.jobs import plan_session
    from station.service.stages import stage
    from station.service.storage import Stored

    ran = []
    with db.write() as s:
        pending = plan_session(s, settings, session_id)
    while pending:
        with db.write() as s:
            for jid in pending:
                j = s.get(Job, jid)
                h = hashlib.sha256(f"{j.kind}:{j.inputs_key}".encode()).hexdigest()
                art, _ = record_artifact(s, session_id=session_id, scan_id=j.scan_id, layer=j.layer, kind=stage(j.kind).produces,
                                         stored=Stored(f"x/{h}", h, 1, 1), inputs_key=j.inputs_key, meta={}, job_id=j.id)  # fmt: skip
                j.state, j.artifact_id = "succeeded", art.id
                ran.append(j.kind)
            pending = plan_session(s, settings, session_id)
    return ran


def _approve(db, settings, scan_id: int) -> None:
    from station.service.stages import PlanContext

    with db.write() as s:
        scan = s.get(Scan, scan_id)
        scan.state, scan.approved_artifact_id = "approved", PlanContext(s, scan, settings).current_garment().id


def test_garment_layers_wait_for_the_approved_layer_below_and_the_character_for_all(db, tmp_path):
    """Layer 1 is extracted and waits in review; layer 2 waits for layer 1's approval; once both
    are approved the dress job is planned once; a new scan of layer 1 sends layer 2 back (its
    approval no longer stands) and no character is made until both are approved again."""
    import hashlib

    from station.service.storage import Stored
    from station.service.stages import PlanContext

    settings = load_settings(data_dir=tmp_path)
    with db.write() as s:
        sess = SubjectSession(name="layers", garments=["tshirt", "skirt"])
        s.add(sess)
        s.flush()
        sid = sess.id
        ids = []
        for layer, garment in ((0, None), (1, "tshirt"), (2, "skirt")):
            scan = Scan(session_id=sid, layer=layer, version=1, garment=garment, source="upload", state="processing")
            s.add(scan)
            s.flush()
            h = hashlib.sha256(f"rotation {layer}".encode()).hexdigest()
            record_artifact(
                s,
                session_id=sid,
                scan_id=scan.id,
                layer=layer,
                kind="rotation",
                stored=Stored(f"r/{h}", h, 1, 1),
                inputs_key=h,
                meta={},
                job_id=None,
            )
            ids.append(scan.id)

    def states():
        with db.read() as s:
            return [s.get(Scan, i).state for i in ids]

    assert sorted(_complete_jobs(db, settings, sid)) == ["extract", "fit", "fuse", "fuse", "fuse"]
    assert states() == ["ready", "in_review", "processing"]  # layer 2 waits for layer 1's approval
    _approve(db, settings, ids[1])
    assert _complete_jobs(db, settings, sid) == ["extract"]
    assert states() == ["ready", "approved", "in_review"]
    with db.read() as s:
        j = s.scalars(sa.select(Job).where(Job.kind == "extract", Job.layer == 2)).one()
        assert j.inputs["garment_1"] == s.get(Scan, ids[1]).approved_artifact_id and j.params == {
            "paint_vertices": 8000,
            "garment": "skirt",
        }
    _approve(db, settings, ids[2])
    assert _complete_jobs(db, settings, sid) == ["dress"]
    assert _complete_jobs(db, settings, sid) == []  # made once
    with db.read() as s:
        ch = s.scalars(sa.select(Artifact).where(Artifact.kind == "character")).one()
        assert ch.layer == 2 and ch.scan_id is None

    # Layer 1 scanned again: layer 2's approval no longer stands.
    with db.write() as s:
        scan = Scan(session_id=sid, layer=1, version=2, garment="tshirt", source="upload", state="processing")
        s.add(scan)
        s.flush()
        h = hashlib.sha256(b"rotation 1 again").hexdigest()
        record_artifact(
            s,
            session_id=sid,
            scan_id=scan.id,
            layer=1,
            kind="rotation",
            stored=Stored(f"r/{h}", h, 1, 1),
            inputs_key=h,
            meta={},
            job_id=None,
        )
        again = scan.id
    assert sorted(_complete_jobs(db, settings, sid)) == ["extract", "fuse"]
    with db.read() as s:
        assert (
            s.get(Scan, again).state == "in_review"
            and s.get(Scan, ids[2]).state == "processing"
            and s.get(Scan, ids[2]).approved_artifact_id is None
        )
    _approve(db, settings, again)
    assert _complete_jobs(db, settings, sid) == ["extract"]
    _approve(db, settings, ids[2])
    assert _complete_jobs(db, settings, sid) == ["dress"]
    with db.read() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(Artifact).where(Artifact.kind == "character")) == 2
        assert PlanContext(s, s.get(Scan, ids[2]), settings).approved_garment(1).scan_id == again


# --- webhooks --------------------------------------------------------------------------------------


def test_a_delivery_removed_while_it_is_sent_is_skipped(db, tmp_path):
    """Deleting a subject takes its events' deliveries with it (cascade); one that goes while its
    POST is in flight must not crash the dispatcher (it did: 'NoneType' has no 'attempts'), and
    the other deliveries are still recorded."""
    import httpx

    from station.service.models import Event, Webhook, WebhookDelivery
    from station.service.webhooks import Dispatcher

    with db.write() as s:
        s.add(Webhook(url="http://127.0.0.1:9/hook", secret="k" * 32))
        s.add_all([Event(type="scan.ready", data={"n": 1}), Event(type="scan.ready", data={"n": 2})])
    d = Dispatcher(load_settings(data_dir=tmp_path, webhook_allow=["127.0.0.1"]), db)
    posted = []

    def post(request):
        posted.append(request)
        if len(posted) == 1:  # the subject is deleted while the first POST is on the wire
            with db.write() as s:
                s.execute(
                    sa.delete(WebhookDelivery).where(WebhookDelivery.id == int(request.headers["x-layerscan-delivery"]))
                )
        return httpx.Response(204)

    d._client = httpx.Client(transport=httpx.MockTransport(post))
    assert d.fan_out() == 2
    assert d.send_due() == 2
    with db.read() as s:
        left = list(s.scalars(sa.select(WebhookDelivery)))
    assert len(posted) == 2 and [(x.state, x.attempts) for x in left] == [("delivered", 1)]
