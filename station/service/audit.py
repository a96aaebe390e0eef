"""The audit log, written off the request path.

Every request the API answers is recorded (:class:`AuditLog.record`; the gate leaves out
successful reads of the station's own state, see :mod:`station.service.api.gate`): who (token and actor), what
(method and path, the query with any ``access_token`` value masked), the status and the client's
address.  A request never waits for the database: entries go to memory and a writer thread
inserts them in batches (one transaction every ``flush_every`` seconds), so a burst of requests,
refused or not, costs one write transaction per batch instead of one per request and does not
queue behind the booth's own writes.

Repeats are aggregated: reads (GET, HEAD) and refusals (401, 403, 413, 429) with the same client
host, token, method, path and status within ``window`` seconds are written once when they first
happen, then as one more row at the end of the window carrying ``detail.repeats`` (how many more
there were) -- 2,000 refused requests in 20 s make a handful of rows.  A client whose refused
requests vary the path (a prober) is capped at ``max_keys_per_client`` distinct rows a window;
the rest of its refusals go into one row per status (target ``*``).  A read that was answered
always keeps its own target (who downloaded which artifact is what the log is for), and requests
that change something (any other method that was not refused) always get a row of their own.

:meth:`AuditLog.flush` writes what is pending now (the audit route calls it, so what it lists is
complete); :meth:`AuditLog.stop` writes everything, open windows included.  Token use
(``last_used_at``) rides on the same batches.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import sqlalchemy as sa

from station.service.db import Database, utcnow
from station.service.models import ApiToken, AuditEntry

log = logging.getLogger("layerscan.audit")

READS = ("GET", "HEAD", "OPTIONS")
REFUSALS = (401, 403, 413, 429)
MAX_PENDING = 200_000


def mask_query(query: str, limit: int = 500) -> str:
    """The query string with the value of every ``access_token`` replaced by ``***`` (its
    well-formed prefix ``lsk_XXXXXXXX`` kept, which names the token without being its secret)."""
    if "access_token" not in query:
        return query[:limit]
    out = []
    for part in query.split("&"):
        k, eq, v = part.partition("=")
        if k == "access_token":
            keep = v[:12] if len(v) >= 12 and v.startswith("lsk_") and v[4:12].isalnum() else ""
            part = f"{k}={keep}***"
        out.append(part)
    return "&".join(out)[:limit]


class AuditLog:
    """Batched, aggregated audit writes (see the module docstring)."""

    def __init__(self, db: Database, flush_every: float = 0.25, window: float = 60.0, max_keys_per_client: int = 20):
        self.db = db
        self.flush_every = flush_every
        self.window = window
        self.max_keys = max_keys_per_client
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: list[dict[str, Any]] = []
        self._touch: set[int] = set()
        # key -> [window start (monotonic), repeats, template row]
        self._windows: dict[tuple, list] = {}
        self._keys_per_host: dict[str, int] = {}
        self._written = 0  # batches written, for flush()
        self._asked = 0
        self._dropped = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- the request path ---------------------------------------------------------------------

    def record(
        self,
        *,
        token_id: int | None,
        actor: str,
        action: str,
        target: str,
        status: int,
        client: tuple | None,
        query: str = "",
    ) -> None:
        host = client[0] if client else ""
        row = {"at": utcnow(), "token_id": token_id, "actor": actor[:120], "action": action[:16], "target": target[:500], "status": int(status),
               "client": (f"{client[0]}:{client[1]}" if client else "")[:100], "detail": {"query": mask_query(query)} if query else {}}  # fmt: skip
        aggregate = action in READS or status in REFUSALS
        with self._lock:
            if aggregate:
                key = (host, token_id, action, target, status)
                w = self._windows.get(key)
                if w is not None:
                    w[1] += 1
                    return
                if status in REFUSALS and self._keys_per_host.get(host, 0) >= self.max_keys:
                    key = (host, None, "*", "*", status)  # a client varying the path: the rest in one row per status
                    w = self._windows.get(key)
                    if w is not None:
                        w[1] += 1
                        return
                    self._windows[key] = [
                        time.monotonic(),
                        1,
                        {**row, "token_id": None, "action": "*", "target": "*", "detail": {"sample": target[:200]}},
                    ]
                    return
                self._windows[key] = [time.monotonic(), 0, row]
                self._keys_per_host[host] = self._keys_per_host.get(host, 0) + 1
            self._append(row)

    def touch(self, token_id: int) -> None:
        """Record that a token was used (its ``last_used_at``), with the next batch."""
        with self._lock:
            self._touch.add(token_id)

    def _append(self, row: dict) -> None:  # under the lock
        if len(self._pending) >= MAX_PENDING:
            self._dropped += 1
            return
        self._pending.append(row)

    # --- the writer ---------------------------------------------------------------------------

    def start(self) -> AuditLog:
        self._thread = threading.Thread(target=self._loop, name="audit-writer", daemon=True)
        self._thread.start()
        return self

    def _close_windows(self, everything: bool) -> None:  # under the lock
        now = time.monotonic()
        for key, (t0, repeats, row) in list(self._windows.items()):
            if everything or now - t0 >= self.window:
                del self._windows[key]
                if key[2] != "*":
                    host = key[0]
                    self._keys_per_host[host] = self._keys_per_host.get(host, 1) - 1
                    if self._keys_per_host[host] <= 0:
                        del self._keys_per_host[host]
                if repeats:
                    self._append(
                        {
                            **row,
                            "at": utcnow(),
                            "detail": {**row["detail"], "repeats": repeats, "window_s": round(now - t0, 1)},
                        }
                    )

    def _write_batch(self, everything: bool = False) -> bool:
        with self._lock:
            self._close_windows(everything)
            rows, self._pending = self._pending, []
            touch, self._touch = self._touch, set()
            dropped, self._dropped = self._dropped, 0
        if dropped:
            log.error("%d audit entries were dropped: the database did not take them in time", dropped)
        if not rows and not touch:
            return True
        try:
            with self.db.write() as s:
                if rows:
                    s.execute(sa.insert(AuditEntry), rows)
                if touch:
                    s.execute(sa.update(ApiToken).where(ApiToken.id.in_(touch)).values(last_used_at=utcnow()))
            return True
        except Exception:
            log.exception("writing %d audit entries (kept for the next try)", len(rows))
            with self._lock:
                self._pending[:0] = rows
                self._touch |= touch
            return False

    def _loop(self) -> None:
        while True:
            with self._lock:
                if not self._stop.is_set() and self._asked <= self._written:
                    self._wake.wait(self.flush_every)
                asked = self._asked
                stopping = self._stop.is_set()
            self._write_batch(everything=stopping)
            with self._lock:
                self._written = max(self._written, asked)
                self._wake.notify_all()
            if stopping:
                return

    def flush(self, timeout: float = 5.0) -> None:
        """Write what is pending (not the open windows' repeats) before returning."""
        if self._thread is None or not self._thread.is_alive():
            self._write_batch()
            return
        with self._lock:
            self._asked += 1
            mine = self._asked
            self._wake.notify_all()
            deadline = time.monotonic() + timeout
            while self._written < mine and time.monotonic() < deadline:
                self._wake.wait(max(0.0, deadline - time.monotonic()))

    def stop(self) -> None:
        """Write everything, the open windows' repeats included, and stop the writer."""
        with self._lock:
            self._stop.set()
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self._write_batch(everything=True)
