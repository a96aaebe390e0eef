"""A worker process: runs the stages' jobs from the queue (``station worker``, or the daemon's
embedded one, started as ``python -m station.service.worker``).

At start it migrates the database if needed, registers itself in ``workers`` and takes over any
job whose worker died (:func:`station.service.jobs.reap`); then Huey's consumer runs jobs on
``worker_threads`` threads while a maintenance thread renews its heartbeat and reaps every few
seconds.  SIGINT or SIGTERM stop it: jobs still running are put back in the queue at once (no
need to wait for their lease to run out), and it exits.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import threading
import uuid

import sqlalchemy as sa

from station.service import events
from station.service.db import Database, migrate, utcnow
from station.service.jobs import JobContext, job_dict, reap
from station.service.models import Job, WorkerRecord
from station.service.queue import JobQueue, bind_worker
from station.service.settings import ServiceSettings, load_settings
from station.service.storage import ArtifactStore, keep_private

log = logging.getLogger("layerscan.worker")


def configure_logging(level: str, name: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper()),
        format=f"%(asctime)s {name}[%(process)d] %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
        force=True,
    )
    logging.getLogger("huey").setLevel(logging.WARNING if level != "debug" else logging.DEBUG)
    logging.getLogger("alembic").setLevel(logging.WARNING)
    logging.getLogger("httpx").setLevel(logging.WARNING)


def _maintenance(ctx: JobContext, queue: JobQueue, stop: threading.Event) -> None:
    s = ctx.settings
    period = max(0.5, min(2.0, s.job_lease_seconds / 3.0))
    stale = max(60.0, 4 * s.job_lease_seconds)
    while True:
        try:
            with ctx.db.write() as db:
                db.execute(
                    sa.update(WorkerRecord)
                    .where(WorkerRecord.id == ctx.owner)
                    .values(last_seen_at=utcnow(), current_job_id=min(ctx.current) if ctx.current else None)
                )
                ids = reap(db, stale)
            for j in ids:
                queue.enqueue(j)
            if ids:
                log.info("re-sent jobs %s", ids)
        except Exception:
            log.exception("worker maintenance")
        if stop.wait(period):
            return


def release_jobs(db: Database, owner: str, state: str = "stopped", why: str | None = None) -> list[int]:
    """Put a worker's running jobs back to queued (it is stopping, or it died: ``state`` "lost");
    returns their ids."""
    with db.write() as s:
        jobs = list(s.scalars(sa.select(Job).where(Job.lease_owner == owner, Job.state == "running")))
        for j in jobs:
            j.state, j.lease_owner, j.lease_expires_at, j.run_after, j.enqueued_at = (
                "queued",
                None,
                None,
                None,
                utcnow(),
            )
            j.message = f"requeued: {why or f'worker {owner} stopped'} while running attempt {j.attempts}"
            events.publish(s, "job.requeued", job_dict(j), j.session_id)
        values = {"state": state, "current_job_id": None} | ({"last_seen_at": utcnow()} if state == "stopped" else {})
        s.execute(sa.update(WorkerRecord).where(WorkerRecord.id == owner).values(**values))
    return [j.id for j in jobs]


def run_worker(settings: ServiceSettings, threads: int | None = None) -> None:
    """Run jobs until SIGINT/SIGTERM (must be called from the main thread)."""
    configure_logging(settings.log_level, "worker")
    keep_private()  # the artifacts it writes are the station user's alone
    db = Database(settings.resolved_database_url)
    migrate(db)
    store = ArtifactStore(settings.artifacts_dir)
    queue = JobQueue(settings)
    owner = f"worker:{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
    with db.write() as s:
        s.add(WorkerRecord(id=owner, kind="worker", host=socket.gethostname(), pid=os.getpid()))
    ctx = JobContext(settings=settings, db=db, store=store, owner=owner, enqueue=queue.enqueue)
    bind_worker(ctx)
    stop = threading.Event()
    maint = threading.Thread(target=_maintenance, args=(ctx, queue, stop), name="maintenance", daemon=True)
    maint.start()
    n = threads or settings.worker_threads
    log.info(
        "worker %s: %d thread(s), queue %s, database %s",
        owner,
        n,
        queue.url.split("@")[-1],
        db.engine.url.render_as_string(hide_password=True),
    )
    consumer = queue.consumer(n)
    # Huey treats SIGINT as graceful (wait for running tasks) and SIGTERM as immediate; both end here.
    try:
        consumer.run()
    finally:
        stop.set()
        maint.join(timeout=5)
        ids = release_jobs(db, owner)
        for j in ids:
            try:
                queue.enqueue(j)
            except Exception:
                log.exception("re-sending job %s", j)  # the next worker's reaper will
        log.info("worker %s stopped%s", owner, f"; requeued jobs {ids}" if ids else "")
        db.dispose()


def main() -> None:
    try:
        settings = load_settings()
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    run_worker(settings)


if __name__ == "__main__":
    main()
