"""``station serve``: the booth's daemon.

One daemon per data directory (it holds ``DATA_DIR/station.lock``; a second one is refused with
the first one's pid).  At start it

1. migrates the database (:func:`station.service.db.migrate`),
2. recovers from a crash: captures the previous daemon left running fail with the reason, and
   their partial files go (:func:`station.service.booth.recover`),
3. ensures the bootstrap admin token, if one is configured,
4. starts the embedded worker (a child process, ``python -m station.service.worker``, restarted
   if it dies) unless ``embedded_worker`` is off, the webhook dispatcher, and its own heartbeat,
5. prepares the devices (builds the virtual subject when needed),
6. serves the API with uvicorn until SIGINT/SIGTERM, then stops the capture, the worker (running
   jobs go back to the queue) and the dispatcher.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import sqlalchemy as sa

from station.service.audit import AuditLog
from station.service.auth import TokenCache, ensure_token
from station.service.booth import Booth, recover
from station.service.db import Database, migrate, utcnow
from station.service.models import WorkerRecord
from station.service.queue import JobQueue
from station.service.settings import ServiceSettings
from station.service.storage import ArtifactStore, keep_private
from station.service.webhooks import Dispatcher

log = logging.getLogger("layerscan.daemon")


class AlreadyRunning(RuntimeError):
    pass


class DataDirLock:
    """An exclusive lock on ``DATA_DIR/station.lock`` for the daemon's lifetime (released by the OS
    if the process dies)."""

    def __init__(self, data_dir: Path):
        self.path = data_dir / "station.lock"
        self._fh = None

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.path, "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "?"
            fh.close()
            raise AlreadyRunning(
                f"another station daemon (pid {holder}) is running on {self.path.parent}; stop it first or use another data_dir"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        self._fh = fh

    def release(self) -> None:
        if self._fh is not None:
            fcntl.flock(self._fh, fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None


def settings_env(settings: ServiceSettings) -> dict[str, str]:
    """Environment variables that reproduce ``settings`` in a child process."""
    env = {}
    for name, value in settings.model_dump(mode="json").items():
        if value is None:
            continue
        env[f"LAYERSCAN_{name.upper()}"] = json.dumps(value) if isinstance(value, (list, dict)) else str(value)
    return env


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the daemon dies, however it dies (Linux prctl)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class WorkerSupervisor:
    """Runs the embedded worker as a child process and restarts it when it dies."""

    def __init__(self, settings: ServiceSettings, db: Database | None = None, enqueue=None):
        self.s = settings
        self.db = db
        self.enqueue = enqueue
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self._spawned_at = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._spawn()
        self._thread = threading.Thread(target=self._watch, name="worker-supervisor", daemon=True)
        self._thread.start()

    def _spawn(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("LAYERSCAN_")}
        env.update(settings_env(self.s))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "station.service.worker"], env=env, preexec_fn=_die_with_parent
        )
        self._spawned_at = time.monotonic()
        log.info("embedded worker started (pid %s)", self.proc.pid)

    def _watch(self) -> None:
        backoff = 1.0
        while not self._stop.is_set():
            p = self.proc
            if p is not None and p.poll() is not None:
                if self._stop.is_set():
                    return
                lived = time.monotonic() - self._spawned_at
                self._buried(p.pid)
                if lived > 60:
                    backoff = 1.0  # it ran a good while: restart at once; repeated quick deaths back off
                log.warning(
                    "embedded worker (pid %s) exited with %s after %.0f s; restarting in %.0f s",
                    p.pid,
                    p.returncode,
                    lived,
                    backoff,
                )
                if self._stop.wait(backoff):
                    return
                self._spawn()
                self.restarts += 1
                backoff = min(backoff * 2, 30.0)
            self._stop.wait(0.5)

    def _buried(self, pid: int) -> None:
        """The embedded worker ``pid`` died: its record says so at once (not ``running`` until its
        heartbeat is missed) and its running jobs go back to the queue now, not when their leases
        run out."""
        if self.db is None:
            return
        from station.service.worker import release_jobs

        try:
            with self.db.read() as s:
                owners = list(s.scalars(sa.select(WorkerRecord.id).where(WorkerRecord.kind == "worker", WorkerRecord.pid == pid,
                                                                        WorkerRecord.host == socket.gethostname(), WorkerRecord.state == "running")))  # fmt: skip
            for owner in owners:
                ids = release_jobs(self.db, owner, state="lost", why=f"worker {owner} died")
                for j in ids:
                    if self.enqueue is not None:
                        self.enqueue(j)
                if ids:
                    log.warning("jobs %s of the dead worker %s requeued", ids, owner)
        except Exception:
            log.exception("recording the death of worker pid %s", pid)

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        p = self.proc
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if self._thread is not None:
            self._thread.join(timeout=5)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None and self.proc.poll() is None else None


class Station:
    """Everything the daemon runs, for the API's dependencies and for tests in-process."""

    def __init__(self, settings: ServiceSettings):
        self.settings = settings
        self.id = f"daemon:{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.db = Database(settings.resolved_database_url)
        self.store = ArtifactStore(settings.artifacts_dir)
        self.queue = JobQueue(settings)
        self.booth = Booth(settings, self.db, self.store, self.queue.enqueue, self.id)
        self.lock = DataDirLock(settings.data_dir)
        self.supervisor = WorkerSupervisor(settings, self.db, self.queue.enqueue) if settings.embedded_worker else None
        self.dispatcher = Dispatcher(settings, self.db)
        self.tokens = TokenCache(self.db.read)
        self.audit = AuditLog(self.db, window=settings.audit_window_seconds)
        self.upload_slots = threading.BoundedSemaphore(settings.max_concurrent_uploads)
        self.started_at = utcnow()
        self._stop = threading.Event()
        self._heartbeat: threading.Thread | None = None
        self.recovered: list[int] = []

    def start(self) -> None:
        if self.settings.devices:
            self.lock.acquire()
        before, after = migrate(self.db)
        if before != after:
            log.info("database migrated from %s to %s", before or "empty", after)
        if self.settings.devices:
            self.recovered = recover(self.db, self.store, self.id)
            if self.recovered:
                log.warning("scans interrupted by the previous daemon marked failed: %s", self.recovered)
        if self.settings.bootstrap_admin_token:
            with self.db.write() as s:
                ensure_token(s, "bootstrap admin", "admin", self.settings.bootstrap_admin_token)
        with self.db.write() as s:
            s.add(WorkerRecord(id=self.id, kind="daemon", host=socket.gethostname(), pid=os.getpid()))
        self.audit.start()
        self._heartbeat = threading.Thread(target=self._beat, name="daemon-heartbeat", daemon=True)
        self._heartbeat.start()
        if self.supervisor is not None:
            self.supervisor.start()
        self.dispatcher.start()
        self.booth.prepare()

    def _beat(self) -> None:
        while not self._stop.wait(2.0):
            try:
                with self.db.write() as s:
                    s.execute(sa.update(WorkerRecord).where(WorkerRecord.id == self.id).values(last_seen_at=utcnow()))
            except Exception:
                log.exception("daemon heartbeat")

    def stop(self) -> None:
        self._stop.set()
        self.booth.close()
        if self.supervisor is not None:
            self.supervisor.stop()
        self.dispatcher.stop()
        self.audit.stop()
        try:
            with self.db.write() as s:
                s.execute(
                    sa.update(WorkerRecord)
                    .where(WorkerRecord.id == self.id)
                    .values(state="stopped", last_seen_at=utcnow())
                )
        except Exception:
            log.exception("recording the daemon's stop")
        self.db.dispose()
        self.lock.release()


def serve(settings: ServiceSettings) -> None:
    """Run the daemon in the foreground until SIGINT/SIGTERM."""
    import uvicorn

    from station.service.api import create_app
    from station.service.worker import configure_logging

    configure_logging(settings.log_level, "station")
    keep_private()  # what the daemon and its children write is the station user's alone
    station = Station(settings)
    station.start()
    app = create_app(station)
    # What is loaded now (the app, the libraries) lives as long as the process: keep it out of the
    # garbage collector's full passes, which otherwise walk it all (tens of milliseconds, a
    # request's worth of latency many times over) every few thousand allocations under load.
    import gc

    gc.collect()
    gc.freeze()
    # X-Forwarded-For is believed only from the proxies named in forwarded_allow_ips (uvicorn's
    # default trusts loopback: any local process could then write the audit log's client address).
    proxies = ",".join(settings.forwarded_allow_ips)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level, access_log=settings.log_level == "debug",
                            lifespan="on", timeout_graceful_shutdown=3, proxy_headers=bool(proxies), forwarded_allow_ips=proxies or None,
                            server_header=False, backlog=2048)  # fmt: skip
    server = uvicorn.Server(config)

    def _terminate(signum, frame):
        raise SystemExit(0)  # a requested stop

    # uvicorn re-raises the signal that stopped it once it has shut down; with Python's default
    # SIGTERM action that would end the process before the station stops its worker.
    signal.signal(signal.SIGTERM, _terminate)
    try:
        server.run()
    finally:
        station.stop()
        log.info("station stopped")
