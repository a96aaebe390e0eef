"""API tokens and roles.

A token reads ``lsk_<prefix>_<secret>``: ``prefix`` (8 characters) finds the row, ``secret`` (32
characters) is checked against its SHA-256 in constant time; the full token is shown once, at
creation, and never stored.  Send it as ``Authorization: Bearer lsk_...``.

Roles and what they may do (:data:`PERMISSIONS`):

- ``asset`` (a studio asset system): read sessions, scans, jobs, artifacts and their files, events;
  manage webhooks.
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
    "webhooks": ("asset", "admin"),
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


def create_token(db: Session, name: str, role: str, expires_in: dt.timedelta | None = None, created_by: str = "", token: str | None = None) -> tuple[ApiToken, str]:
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


def authenticate(db: Session, token: str | None, touch: bool = True) -> ApiToken:
    """The token's row, or :class:`AuthError`.

    ``touch``: also record the use (``last_used_at``, at most once a minute); pass False inside a
    read-only transaction and call :func:`touch_if_due` in a write one.
    """
    if not token:
        raise AuthError("missing bearer token: send Authorization: Bearer lsk_...")
    try:
        prefix, secret = parse_token(token)
    except ValueError as e:
        raise AuthError(f"malformed token: {e}") from None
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
