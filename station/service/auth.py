"""API tokens and roles.

A token reads ``lsk_<prefix>_<secret>``: ``prefix`` (8 characters) finds the row, ``secret`` (32
characters) is checked against its SHA-256 in constant time; the full token is shown once, at
creation, and never stored.  Send it as ``Authorization: Bearer lsk_...``.

Roles and what they may do (:data:`PERMISSIONS`):

- ``asset`` (a studio asset system): read sessions, scans, jobs, artifacts and their files, events.
  (Webhooks are an admin's: a webhook makes the station call a URL, and its URL may carry a
  receiver's credentials.)
- ``reviewer``: read, and review garment segmentation (the review routes join with extraction).
- ``operator``: read, review, and run the booth: create, close and delete sessions, capture, upload
  rotations, reprocess scans, cancel and retry jobs, calibrate, abort a capture.
- ``admin``: everything, including tokens, the audit log and the configuration.

A missing, malformed, unknown, expired or revoked token is refused with 401 (and a
``WWW-Authenticate: Bearer`` header); a valid token without the role an action needs with 403.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import re
import secrets
import threading
import time

import sqlalchemy as sa
from sqlalchemy.orm import Session

from station.service.db import utcnow
from station.service.models import ROLES, ApiToken

_TOKEN_RE = re.compile(r"^lsk_([A-Za-z0-9]{8})_([A-Za-z0-9]{32})$")
_ALPHABET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789"


class AuthError(Exception):
    """Authentication failed (401); the message says why without revealing which tokens exist."""


PERMISSIONS: dict[str, tuple[str, ...]] = {
    "read": ("asset", "reviewer", "operator", "admin"),
    "review": ("reviewer", "operator", "admin"),
    "operate": ("operator", "admin"),
    "webhooks": ("admin",),
    "admin": ("admin",),
}


def check_role(role: str) -> str:
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}: use {', '.join(ROLES)}")
    return role


def allowed(role: str, permission: str) -> bool:
    return role in PERMISSIONS[permission]


def parse_token(token: str) -> tuple[str, str]:
    """(prefix, secret) of a well-formed token, else ValueError naming the format."""
    m = _TOKEN_RE.match(token or "")
    if not m:
        raise ValueError("a token reads lsk_<8 letters or digits>_<32 letters or digits>")
    return m.group(1), m.group(2)


def _hash(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def _random(n: int) -> str:
    return "".join(secrets.choice(_ALPHABET) for _ in range(n))


def create_token(
    db: Session,
    name: str,
    role: str,
    expires_in: dt.timedelta | None = None,
    created_by: str = "",
    token: str | None = None,
) -> tuple[ApiToken, str]:
    """Store a new token; returns (row, the full token string, shown only now).

    ``token`` fixes the secret (a container's bootstrap token); by default it is random.
    """
    check_role(role)
    if not name.strip():
        raise ValueError("a token needs a name (who or what uses it)")
    if token is None:
        prefix, secret = _random(8), _random(32)
    else:
        prefix, secret = parse_token(token)
    if db.scalar(sa.select(ApiToken.id).where(ApiToken.prefix == prefix)) is not None:
        raise ValueError("a token with this prefix exists")
    row = ApiToken(name=name.strip(), role=role, prefix=prefix, secret_hash=_hash(secret), created_by=created_by,
                   expires_at=(utcnow() + expires_in) if expires_in else None)  # fmt: skip
    db.add(row)
    db.flush()
    return row, f"lsk_{prefix}_{secret}"


def ensure_token(db: Session, name: str, role: str, token: str) -> ApiToken:
    """The row for ``token``, created (or its secret and role set) if needed: for bootstrap tokens."""
    prefix, secret = parse_token(token)
    row = db.scalar(sa.select(ApiToken).where(ApiToken.prefix == prefix))
    if row is None:
        row, _ = create_token(db, name, role, created_by="bootstrap", token=token)
    else:
        row.secret_hash, row.role, row.revoked_at = _hash(secret), role, None
    return row


TOUCH_EVERY = dt.timedelta(seconds=60)


def _bearer(token: str | None) -> tuple[str, str]:
    """(prefix, secret) of a presented token, or :class:`AuthError` saying what is wrong with it."""
    if not token:
        raise AuthError("missing bearer token: send Authorization: Bearer lsk_...")
    try:
        return parse_token(token)
    except ValueError as e:
        raise AuthError(f"malformed token: {e}") from None


def authenticate(db: Session, token: str | None, touch: bool = True) -> ApiToken:
    """The token's row, or :class:`AuthError`.

    ``touch``: also record the use (``last_used_at``, at most once a minute); pass False inside a
    read-only transaction and call :func:`touch_if_due` in a write one.
    """
    prefix, secret = _bearer(token)
    row = db.scalar(sa.select(ApiToken).where(ApiToken.prefix == prefix))
    if row is None or not hmac.compare_digest(row.secret_hash, _hash(secret)):
        raise AuthError("unknown token")
    now = utcnow()
    if row.revoked_at is not None:
        raise AuthError(f"token {row.name!r} was revoked")
    if row.expires_at is not None and row.expires_at <= now:
        raise AuthError(f"token {row.name!r} expired at {row.expires_at.isoformat(timespec='seconds')}")
    if touch:
        touch_if_due(db, row)
    return row


def touch_due(row: ApiToken) -> bool:
    return row.last_used_at is None or utcnow() - row.last_used_at > TOUCH_EVERY


def touch_if_due(db: Session, row: ApiToken) -> None:
    if touch_due(row):
        db.execute(sa.update(ApiToken).where(ApiToken.id == row.id).values(last_used_at=utcnow()))


def revoke(db: Session, token_id: int) -> ApiToken:
    row = db.get(ApiToken, token_id)
    if row is None:
        raise LookupError(f"no token {token_id}")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
    return row


class TokenCache:
    """Tokens checked without a database read per request (the API's gate).

    A token's row (id, name, role, secret hash, expiry, revocation) is kept for ``ttl`` seconds
    after it was read; the secret is still checked against the hash on every request, and
    expiry against the clock.  A revocation through this process's API takes effect at once
    (:meth:`invalidate`); one made elsewhere (``station token revoke``, another replica) within
    ``ttl`` seconds.  Unknown prefixes are remembered as unknown for ``ttl`` too (at most
    ``max_unknown`` of them), so a flood of made-up tokens does not turn into database reads.

    When a row expires under load, one request reads it again (:meth:`fresh` returns False to
    that one only) while the others go on with the row they had (at most ``2 * ttl`` old): a
    hundred consoles polling would otherwise all read the same row at once, each through the
    thread pool, and stall every answer behind them.
    """

    def __init__(self, read_session, ttl: float = 2.0, max_unknown: int = 10_000):
        self._read = read_session  # () -> context manager yielding a Session (Database.read)
        self.ttl = ttl
        self.max_unknown = max_unknown
        self._rows: dict[str, tuple[float, tuple | None]] = {}
        self._touched: dict[int, float] = {}
        self._reading: set[str] = set()  # prefixes whose row one request is reading again
        self._lock = threading.Lock()

    def invalidate(self, prefix: str | None = None) -> None:
        with self._lock:
            if prefix is None:
                self._rows.clear()
            else:
                self._rows.pop(prefix, None)

    def fresh(self, token: str | None) -> bool:
        """True when checking ``token`` needs no database read now (malformed, its row cached, or
        its row a little stale while another request reads it again); False makes the caller the
        one that reads it (``authenticate(token, read=True)``)."""
        try:
            prefix, _ = parse_token(token or "")
        except ValueError:
            return True
        with self._lock:
            age = self._age(prefix, time.monotonic())
            if age < self.ttl or (prefix in self._reading and age < 2 * self.ttl):
                return True
            self._reading.add(prefix)
            return False

    def _age(self, prefix: str, now: float) -> float:  # under the lock
        got = self._rows.get(prefix)
        return float("inf") if got is None else now - got[0]

    def _row(self, prefix: str, read: bool) -> tuple | None:
        now = time.monotonic()
        with self._lock:
            age = self._age(prefix, now)
            if not read and (age < self.ttl or (prefix in self._reading and age < 2 * self.ttl)):
                return self._rows[prefix][1]
        try:
            with self._read() as db:
                r = db.scalar(sa.select(ApiToken).where(ApiToken.prefix == prefix))
                snap = None if r is None else (r.id, r.name, r.role, r.secret_hash, r.expires_at, r.revoked_at)
        finally:
            with self._lock:
                self._reading.discard(prefix)
        with self._lock:
            if snap is None and len(self._rows) >= self.max_unknown:
                self._rows = {k: v for k, v in self._rows.items() if v[1] is not None}
            self._rows[prefix] = (now, snap)
        return snap

    def authenticate(self, token: str | None, read: bool = False) -> tuple[int, str, str]:
        """(token id, name, role) of a valid token, else :class:`AuthError` (as :func:`authenticate`).

        ``read``: read the token's row from the database whatever the cache holds (the caller
        was told so by :meth:`fresh`)."""
        prefix, secret = _bearer(token)
        snap = self._row(prefix, read)
        if snap is None or not hmac.compare_digest(snap[3], _hash(secret)):
            raise AuthError("unknown token")
        tid, name, role, _, expires_at, revoked_at = snap
        if revoked_at is not None:
            raise AuthError(f"token {name!r} was revoked")
        if expires_at is not None and expires_at <= utcnow():
            raise AuthError(f"token {name!r} expired at {expires_at.isoformat(timespec='seconds')}")
        return tid, name, role

    def touch_due(self, token_id: int) -> bool:
        """True at most once every TOUCH_EVERY per token: record its use then."""
        now = time.monotonic()
        with self._lock:
            last = self._touched.get(token_id)
            if last is not None and now - last < TOUCH_EVERY.total_seconds():
                return False
            self._touched[token_id] = now
            return True
