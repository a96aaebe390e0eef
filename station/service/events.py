"""Events: one row per thing that happened, written in the same transaction as the change itself.

Every process (the daemon, each worker) publishes by inserting into ``events``; readers follow
the table by increasing ``id``: the API's server-sent event stream (``GET /api/v1/events``,
resumable with ``Last-Event-ID``) and the webhook dispatcher.  No broker is needed, and an event
exists exactly when its change was committed.

Types (``data`` fields in brackets):

- ``session.created`` / ``session.updated`` [session]
- ``scan.capturing`` / ``scan.processing`` / ``scan.ready`` / ``scan.in_review`` / ``scan.approved`` /
  ``scan.failed`` [scan]
- ``segmentation.submitted`` [layer, scan_id, base_version, job_id, correction_artifact_id, by]
- ``character.ready`` [artifact]: the dressed character of a session was made (every planned layer approved)
- ``animation.ready`` [artifact]: an animation of a session's dressed character was made (``animate`` job)
- ``capture.progress`` [scan_id, job_id, angle_deg, fraction, frames]
- ``job.queued`` / ``job.running`` / ``job.progress`` / ``job.retrying`` / ``job.requeued`` /
  ``job.succeeded`` / ``job.failed`` / ``job.cancelled`` [job]
- ``artifact.created`` [artifact]
- ``calibration.created`` [calibration]
- ``device.error`` [device, message]
"""

from __future__ import annotations

from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from station.service.models import Event


def publish(db: Session, type: str, data: dict[str, Any], session_id: int | None = None) -> Event:
    """Add an event to the current transaction."""
    ev = Event(type=type, data=data, session_id=session_id)
    db.add(ev)
    return ev


def after(
    db: Session, after_id: int, limit: int = 200, session_id: int | None = None, types: list[str] | None = None
) -> list[Event]:
    """Events with id > ``after_id``, oldest first; ``types`` are prefixes (``job.`` matches all job events)."""
    q = sa.select(Event).where(Event.id > after_id)
    if session_id is not None:
        q = q.where(Event.session_id == session_id)
    if types:
        q = q.where(sa.or_(*[Event.type.startswith(t) for t in types]))
    return list(db.scalars(q.order_by(Event.id).limit(limit)))


def last_id(db: Session) -> int:
    return db.scalar(sa.select(sa.func.coalesce(sa.func.max(Event.id), 0))) or 0


def as_dict(ev: Event) -> dict[str, Any]:
    return {"id": ev.id, "type": ev.type, "at": ev.at.isoformat(), "session_id": ev.session_id, "data": ev.data}
