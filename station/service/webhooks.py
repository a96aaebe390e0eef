"""Webhooks: events POSTed to subscribed URLs, signed, retried, recorded.

Each active webhook follows the ``events`` table from its ``last_event_id``; every event whose type
starts with one of its ``event_types`` (all when empty) becomes a delivery row, POSTed as JSON
(the event: id, type, at, session_id, data) with the headers::

    X-Layerscan-Event:      the event type
    X-Layerscan-Delivery:   the delivery id (the same on every retry: receivers deduplicate on it)
    X-Layerscan-Signature:  sha256=HMAC-SHA256(secret, raw body), hex

A 2xx answer delivers it; anything else (or no answer within ``webhook_timeout``) is retried after
2, 4, 8 ... seconds (at most 10 minutes apart) until ``webhook_max_attempts``, then marked
``failed`` with the last status or error.  The dispatcher runs in the daemon; deliveries survive
restarts because their state is in the database.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import json
import logging
import threading
from typing import Any

import httpx
import sqlalchemy as sa

from station.service.db import Database, utcnow
from station.service.events import as_dict
from station.service.models import Event, Webhook, WebhookDelivery
from station.service.settings import ServiceSettings

log = logging.getLogger("layerscan.webhooks")


def signature(secret: str, body: bytes) -> str:
    return "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()


def webhook_dict(w: Webhook) -> dict[str, Any]:
    return {"id": w.id, "url": w.url, "event_types": w.event_types, "active": w.active, "last_event_id": w.last_event_id,
            "created_by": w.created_by, "created_at": w.created_at.isoformat()}  # fmt: skip


def delivery_dict(d: WebhookDelivery) -> dict[str, Any]:
    return {"id": d.id, "webhook_id": d.webhook_id, "event_id": d.event_id, "state": d.state, "attempts": d.attempts, "last_status": d.last_status,
            "last_error": d.last_error, "next_attempt_at": d.next_attempt_at.isoformat() if d.next_attempt_at else None,
            "delivered_at": d.delivered_at.isoformat() if d.delivered_at else None}  # fmt: skip


def validate_url(url: str) -> str:
    u = httpx.URL(url)
    if u.scheme not in ("http", "https") or not u.host:
        raise ValueError("a webhook URL must be http:// or https:// with a host")
    return str(u)


class Dispatcher:
    """Turns new events into deliveries and sends the due ones (one thread in the daemon)."""

    def __init__(self, settings: ServiceSettings, db: Database, period: float = 0.5):
        self.s = settings
        self.db = db
        self.period = period
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._client = httpx.Client(timeout=settings.webhook_timeout, follow_redirects=False)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="webhooks", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.s.webhook_timeout + 2)
        self._client.close()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.fan_out()
                self.send_due()
            except Exception:
                log.exception("webhook dispatch")
            self._stop.wait(self.period)

    def fan_out(self) -> int:
        """Create deliveries for events newer than each webhook's cursor; returns how many."""
        made = 0
        with self.db.write() as db:
            for w in db.scalars(sa.select(Webhook).where(Webhook.active.is_(True))):
                evs = list(db.scalars(sa.select(Event).where(Event.id > w.last_event_id).order_by(Event.id).limit(500)))
                for ev in evs:
                    if w.event_types and not any(ev.type.startswith(t) for t in w.event_types):
                        continue
                    db.add(WebhookDelivery(webhook_id=w.id, event_id=ev.id, next_attempt_at=utcnow()))
                    made += 1
                if evs:
                    w.last_event_id = evs[-1].id
        return made

    def send_due(self, limit: int = 50) -> int:
        """POST the deliveries that are due; returns how many were tried."""
        with self.db.read() as db:
            due = [(d.id, d.webhook_id, d.event_id) for d in db.scalars(
                sa.select(WebhookDelivery).where(WebhookDelivery.state == "pending", WebhookDelivery.next_attempt_at <= utcnow()).order_by(WebhookDelivery.id).limit(limit))]  # fmt: skip
            hooks = {w.id: (w.url, w.secret, w.active) for w in db.scalars(sa.select(Webhook).where(Webhook.id.in_({x[1] for x in due})))} if due else {}
            evs = {e.id: as_dict(e) for e in db.scalars(sa.select(Event).where(Event.id.in_({x[2] for x in due})))} if due else {}
        for did, wid, eid in due:
            if self._stop.is_set():
                break
            url, secret, active = hooks.get(wid, (None, None, False))
            ev = evs.get(eid)
            status, error = None, None
            if not active or ev is None:
                error = "webhook removed or disabled"
            else:
                body = json.dumps(ev, separators=(",", ":")).encode()
                headers = {"content-type": "application/json", "x-layerscan-event": ev["type"], "x-layerscan-delivery": str(did),
                           "x-layerscan-signature": signature(secret, body), "user-agent": "layerscan-station"}  # fmt: skip
                try:
                    r = self._client.post(url, content=body, headers=headers)
                    status = r.status_code
                    if not 200 <= status < 300:
                        error = f"HTTP {status}"
                except httpx.HTTPError as e:
                    error = f"{type(e).__name__}: {e}"
            with self.db.write() as db:
                d = db.get(WebhookDelivery, did)
                if d is None:  # removed while it was being sent (its subject or webhook was deleted)
                    continue
                d.attempts += 1
                d.last_status, d.last_error = status, error
                if error is None:
                    d.state, d.delivered_at = "delivered", utcnow()
                elif not active or ev is None or d.attempts >= self.s.webhook_max_attempts:
                    d.state = "failed"
                else:
                    d.next_attempt_at = utcnow() + dt.timedelta(seconds=min(2.0**d.attempts, 600.0))
        return len(due)
