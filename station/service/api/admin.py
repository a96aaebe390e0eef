"""Health, system status, tokens, webhooks, the audit log."""

from __future__ import annotations

import datetime as dt
import secrets
from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import JSONResponse

from station.service.api.deps import Admin, IdPath, PageDep, StationDep, Viewer, WebhookManager, not_found, paginate
from station.service.api.schemas import (SafeText, AuditOut, DeliveryOut, HealthOut, MeOut, Page, SystemOut, TokenCreate, TokenCreated, TokenOut, WebhookCreate,
                                         WebhookCreated, WebhookOut)  # fmt: skip
from station.service.auth import create_token, revoke
from station.service.db import current_revision, head_revision, utcnow
from station.service.models import ApiToken, AuditEntry, Job, WebhookDelivery, Webhook, WorkerRecord
from station.service.webhooks import delivery_dict, validate_url, webhook_dict

router = APIRouter()
public = APIRouter()  # the one route without a token


def _alive(w: WorkerRecord, now: dt.datetime, window: float) -> bool:
    return w.state == "running" and (now - w.last_seen_at).total_seconds() < window


def _shown_state(w: WorkerRecord, now: dt.datetime) -> str:
    """running, stopped, or lost: recorded as running but silent for 10 s (killed, or its host is gone)."""
    if w.state == "running" and not _alive(w, now, 10.0):
        return "lost"
    return w.state


@public.get("/health", response_model=HealthOut, summary="Liveness and readiness (no token needed)", tags=["system"],
            responses={503: {"model": HealthOut, "description": "Degraded: the database or the queue is away, or the schema is behind"}})  # fmt: skip
def health(st: StationDep):
    checks = {}
    ok = True
    try:
        st.db.ping()
        rev = current_revision(st.db)
        checks["database"] = "ok" if rev == head_revision() else f"schema at {rev}, code needs {head_revision()}"
        ok = ok and rev == head_revision()
    except Exception as e:
        checks["database"] = f"unreachable: {type(e).__name__}"
        ok = False
    try:
        st.queue.ping()
        checks["queue"] = "ok"
    except Exception as e:
        checks["queue"] = f"unreachable: {type(e).__name__}"
        ok = False
    if ok:
        with st.db.read() as db:
            now = utcnow()
            live = [
                w
                for w in db.scalars(
                    sa.select(WorkerRecord).where(WorkerRecord.kind == "worker", WorkerRecord.state == "running")
                )
                if _alive(w, now, 10.0)
            ]
        checks["workers"] = len(live)
    body = {"status": "ok" if ok else "degraded", "checks": checks, "devices": st.settings.devices}
    return JSONResponse(body, status_code=200 if ok else 503)


@router.get(
    "/me", response_model=MeOut, summary="Whose token this is: its name, role and what the role may do", tags=["system"]
)
async def me(caller: Viewer) -> dict:
    from station.service.auth import PERMISSIONS

    return {
        "token_id": caller.token_id,
        "name": caller.name,
        "role": caller.role,
        "permissions": [p for p, roles in PERMISSIONS.items() if caller.role in roles],
    }


@router.get(
    "/system",
    response_model=SystemOut,
    response_model_exclude_unset=True,
    summary="Settings (secrets masked), workers, queue depth, job counts",
    tags=["system"],
)
def system(st: StationDep, caller: Viewer) -> dict:
    now = utcnow()
    with st.db.read() as db:
        workers = [{"id": w.id, "kind": w.kind, "host": w.host, "pid": w.pid, "state": _shown_state(w, now), "alive": _alive(w, now, 10.0),
                    "started_at": w.started_at.isoformat(), "last_seen_at": w.last_seen_at.isoformat(), "current_job_id": w.current_job_id}
                   for w in db.scalars(sa.select(WorkerRecord).order_by(WorkerRecord.started_at.desc()).limit(50))]  # fmt: skip
        counts = dict(db.execute(sa.select(Job.state, sa.func.count()).group_by(Job.state)).all())
    try:
        queue = {"pending": st.queue.pending(), "scheduled": st.queue.scheduled()}
    except Exception as e:
        queue = {"error": f"{type(e).__name__}: {e}"}
    sup = st.supervisor
    return {
        "daemon": {"id": st.id, "started_at": st.started_at.isoformat(), "recovered_scans": st.recovered},
        "embedded_worker": None if sup is None else {"pid": sup.pid, "restarts": sup.restarts},
        "workers": workers, "queue": queue, "jobs": counts,
        "settings": st.settings.public_dict() if caller.role == "admin" else None,
    }  # fmt: skip


# --- tokens ---------------------------------------------------------------------------------------


def token_dict(t: ApiToken) -> dict:
    return {"id": t.id, "name": t.name, "role": t.role, "prefix": t.prefix, "created_by": t.created_by, "created_at": t.created_at.isoformat(),
            "expires_at": t.expires_at.isoformat() if t.expires_at else None, "last_used_at": t.last_used_at.isoformat() if t.last_used_at else None,
            "revoked_at": t.revoked_at.isoformat() if t.revoked_at else None}  # fmt: skip


@router.post(
    "/tokens",
    status_code=201,
    response_model=TokenCreated,
    response_model_exclude_unset=True,
    summary="Create a token (the secret is shown only in this answer)",
    tags=["tokens"],
)
def new_token(body: TokenCreate, st: StationDep, caller: Admin) -> dict:
    with st.db.write() as db:
        try:
            row, token = create_token(
                db,
                body.name,
                body.role,
                dt.timedelta(days=body.expires_in_days) if body.expires_in_days else None,
                created_by=caller.actor,
            )
        except ValueError as e:
            raise HTTPException(422, str(e)) from None
        return {**token_dict(row), "token": token}


@router.get(
    "/tokens",
    response_model=Page[TokenOut],
    response_model_exclude_unset=True,
    summary="Tokens (without secrets)",
    tags=["tokens"],
)
def list_tokens(st: StationDep, caller: Admin, p: PageDep) -> dict:
    with st.db.read() as db:
        return paginate(db, sa.select(ApiToken), ApiToken.id, p, token_dict)


@router.delete(
    "/tokens/{token_id}",
    response_model=TokenOut,
    response_model_exclude_unset=True,
    summary="Revoke a token",
    tags=["tokens"],
)
def revoke_token(token_id: IdPath, st: StationDep, caller: Admin) -> dict:
    with st.db.write() as db:
        try:
            row = revoke(db, token_id)
        except LookupError:
            raise not_found(f"token {token_id}") from None
        out = token_dict(row)
    tokens = getattr(st, "tokens", None)
    if tokens is not None:
        tokens.invalidate(out["prefix"])  # at once in this process (the gate's cache)
    return out


# --- webhooks -------------------------------------------------------------------------------------


@router.post(
    "/webhooks",
    status_code=201,
    response_model=WebhookCreated,
    response_model_exclude_unset=True,
    summary="Subscribe a URL to events (the secret is shown only in this answer)",
    tags=["webhooks"],
)
def new_webhook(body: WebhookCreate, st: StationDep, caller: WebhookManager) -> dict:
    try:
        url = validate_url(body.url, st.settings.webhook_allow)
    except ValueError as e:
        raise HTTPException(422, str(e)) from None
    secret = body.secret or secrets.token_hex(24)
    from station.service import events

    with st.db.write() as db:
        w = Webhook(
            url=url,
            secret=st.dispatcher.box.seal(secret),
            event_types=body.event_types,
            created_by=caller.actor,
            last_event_id=events.last_id(db),
        )
        db.add(w)
        db.flush()
        return {**webhook_dict(w), "secret": secret}


@router.get(
    "/webhooks",
    response_model=Page[WebhookOut],
    response_model_exclude_unset=True,
    summary="Webhooks",
    tags=["webhooks"],
)
def list_webhooks(st: StationDep, caller: WebhookManager, p: PageDep) -> dict:
    with st.db.read() as db:
        return paginate(db, sa.select(Webhook), Webhook.id, p, webhook_dict)


@router.delete(
    "/webhooks/{webhook_id}",
    response_model=WebhookOut,
    response_model_exclude_unset=True,
    summary="Disable a webhook (its deliveries stay on record)",
    tags=["webhooks"],
)
def delete_webhook(webhook_id: IdPath, st: StationDep, caller: WebhookManager) -> dict:
    with st.db.write() as db:
        w = db.get(Webhook, webhook_id)
        if w is None:
            raise not_found(f"webhook {webhook_id}")
        w.active = False
        return webhook_dict(w)


@router.get(
    "/webhooks/{webhook_id}/deliveries",
    response_model=Page[DeliveryOut],
    response_model_exclude_unset=True,
    summary="Deliveries of a webhook, newest first",
    tags=["webhooks"],
)
def deliveries(
    webhook_id: IdPath,
    st: StationDep,
    caller: WebhookManager,
    p: PageDep,
    state: Annotated[str | None, Query(pattern="^(pending|delivered|failed)$")] = None,
) -> dict:
    with st.db.read() as db:
        if db.get(Webhook, webhook_id) is None:
            raise not_found(f"webhook {webhook_id}")
        q = sa.select(WebhookDelivery).where(WebhookDelivery.webhook_id == webhook_id)
        if state:
            q = q.where(WebhookDelivery.state == state)
        return paginate(db, q, WebhookDelivery.id, p, delivery_dict)


# --- audit ----------------------------------------------------------------------------------------


def audit_dict(a: AuditEntry) -> dict:
    return {
        "id": a.id,
        "at": a.at.isoformat(),
        "token_id": a.token_id,
        "actor": a.actor,
        "action": a.action,
        "target": a.target,
        "status": a.status,
        "client": a.client,
        "detail": a.detail,
    }


@router.get(
    "/audit",
    response_model=Page[AuditOut],
    response_model_exclude_unset=True,
    summary="The audit log, newest first",
    tags=["audit"],
)
def audit(
    st: StationDep, caller: Admin, p: PageDep, actor: Annotated[str | None, Query(max_length=120), SafeText] = None
) -> dict:
    log = getattr(st, "audit", None)
    if log is not None:
        log.flush()  # what is listed includes every request answered so far
    with st.db.read() as db:
        q = sa.select(AuditEntry)
        if actor:
            q = q.where(AuditEntry.actor.startswith(actor, autoescape=True))  # % and _ are letters here
        return paginate(db, q, AuditEntry.id, p, audit_dict)
