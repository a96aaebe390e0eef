"""The job queue: Huey carries "run job N" messages from the daemon (and workers) to the workers.

``queue_url`` picks the storage: ``sqlite:///PATH`` (Huey's SQLite storage, the embedded default,
one file beside the metadata) or ``redis://HOST:PORT/DB`` (workers on many hosts).  The message
holds only the job id: everything else -- what to run, whether it already ran, retries, leases --
is in the database (:mod:`station.service.jobs`), so a lost, duplicated or replayed message is
harmless.  Retries are sent as scheduled messages (Huey's ``delay``); the consumer's scheduler
releases them when due.

The task itself runs in a worker process that has called :func:`bind_worker` with its
:class:`station.service.jobs.JobContext`.
"""

from __future__ import annotations

import logging
from pathlib import Path

from huey import Huey, RedisHuey, SqliteHuey

from station.service.settings import ServiceSettings

TASK_NAME = "layerscan.run_job"
log = logging.getLogger("layerscan.queue")
_worker_ctx = None


def bind_worker(ctx) -> None:
    """Make this process a worker: the queue's task runs jobs with ``ctx``."""
    global _worker_ctx
    _worker_ctx = ctx


def _run_job(job_id: int) -> str:
    from station.service.jobs import execute

    if _worker_ctx is None:
        raise RuntimeError("this process is not a worker (station.service.queue.bind_worker was not called)")
    outcome = execute(_worker_ctx, int(job_id))
    log.info("job %s: %s", job_id, outcome)
    return outcome


class JobQueue:
    """The Huey instance for the settings, with the one task registered."""

    def __init__(self, settings: ServiceSettings):
        url = settings.resolved_queue_url
        self.url = url
        if url.startswith("sqlite:///"):
            path = Path(url[len("sqlite:///") :])
            path.parent.mkdir(parents=True, exist_ok=True)
            self.huey: Huey = SqliteHuey(settings.queue_name, filename=str(path), results=False, timeout=30)
        else:
            self.huey = RedisHuey(settings.queue_name, url=url, results=False)
        self.task = self.huey.task(name=TASK_NAME)(_run_job)

    def enqueue(self, job_id: int, delay: float = 0.0) -> None:
        """Send "run job N" (after ``delay`` seconds)."""
        if delay > 0:
            self.task.schedule(args=(job_id,), delay=delay)
        else:
            self.task(job_id)

    def pending(self) -> int:
        return self.huey.pending_count()

    def scheduled(self) -> int:
        return self.huey.scheduled_count()

    def ping(self) -> None:
        """Raise if the queue's storage cannot be reached."""
        self.huey.pending_count()

    def consumer(self, threads: int):
        return self.huey.create_consumer(
            workers=threads,
            worker_type="thread",
            periodic=False,
            initial_delay=0.1,
            backoff=1.15,
            max_delay=1.0,
            check_worker_health=True,
        )

    def flush(self) -> None:
        """Drop every message (tests, and a reset of a station)."""
        self.huey.flush()
