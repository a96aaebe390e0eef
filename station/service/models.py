"""The station's metadata, as SQLAlchemy 2 models (schema by the Alembic migrations beside this).

Identifiers: every row has an integer ``id``.  Artifacts are also addressed by
(session, layer, kind, version) and by their content hash.

State machines (the strings stored in ``state``):

- SubjectSession: ``open`` -> ``closed`` (a closed session takes no new captures or uploads).
- Scan (one capture or upload of one layer; a layer captured again gets the next ``version``):
  ``capturing`` -> ``processing`` -> ``ready`` (layer 0), or ``failed`` with ``failure_reason``
  from any state.  ``processing``: the Rotation is stored and the stages that apply to the layer
  run (or wait for their inputs: a garment layer waits for the approved layer below it);
  ``ready``: all of them have produced their artifact.  A garment layer (``layer >= 1``) goes
  ``processing`` -> ``in_review`` (its garment is extracted and waits for a reviewer, who may
  paint corrections: each makes a new garment version) -> ``approved`` (one garment version,
  ``approved_artifact_id``, is the layer's from now on; the next layer's extraction, and once
  every planned layer is approved the dressed character, follow).
- Job: ``queued`` -> ``running`` -> ``succeeded``; ``running`` -> ``queued`` again for a retry or
  after its worker stopped renewing the lease; ``failed`` (attempts used up, or an input that
  cannot work) and ``cancelled`` are final.  ``capture`` jobs are run by the daemon itself, the
  stages' jobs by workers.
- Webhook delivery: ``pending`` -> ``delivered`` | ``failed``.

Times are timezone-aware UTC (:class:`station.service.db.UTCDateTime`).
"""

from __future__ import annotations

import datetime as dt
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from station.service.db import UTCDateTime, utcnow

SESSION_STATES = ("open", "closed")
SCAN_STATES = ("capturing", "processing", "ready", "in_review", "approved", "failed")
SCAN_LIVE = ("processing", "ready", "in_review", "approved")  # a current scan of its layer
# What each artifact kind made for a scan means for it: its steps, in order, while it is processing.
SCAN_STEPS = {"rotation": "captured", "scan": "fused", "body": "fitted", "garment": "extracted"}
JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
JOB_FINAL = ("succeeded", "failed", "cancelled")
ROLES = ("asset", "reviewer", "operator", "admin")

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = sa.MetaData(naming_convention=NAMING)
    type_annotation_map = {dt.datetime: UTCDateTime(), dict[str, Any]: sa.JSON(), list[Any]: sa.JSON()}


class SubjectSession(Base):
    """One person's visit: scanned naked (layer 0), then once after each garment."""

    __tablename__ = "sessions"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(200))
    subject_ref: Mapped[str | None] = mapped_column(sa.String(200))
    notes: Mapped[str] = mapped_column(sa.Text, default="")
    garments: Mapped[list[Any]] = mapped_column(default=list)
    state: Mapped[str] = mapped_column(sa.String(16), default="open")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    scans: Mapped[list[Scan]] = relationship(back_populates="session", order_by="Scan.id")


class Scan(Base):
    """One capture (or upload) of one layer of a session."""

    __tablename__ = "scans"
    __table_args__ = (sa.UniqueConstraint("session_id", "layer", "version", name="uq_scans_session_layer_version"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(sa.ForeignKey("sessions.id", ondelete="CASCADE"), index=True)
    layer: Mapped[int]
    version: Mapped[int]
    garment: Mapped[str | None] = mapped_column(sa.String(64))
    source: Mapped[str] = mapped_column(sa.String(16))  # capture | upload
    state: Mapped[str] = mapped_column(sa.String(16), index=True)
    # The last processing step done (SCAN_STEPS), so a client sees a processing scan move through them.
    step: Mapped[str | None] = mapped_column(sa.String(16))
    failure_reason: Mapped[str | None] = mapped_column(sa.Text)
    capture: Mapped[dict[str, Any]] = mapped_column(default=dict)  # devices, seconds, stats, warnings
    # The garment version a reviewer approved (no foreign key: scans and artifacts refer to each other).
    approved_artifact_id: Mapped[int | None]
    approved_by: Mapped[str | None] = mapped_column(sa.String(120))
    approved_at: Mapped[dt.datetime | None]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    session: Mapped[SubjectSession] = relationship(back_populates="scans")


class Artifact(Base):
    """A write-once folder in the artifact store, made by a capture, an upload or a stage."""

    __tablename__ = "artifacts"
    __table_args__ = (
        sa.UniqueConstraint("session_id", "layer", "kind", "version", name="uq_artifacts_address"),
        sa.UniqueConstraint("session_id", "layer", "kind", "inputs_key", name="uq_artifacts_inputs"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(sa.ForeignKey("sessions.id", ondelete="CASCADE"), index=True)
    scan_id: Mapped[int | None] = mapped_column(sa.ForeignKey("scans.id", ondelete="SET NULL"), index=True)
    layer: Mapped[int]
    kind: Mapped[str] = mapped_column(sa.String(32))
    version: Mapped[int]
    content_hash: Mapped[str] = mapped_column(sa.String(64), index=True)
    inputs_key: Mapped[str] = mapped_column(sa.String(64))
    path: Mapped[str] = mapped_column(sa.String(500))  # relative to the store root
    size_bytes: Mapped[int] = mapped_column(sa.BigInteger)
    file_count: Mapped[int]
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)
    job_id: Mapped[int | None]  # the job that made it (no foreign key: jobs and artifacts refer to each other)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Job(Base):
    """One run of a stage (or a capture) on given input artifacts."""

    __tablename__ = "jobs"

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(sa.String(32), index=True)
    session_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("sessions.id", ondelete="CASCADE"), index=True
    )  # None: a calibration
    scan_id: Mapped[int | None] = mapped_column(sa.ForeignKey("scans.id", ondelete="SET NULL"), index=True)
    layer: Mapped[int]
    state: Mapped[str] = mapped_column(sa.String(16), index=True)
    inputs: Mapped[dict[str, Any]] = mapped_column(default=dict)  # name -> artifact id
    inputs_key: Mapped[str] = mapped_column(sa.String(64), index=True)
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    attempts: Mapped[int] = mapped_column(default=0)
    max_attempts: Mapped[int] = mapped_column(default=3)
    progress: Mapped[float] = mapped_column(default=0.0)
    expected_end_at: Mapped[dt.datetime | None]  # while running: when it should be done (station.service.estimate)
    message: Mapped[str] = mapped_column(sa.Text, default="")
    error: Mapped[str | None] = mapped_column(sa.Text)
    artifact_id: Mapped[int | None] = mapped_column(sa.ForeignKey("artifacts.id", ondelete="SET NULL"))
    reused: Mapped[bool] = mapped_column(default=False)
    lease_owner: Mapped[str | None] = mapped_column(sa.String(120))
    lease_expires_at: Mapped[dt.datetime | None]
    run_after: Mapped[dt.datetime | None]
    enqueued_at: Mapped[dt.datetime | None]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None]
    finished_at: Mapped[dt.datetime | None]
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class ApiToken(Base):
    """A bearer token: ``lsk_<prefix>_<secret>``; only the secret's SHA-256 is stored."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(120))
    role: Mapped[str] = mapped_column(sa.String(16))
    prefix: Mapped[str] = mapped_column(sa.String(16), unique=True)
    secret_hash: Mapped[str] = mapped_column(sa.String(64))
    created_by: Mapped[str] = mapped_column(sa.String(120), default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime | None]
    last_used_at: Mapped[dt.datetime | None]
    revoked_at: Mapped[dt.datetime | None]


class AuditEntry(Base):
    """Who did what: every request that changes something, and every refused one."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    token_id: Mapped[int | None] = mapped_column(sa.ForeignKey("api_tokens.id", ondelete="SET NULL"))
    actor: Mapped[str] = mapped_column(sa.String(120))
    action: Mapped[str] = mapped_column(sa.String(16))  # HTTP method or an internal verb
    target: Mapped[str] = mapped_column(sa.String(500))
    status: Mapped[int]
    client: Mapped[str] = mapped_column(sa.String(100), default="")
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)


class Calibration(Base):
    """A turntable-axis calibration (``station calibrate``'s JSON document); one is active."""

    __tablename__ = "calibrations"

    id: Mapped[int] = mapped_column(primary_key=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    source: Mapped[str] = mapped_column(sa.String(16))  # run | upload
    residual_mm: Mapped[float]
    views: Mapped[int]
    doc: Mapped[dict[str, Any]]
    active: Mapped[bool] = mapped_column(default=False, index=True)
    created_by: Mapped[str] = mapped_column(sa.String(120), default="")


class Event(Base):
    """Something happened (a scan changed state, a job progressed): the SSE stream and webhooks."""

    __tablename__ = "events"

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    type: Mapped[str] = mapped_column(sa.String(64), index=True)
    session_id: Mapped[int | None] = mapped_column(index=True)
    data: Mapped[dict[str, Any]] = mapped_column(default=dict)


class Webhook(Base):
    """An HTTP endpoint that receives events, signed with HMAC-SHA256 of the body."""

    __tablename__ = "webhooks"

    id: Mapped[int] = mapped_column(primary_key=True)
    url: Mapped[str] = mapped_column(sa.String(1000))
    # Sealed (station.service.webhooks.SecretBox): up to about 730 characters for a 128-character
    # secret.  SQLite does not enforce a VARCHAR's length, and widening it there would rewrite the
    # table (cascading to its deliveries), so it stays as it was made there.
    secret: Mapped[str] = mapped_column(sa.String(1000).with_variant(sa.String(128), "sqlite"))
    event_types: Mapped[list[Any]] = mapped_column(default=list)  # prefixes; empty = all
    active: Mapped[bool] = mapped_column(default=True)
    last_event_id: Mapped[int] = mapped_column(default=0)
    created_by: Mapped[str] = mapped_column(sa.String(120), default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class WebhookDelivery(Base):
    __tablename__ = "webhook_deliveries"
    __table_args__ = (sa.UniqueConstraint("webhook_id", "event_id", name="uq_webhook_deliveries_webhook_event"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    webhook_id: Mapped[int] = mapped_column(sa.ForeignKey("webhooks.id", ondelete="CASCADE"), index=True)
    event_id: Mapped[int] = mapped_column(sa.ForeignKey("events.id", ondelete="CASCADE"))
    state: Mapped[str] = mapped_column(sa.String(16), default="pending", index=True)
    attempts: Mapped[int] = mapped_column(default=0)
    last_status: Mapped[int | None]
    last_error: Mapped[str | None] = mapped_column(sa.Text)
    next_attempt_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    delivered_at: Mapped[dt.datetime | None]


class WorkerRecord(Base):
    """A running process of the service (the daemon, a worker), with its heartbeat."""

    __tablename__ = "workers"

    id: Mapped[str] = mapped_column(sa.String(120), primary_key=True)
    kind: Mapped[str] = mapped_column(sa.String(16))  # daemon | worker
    host: Mapped[str] = mapped_column(sa.String(200))
    pid: Mapped[int]
    started_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    state: Mapped[str] = mapped_column(sa.String(16), default="running")  # running | stopped
    current_job_id: Mapped[int | None]
