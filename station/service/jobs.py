"""The job lifecycle, kept in the database so that it survives any crash.

Huey only carries "run job N" messages (:mod:`station.service.queue`); what a job is, whether it
runs, and what it made are rows here:

- **planning** (:func:`plan_session`): for every current scan of a session and every stage that
  applies to its layer, compute the inputs key; if no artifact carries that key and no job with it
  is queued or running, create a ``queued`` job.  The caller enqueues the returned job ids *after*
  its transaction committed.
- **claiming** (:func:`claim`): one conditional ``UPDATE`` moves a job from ``queued`` (whose
  ``run_after`` has come) or from ``running`` with an expired lease to ``running`` under this
  worker's name, counting the attempt.  Two workers given the same message: one wins, the other
  does nothing.  A duplicate message for a finished job does nothing.
- **the lease**: while a job runs its worker renews ``lease_expires_at`` every third of
  ``job_lease_seconds``.  A worker that is killed stops renewing; :func:`reap` (run by every
  worker every few seconds) puts such jobs back to ``queued`` (or fails them when their attempts
  are used up) and re-sends their message; it also re-sends queued jobs whose message may have
  been lost (enqueued long ago and never claimed).
- **results** (:func:`record_artifact`): an artifact is stored under its content hash and its row
  is unique per (session, layer, kind, inputs key): re-running a job with the same inputs finds
  the artifact and reuses it (the job is marked ``reused``), a race between two runs inserts one.
- **failure**: :class:`station.service.stages.StageInputError` fails the job at once; any other
  error retries after ``job_retry_delay * 2**(attempt-1)`` seconds until ``job_max_attempts``.
  A job failed for good fails its scan, with the reason (not a correction's or the character's:
  the layer stays as it was).
- **review** (garment layers): a scan whose stages are done is ``in_review`` until a reviewer
  approves one garment version; an approved scan whose inputs change (the layer below was
  scanned or approved again) goes back to ``processing``.  Once every planned layer is approved,
  :func:`plan_session` plans the ``dress`` job (the dressed character; ``character.ready`` fires
  when it is made).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
import shutil
import threading
import time
import traceback
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from station.service import events
from station.service.db import Database, utcnow
from station.service.estimate import Pace, end_at, seconds_until
from station.service.models import JOB_FINAL, SCAN_LIVE, SCAN_STEPS, Artifact, Job, Scan, SubjectSession
from station.service.settings import ServiceSettings
from station.service.stages import (
    DRESS,
    STAGES,
    PlanContext,
    StageAborted,
    StageInputError,
    StageRun,
    inputs_key,
    stage,
)
from station.service.storage import ArtifactStore, Stored

log = logging.getLogger("layerscan.jobs")
ACTIVE = ("queued", "running")


# --- serialisation for the API and events -------------------------------------------------------


def job_dict(j: Job) -> dict[str, Any]:
    """A job as the API and the events give it; ``seconds_left`` (while it runs, once its pace is
    known: :mod:`station.service.estimate`) counts from the moment it is read."""
    end = j.expected_end_at if j.state == "running" else None
    left = seconds_until(end, utcnow())
    return {
        "id": j.id, "kind": j.kind, "session_id": j.session_id, "scan_id": j.scan_id, "layer": j.layer, "state": j.state,
        "progress": round(j.progress, 4), "seconds_left": None if left is None else round(left, 1), "expected_end_at": _iso(end),
        "message": j.message, "error": j.error, "attempts": j.attempts,
        "max_attempts": j.max_attempts, "inputs": j.inputs, "inputs_key": j.inputs_key, "params": j.params,
        "artifact_id": j.artifact_id, "reused": j.reused, "worker": j.lease_owner,
        "created_at": _iso(j.created_at), "started_at": _iso(j.started_at), "finished_at": _iso(j.finished_at),
        "run_after": _iso(j.run_after),
    }  # fmt: skip


def artifact_dict(a: Artifact) -> dict[str, Any]:
    return {
        "id": a.id, "session_id": a.session_id, "scan_id": a.scan_id, "layer": a.layer, "kind": a.kind, "version": a.version,
        "content_hash": a.content_hash, "inputs_key": a.inputs_key, "size_bytes": a.size_bytes, "file_count": a.file_count,
        "meta": a.meta, "job_id": a.job_id, "created_at": _iso(a.created_at),
    }  # fmt: skip


def artifact_ref(a: Artifact) -> dict[str, Any]:
    """What a stage records of an input artifact (in its outputs' metadata): id, kind, layer,
    version, content hash."""
    return {"id": a.id, "kind": a.kind, "layer": a.layer, "version": a.version, "content_hash": a.content_hash}


def scan_dict(s: Scan) -> dict[str, Any]:
    return {
        "id": s.id, "session_id": s.session_id, "layer": s.layer, "version": s.version, "garment": s.garment, "source": s.source,
        "state": s.state, "step": s.step, "failure_reason": s.failure_reason, "capture": s.capture,
        "approved_artifact_id": s.approved_artifact_id, "approved_by": s.approved_by, "approved_at": _iso(s.approved_at),
        "created_at": _iso(s.created_at), "updated_at": _iso(s.updated_at),
    }  # fmt: skip


def _iso(t: dt.datetime | None) -> str | None:
    return None if t is None else t.isoformat()


# --- artifacts ------------------------------------------------------------------------------------


def record_artifact(db: Session, *, session_id: int, scan_id: int | None, layer: int, kind: str, stored: Stored,
                    inputs_key: str, meta: dict, job_id: int | None) -> tuple[Artifact, bool]:  # fmt: skip
    """The artifact row for a stored folder: (row, created).  An existing row with the same inputs
    key is returned as it is (created False): same inputs, same version."""
    q = sa.select(Artifact).where(
        Artifact.session_id == session_id,
        Artifact.layer == layer,
        Artifact.kind == kind,
        Artifact.inputs_key == inputs_key,
    )
    existing = db.scalar(q)
    if existing is not None:
        return existing, False
    for _ in range(5):
        version = (
            db.scalar(
                sa.select(sa.func.max(Artifact.version)).where(
                    Artifact.session_id == session_id, Artifact.layer == layer, Artifact.kind == kind
                )
            )
            or 0
        ) + 1
        try:
            with db.begin_nested():
                a = Artifact(session_id=session_id, scan_id=scan_id, layer=layer, kind=kind, version=version, content_hash=stored.content_hash,
                             inputs_key=inputs_key, path=stored.path, size_bytes=stored.size_bytes, file_count=stored.file_count, meta=meta, job_id=job_id)  # fmt: skip
                db.add(a)
                db.flush()
        except sa.exc.IntegrityError:
            existing = db.scalar(q)
            if existing is not None:
                return existing, False
            continue  # another version number was taken meanwhile
        events.publish(db, "artifact.created", artifact_dict(a), session_id)
        step = SCAN_STEPS.get(kind)
        scan = db.get(Scan, scan_id) if step and scan_id is not None else None
        if scan is not None and scan.step != step:
            scan.step = step
            events.publish(db, f"scan.{step}", scan_dict(scan), session_id)
        return a, True
    raise RuntimeError("could not allocate an artifact version (too much contention)")


# --- planning -------------------------------------------------------------------------------------


def plan_session(
    db: Session, settings: ServiceSettings, session_id: int, force_scan_id: int | None = None
) -> list[int]:
    """Create the jobs that can run now for a session; returns their ids (enqueue after commit).

    ``force_scan_id``: also create jobs for that scan's stages whose artifact already exists (a
    re-run: each such job finds its artifact and completes as ``reused``).
    Scans whose stages have all produced their artifacts become ``ready`` (layer 0) or
    ``in_review`` (a garment layer; see :func:`_settle`); then the ``dress`` job, when due.
    """
    new: list[int] = []
    scans = db.scalars(
        sa.select(Scan)
        .where(Scan.session_id == session_id, Scan.state.in_(SCAN_LIVE))
        .order_by(Scan.layer, Scan.version)
    ).all()
    for scan in scans:
        ctx = PlanContext(db, scan, settings)
        complete = True
        missing = False  # a stage has no artifact for its current inputs (not merely re-run)
        for st in STAGES:
            if not st.applies(scan.layer):
                continue
            inputs = st.inputs(ctx)
            if inputs is None:
                complete, missing = False, True
                continue
            params = st.params_for(settings, scan)
            key = inputs_key(st, inputs, params)
            done = db.scalar(
                sa.select(Artifact.id).where(
                    Artifact.session_id == session_id,
                    Artifact.layer == scan.layer,
                    Artifact.kind == st.produces,
                    Artifact.inputs_key == key,
                )
            )
            if done is not None and force_scan_id != scan.id:
                continue
            complete = complete and done is not None
            missing = missing or done is None
            active = db.scalar(
                sa.select(Job.id).where(
                    Job.kind == st.name, Job.scan_id == scan.id, Job.inputs_key == key, Job.state.in_(ACTIVE)
                )
            )
            if active is not None:
                complete = False
                continue
            job = Job(kind=st.name, session_id=session_id, scan_id=scan.id, layer=scan.layer, state="queued", inputs={k: a.id for k, a in inputs.items()},
                      inputs_key=key, params=params, max_attempts=settings.job_max_attempts, message="waiting for a worker", enqueued_at=utcnow())  # fmt: skip
            db.add(job)
            db.flush()
            events.publish(db, "job.queued", job_dict(job), session_id)
            new.append(job.id)
            complete = False
        _settle(db, scan, complete, missing)
    new += _plan_dress(db, settings, session_id)
    return new


def _settle(db: Session, scan: Scan, complete: bool, missing: bool) -> None:
    """A scan's state after planning: ``ready`` (layer 0) or ``in_review`` (a garment layer) when
    its stages are done, ``processing`` while they run; an approval stands until the garment's
    inputs change."""
    done_state = "ready" if scan.layer == 0 else "in_review"
    if scan.state == "approved":
        if not missing:
            return
        reason = reopen_reason(db, scan)
        scan.approved_artifact_id, scan.approved_by, scan.approved_at = None, None, None
        scan.state = "processing"
        events.publish(db, "scan.processing", {**scan_dict(scan), "reason": reason}, scan.session_id)
        return
    if complete and scan.state != done_state:
        scan.state = done_state
        events.publish(db, f"scan.{done_state}", scan_dict(scan), scan.session_id)
    elif not complete and scan.state in ("ready", "in_review"):
        scan.state = "processing"
        events.publish(db, "scan.processing", scan_dict(scan), scan.session_id)


def reopen_reason(db: Session, scan: Scan) -> str:
    """Why an approved garment layer goes back to processing (its garment is extracted again, then
    reviewed again): the layers below it scanned or approved again since it was approved."""
    since = scan.approved_at or scan.updated_at
    changes = []
    for k in range(scan.layer):
        below = db.scalar(
            sa.select(Scan)
            .where(Scan.session_id == scan.session_id, Scan.layer == k, Scan.state.in_(SCAN_LIVE))
            .order_by(Scan.version.desc())
            .limit(1)
        )
        if below is None:
            continue
        name = "layer 0 (naked)" if k == 0 else f"layer {k}"
        if since is None or (below.created_at is not None and below.created_at > since):
            changes.append(f"{name} below it was scanned again (v{below.version})")
        elif below.approved_at is not None and below.approved_at > since:
            changes.append(f"{name} below it was approved again")
    what = "; ".join(changes) or "the garment's inputs changed (a layer below was scanned or approved again)"
    return f"layer {scan.layer} was approved, and {what}: its garment is extracted again over the new layers, then it needs a review again"


def character_status(db: Session, settings: ServiceSettings, session_id: int) -> dict[str, Any]:
    """Whether the session's newest dressed character is made of its current layers.

    Returns {"state", "artifact", "reason", "job"}: ``state`` is ``none`` (never made), ``current``
    (made from the approved layers as they are), ``stale`` (a layer was scanned or approved again
    since: ``reason`` says which and what to do), or ``building`` (stale, its successor's ``dress``
    job queued or running; ``reason`` says why too); ``artifact`` the newest character (stale or not), ``job`` the dress
    job of the current layers if there is one.  A character not made by a ``dress`` job (``station
    character``, an import) has no recorded inputs and counts as current.
    """
    art = db.scalar(
        sa.select(Artifact)
        .where(Artifact.session_id == session_id, Artifact.kind == DRESS.produces)
        .order_by(Artifact.id.desc())
        .limit(1)
    )
    inputs, n = dress_inputs(db, settings, session_id)
    key = None if inputs is None else inputs_key(DRESS, inputs, DRESS.params(settings))
    job = (
        None
        if key is None
        else db.scalar(
            sa.select(Job)
            .where(Job.kind == DRESS.name, Job.session_id == session_id, Job.inputs_key == key)
            .order_by(Job.id.desc())
            .limit(1)
        )
    )
    out = {
        "state": "none",
        "artifact": None if art is None else artifact_dict(art),
        "reason": None,
        "job": None if job is None else job_dict(job),
    }
    if art is None:
        return out
    made_by = db.get(Job, art.job_id) if art.job_id is not None else None
    if made_by is None or made_by.kind != DRESS.name or art.inputs_key == key:
        return {**out, "state": "current"}
    used = made_by.inputs or {}
    changed, todo = [], []
    scan0 = db.scalar(
        sa.select(Scan)
        .where(Scan.session_id == session_id, Scan.layer == 0, Scan.state.in_(SCAN_LIVE))
        .order_by(Scan.version.desc())
        .limit(1)
    )
    if scan0 is not None:
        body = PlanContext(db, scan0, settings).artifact("body")
        if body is None or body.id != used.get("body"):
            changed.append(f"layer 0 was scanned again (v{scan0.version})")
        ctx = PlanContext(db, scan0, settings)
        for k in range(1, n + 1):
            g = ctx.approved_garment(k)
            if g is None:
                cur = ctx.current_scan(k)
                todo.append(k)
                if used.get(f"garment_{k}") is not None:
                    changed.append(
                        f"layer {k} is {cur.state.replace('_', ' ') if cur else 'not scanned'}, no longer approved"
                    )
            elif g.id != used.get(f"garment_{k}"):
                changed.append(f"layer {k} was approved again (garment v{g.version})")
    what = "; ".join(changed) or "the station's character parameters changed"
    if todo:
        next_step = f"approve layer{'s' if len(todo) > 1 else ''} {', '.join(map(str, todo))} and it is made again"
    elif job is not None and job.state in ACTIVE:
        return {**out, "state": "building", "reason": f"{what}; the new one is being made (job {job.id})"}
    elif job is not None and job.state == "failed":
        next_step = f"making the new one failed (job {job.id}: {job.error}): retry that job"
    else:
        next_step = "it is made again once the session is planned (reprocess a layer)"
    return {**out, "state": "stale", "reason": f"{what}; {next_step}"}


def planned_layers(db: Session, session_id: int) -> int:
    """The top layer of a session: its planned garments, or a higher layer scanned beyond the plan."""
    sess = db.get(SubjectSession, session_id)
    top = db.scalar(sa.select(sa.func.max(Scan.layer)).where(Scan.session_id == session_id, Scan.state.in_(SCAN_LIVE)))
    return max(len(sess.garments) if sess is not None else 0, top or 0)


def dress_inputs(db: Session, settings: ServiceSettings, session_id: int) -> tuple[dict[str, Artifact] | None, int]:
    """(the dress stage's inputs, or None while a layer is not approved; the top layer)."""
    n = planned_layers(db, session_id)
    scan0 = db.scalar(
        sa.select(Scan)
        .where(Scan.session_id == session_id, Scan.layer == 0, Scan.state.in_(SCAN_LIVE))
        .order_by(Scan.version.desc())
        .limit(1)
    )
    if n < 1 or scan0 is None:
        return None, n
    ctx = PlanContext(db, scan0, settings)
    return ctx.need(body=ctx.artifact("body"), **{f"garment_{k}": ctx.approved_garment(k) for k in range(1, n + 1)}), n


def _plan_dress(db: Session, settings: ServiceSettings, session_id: int) -> list[int]:
    """The ``dress`` job once every planned layer is approved (none if its character exists, or
    its job is queued, running, or failed for good on these inputs: retry that one)."""
    inputs, n = dress_inputs(db, settings, session_id)
    if inputs is None:
        return []
    params = DRESS.params(settings)
    key = inputs_key(DRESS, inputs, params)
    if (
        db.scalar(
            sa.select(Artifact.id).where(
                Artifact.session_id == session_id,
                Artifact.layer == n,
                Artifact.kind == DRESS.produces,
                Artifact.inputs_key == key,
            )
        )
        is not None
    ):
        return []
    if (
        db.scalar(
            sa.select(Job.id).where(
                Job.kind == DRESS.name,
                Job.session_id == session_id,
                Job.inputs_key == key,
                Job.state.in_((*ACTIVE, "failed")),
            )
        )
        is not None
    ):
        return []
    job = Job(kind=DRESS.name, session_id=session_id, scan_id=None, layer=n, state="queued", inputs={k: a.id for k, a in inputs.items()},
              inputs_key=key, params=params, max_attempts=settings.job_max_attempts, message="waiting for a worker", enqueued_at=utcnow())  # fmt: skip
    db.add(job)
    db.flush()
    events.publish(db, "job.queued", job_dict(job), session_id)
    return [job.id]


# --- claiming, the lease, finishing ------------------------------------------------------------


def claim(db: Session, job_id: int, owner: str, lease_seconds: float) -> Job | None:
    """Take the job for ``owner`` if it may run now; None if another has it, it is finished, or its
    retry is not due yet."""
    now = utcnow()
    res = db.execute(
        sa.update(Job)
        .where(Job.id == job_id, Job.kind != "capture",
               sa.or_(sa.and_(Job.state == "queued", sa.or_(Job.run_after.is_(None), Job.run_after <= now)),
                      sa.and_(Job.state == "running", Job.lease_expires_at < now)))
        .values(state="running", attempts=Job.attempts + 1, lease_owner=owner, lease_expires_at=now + dt.timedelta(seconds=lease_seconds),
                started_at=sa.func.coalesce(Job.started_at, now), message="running", error=None, progress=0.0, expected_end_at=None)
        .execution_options(synchronize_session=False)
    )  # fmt: skip
    if res.rowcount != 1:
        return None
    job = db.get(Job, job_id, populate_existing=True)
    events.publish(db, "job.running", job_dict(job), job.session_id)
    return job


def renew(
    db: Session,
    job_id: int,
    owner: str,
    lease_seconds: float,
    progress: float | None = None,
    message: str | None = None,
    expected_end_at: dt.datetime | None = None,
) -> bool:
    """Extend the lease (and record progress with its estimate, ``expected_end_at`` None when not
    known yet); False if the job is no longer ours (cancelled, taken over)."""
    values: dict[str, Any] = {"lease_expires_at": utcnow() + dt.timedelta(seconds=lease_seconds)}
    if progress is not None:
        values["progress"] = progress
        values["expected_end_at"] = expected_end_at
    if message is not None:
        values["message"] = message
    res = db.execute(
        sa.update(Job)
        .where(Job.id == job_id, Job.lease_owner == owner, Job.state == "running")
        .values(**values)
        .execution_options(synchronize_session=False)
    )
    return res.rowcount == 1


def succeed(db: Session, job: Job, artifact: Artifact, reused: bool) -> None:
    job.state, job.progress, job.finished_at, job.expected_end_at = "succeeded", 1.0, utcnow(), None
    job.artifact_id, job.reused, job.lease_owner, job.lease_expires_at = artifact.id, reused, None, None
    job.message = f"{'reused' if reused else 'made'} {artifact.kind} v{artifact.version}"
    events.publish(db, "job.succeeded", job_dict(job), job.session_id)


def _fail_scan_of(db: Session, job: Job, reason: str) -> None:
    try:
        fails = stage(job.kind).fails_scan
    except KeyError:
        fails = True
    if fails:
        fail_scan(db, job.scan_id, reason)


def fail_scan(db: Session, scan_id: int | None, reason: str) -> None:
    if scan_id is None:
        return
    scan = db.get(Scan, scan_id)
    if scan is not None and scan.state != "failed":
        scan.state, scan.failure_reason = "failed", reason
        events.publish(db, "scan.failed", scan_dict(scan), scan.session_id)


def fail_or_retry(db: Session, job: Job, error: str, permanent: bool, settings: ServiceSettings) -> float | None:
    """Record a failed attempt; returns the delay before the retry, or None if the job failed for good."""
    job.lease_owner, job.lease_expires_at, job.expected_end_at = None, None, None
    if permanent or job.attempts >= job.max_attempts:
        job.state, job.error, job.finished_at = "failed", error, utcnow()
        why = "cannot work on these inputs" if permanent else f"gave up after {job.attempts} attempts"
        job.message = f"failed ({why})"
        events.publish(db, "job.failed", job_dict(job), job.session_id)
        _fail_scan_of(db, job, f"{job.kind} failed ({why}): {error}")
        return None
    delay = settings.job_retry_delay * 2 ** max(job.attempts - 1, 0)
    job.state, job.error = "queued", error
    job.run_after = utcnow() + dt.timedelta(seconds=delay)
    job.enqueued_at = utcnow()
    job.message = f"attempt {job.attempts} of {job.max_attempts} failed; retrying in {delay:.0f} s"
    events.publish(db, "job.retrying", job_dict(job), job.session_id)
    return delay


def cancel(db: Session, job: Job, who: str) -> None:
    if job.state in JOB_FINAL:
        raise ValueError(f"job {job.id} is {job.state} already")
    if job.kind == "capture":
        raise ValueError("a capture is stopped with POST /api/v1/devices/abort")
    job.state, job.finished_at, job.lease_owner, job.lease_expires_at = "cancelled", utcnow(), None, None
    job.expected_end_at = None
    job.message = f"cancelled by {who}"
    events.publish(db, "job.cancelled", job_dict(job), job.session_id)
    _fail_scan_of(db, job, f"{job.kind} cancelled by {who}; reprocess the scan to run it again")


HEARTBEAT_LOST = 15.0  # seconds without a heartbeat after which a process is taken for dead


def reap(db: Session, stale_enqueue_seconds: float, heartbeat_lost: float = HEARTBEAT_LOST) -> list[int]:
    """Jobs to (re)send: running jobs whose lease expired, or whose worker is known to be gone
    (recorded ``stopped`` or ``lost``, or silent for ``heartbeat_lost`` seconds: it is then
    recorded ``lost``), go back to queued or fail when out of attempts -- without waiting for a
    long lease to run out; queued jobs not claimed long after being sent are sent again."""
    from station.service.models import WorkerRecord

    now = utcnow()
    out = []
    db.execute(sa.update(WorkerRecord).where(WorkerRecord.state == "running", WorkerRecord.last_seen_at < now - dt.timedelta(seconds=heartbeat_lost))
               .values(state="lost").execution_options(synchronize_session=False))  # fmt: skip
    gone = sa.select(WorkerRecord.id).where(WorkerRecord.state.in_(("stopped", "lost")))
    for job in db.scalars(sa.select(Job).where(Job.state == "running", Job.kind != "capture", sa.or_(Job.lease_expires_at < now, Job.lease_owner.in_(gone)))
                          .with_for_update(skip_locked=True)):  # fmt: skip
        previous = job.lease_owner
        expired = job.lease_expires_at is not None and job.lease_expires_at < now
        job.lease_owner, job.lease_expires_at, job.expected_end_at = None, None, None
        reason = (f"worker {previous} stopped renewing its lease while running attempt {job.attempts}" if expired
                  else f"worker {previous} is gone (no heartbeat) while running attempt {job.attempts}")  # fmt: skip
        if job.attempts >= job.max_attempts:
            job.state, job.error, job.finished_at = "failed", reason, now
            job.message = f"failed (gave up after {job.attempts} attempts)"
            events.publish(db, "job.failed", job_dict(job), job.session_id)
            _fail_scan_of(db, job, f"{job.kind} failed (gave up after {job.attempts} attempts): {reason}")
            continue
        job.state, job.run_after, job.enqueued_at, job.message = "queued", None, now, f"requeued: {reason}"
        events.publish(db, "job.requeued", job_dict(job), job.session_id)
        out.append(job.id)
    stale = now - dt.timedelta(seconds=stale_enqueue_seconds)
    for job in db.scalars(sa.select(Job).where(Job.state == "queued", Job.kind != "capture", sa.or_(Job.enqueued_at.is_(None), Job.enqueued_at < stale),
                                               sa.or_(Job.run_after.is_(None), Job.run_after < stale))):  # fmt: skip
        job.enqueued_at = now
        out.append(job.id)
    return out


# --- running one job ------------------------------------------------------------------------------


class Lease:
    """Keeps a running job's lease while its owner works on it: a thread renews it every third of
    its length with the latest progress and message; ``lost`` is set once the job is no longer
    the owner's (cancelled, or taken over after a lapse)."""

    def __init__(
        self, db: Database, job_id: int, owner: str, seconds: float, progress: float = 0.0, message: str = "running"
    ):
        self.db, self.job_id, self.owner, self.seconds = db, job_id, owner, seconds
        self.lost = threading.Event()
        self._halt = threading.Event()
        self._lock = threading.Lock()
        self._progress, self._message = progress, message
        self._end: dt.datetime | None = None
        self._thread = threading.Thread(target=self._beat, name=f"lease-{job_id}", daemon=True)

    def update(self, progress: float, message: str, expected_end_at: dt.datetime | None = None) -> float:
        """Record the progress (clamped to [0, 1], returned), message and estimate the next renewal writes."""
        with self._lock:
            self._progress, self._message = float(min(max(progress, 0.0), 1.0)), message
            self._end = expected_end_at
            return self._progress

    def start(self) -> "Lease":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._halt.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    def _beat(self) -> None:
        while not self._halt.wait(self.seconds / 3.0):
            try:
                with self.db.write() as db:
                    with self._lock:
                        p, m, end = self._progress, self._message, self._end
                    if not renew(db, self.job_id, self.owner, self.seconds, p, m, end):
                        self.lost.set()
                        return
            except Exception:  # the database is briefly away: try again next beat
                log.exception("lease renewal of job %s failed", self.job_id)


class JobProgress:
    """A running job's ``progress(fraction, message)`` callback (what a stage's ``run`` gets):
    each report goes to the job's :class:`Lease` with the estimate of the time left
    (:class:`station.service.estimate.Pace`), and at most every ``every`` seconds to the job row
    and a ``job.progress`` event ({job_id, kind, scan_id, progress, seconds_left, message}).
    Raises :class:`StageAborted` once the job is no longer the lease's owner's."""

    def __init__(
        self, db: Database, lease: Lease, kind: str, scan_id: int | None, session_id: int | None, every: float = 0.5
    ):
        self.db, self.lease, self.every = db, lease, every
        self.kind, self.scan_id, self.session_id = kind, scan_id, session_id
        self.pace = Pace()
        self._last = 0.0

    def __call__(self, fraction: float, message: str) -> None:
        lease = self.lease
        if lease.lost.is_set():
            raise StageAborted("the job was cancelled or taken over by another worker")
        left = self.pace.update(fraction)
        end = end_at(left, utcnow())
        fraction = lease.update(fraction, message, end)
        now = time.monotonic()
        if now - self._last < self.every and fraction < 1.0:
            return
        self._last = now
        with self.db.write() as db:
            if not renew(db, lease.job_id, lease.owner, lease.seconds, fraction, message, end):
                lease.lost.set()
                raise StageAborted("the job was cancelled or taken over by another worker")
            data = {"job_id": lease.job_id, "kind": self.kind, "scan_id": self.scan_id, "progress": round(fraction, 4),
                    "seconds_left": None if left is None else round(left, 1), "message": message}  # fmt: skip
            events.publish(db, "job.progress", data, self.session_id)


def discard_stored(db: Session, store: ArtifactStore, stored: Stored) -> None:
    """Remove a stored folder that no artifact row refers to (a result whose job was cancelled
    or taken over while it was finished)."""
    if db.scalar(sa.select(Artifact.id).where(Artifact.path == stored.path).limit(1)) is None:
        shutil.rmtree(store.folder(stored.path), ignore_errors=True)


@dataclasses.dataclass
class JobContext:
    """What a worker needs to run jobs."""

    settings: ServiceSettings
    db: Database
    store: ArtifactStore
    owner: str
    enqueue: Any  # callable(job_id, delay=0.0)
    current: set = dataclasses.field(default_factory=set)


def execute(ctx: JobContext, job_id: int) -> str:
    """Claim and run one job to its end; returns what happened (for logs)."""
    s = ctx.settings
    with ctx.db.write() as db:
        kind = db.scalar(sa.select(Job.kind).where(Job.id == job_id))
        try:
            st = stage(kind) if kind is not None else None
        except KeyError:
            # A newer station planned a stage this worker does not have: leave the job queued for a
            # worker that does (the reaper re-sends it).
            log.warning("job %s is a %r job, which this worker does not know; upgrade the worker", job_id, kind)
            return "unknown stage"
        job = claim(db, job_id, ctx.owner, s.job_lease_seconds)
        if job is None:
            return "not claimed"
        inputs = {name: db.get(Artifact, aid) for name, aid in job.inputs.items()}
        session_id, scan_id, layer, key, params = (
            job.session_id,
            job.scan_id,
            job.layer,
            job.inputs_key,
            dict(job.params),
        )
        existing = db.scalar(
            sa.select(Artifact).where(
                Artifact.session_id == session_id,
                Artifact.layer == layer,
                Artifact.kind == st.produces,
                Artifact.inputs_key == key,
            )
        )
        if existing is not None:
            succeed(db, job, existing, reused=True)
            follow = plan_session(db, s, session_id)
            existing_reused = True
        else:
            existing_reused = False
    if existing_reused:
        for j in follow:
            ctx.enqueue(j)
        return "reused"
    if any(a is None for a in inputs.values()):
        with ctx.db.write() as db:
            job = db.get(Job, job_id)
            fail_or_retry(db, job, "an input artifact no longer exists", True, s)
        return "failed"

    ctx.current.add(job_id)
    ctx.store.clean_staging(prefix=f"job{job_id}-")
    out = ctx.store.staging(f"job{job_id}-a")
    lease = Lease(ctx.db, job_id, ctx.owner, s.job_lease_seconds)
    progress = JobProgress(ctx.db, lease, st.name, scan_id, session_id)
    lease.start()
    try:
        run = StageRun(
            inputs={n: ctx.store.folder(a.path) for n, a in inputs.items()},
            artifacts={n: artifact_ref(a) for n, a in inputs.items()},
            params=params, out=out, session_id=session_id, layer=layer, progress=progress,
        )  # fmt: skip
        summary = st.run(run)
        if lease.lost.is_set():
            raise StageAborted("the job was cancelled or taken over by another worker")
        stored = ctx.store.ingest(out, st.produces)
    except StageAborted as e:
        shutil.rmtree(out, ignore_errors=True)
        log.info("job %s aborted: %s", job_id, e)
        return "aborted"
    except Exception as e:
        shutil.rmtree(out, ignore_errors=True)
        permanent = isinstance(e, StageInputError)
        err = str(e) if permanent else f"{type(e).__name__}: {e}"
        log.warning(
            "job %s (%s) attempt failed: %s%s", job_id, st.name, err, "" if permanent else "\n" + traceback.format_exc()
        )
        with ctx.db.write() as db:
            job = db.get(Job, job_id)
            if job is None or job.state != "running" or job.lease_owner != ctx.owner:
                return "aborted"
            delay = fail_or_retry(db, job, err, permanent, s)
        if delay is not None:
            ctx.enqueue(job_id, delay=delay)
            return "retrying"
        return "failed"
    finally:
        lease.stop()
        ctx.current.discard(job_id)

    with ctx.db.write() as db:
        job = db.get(Job, job_id)
        if job is None or job.state == "cancelled":  # cancelled (or its session deleted) after its last progress report
            log.info("job %s was cancelled while finishing; its result is not kept", job_id)
            discard_stored(db, ctx.store, stored)
            return "aborted"
        art, created = record_artifact(db, session_id=session_id, scan_id=scan_id, layer=layer, kind=st.produces, stored=stored,
                                       inputs_key=key, meta=summary, job_id=job_id)  # fmt: skip
        if job.state == "running" and job.lease_owner == ctx.owner:
            succeed(db, job, art, reused=not created)
        if created and st.announce:
            events.publish(db, st.announce, artifact_dict(art), session_id)
        follow = plan_session(db, s, session_id)
    for j in follow:
        ctx.enqueue(j)
    return "succeeded"
