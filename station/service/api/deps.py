"""Dependencies of the API's routes: the station, database sessions, the caller's token and role,
pagination.  Used as ``Annotated`` aliases (``ReadDb``, ``Operator``, ...) in the routers."""

from __future__ import annotations

import dataclasses
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from station.service.auth import PERMISSIONS, AuthError, allowed, authenticate, touch_due, touch_if_due

MAX_ID = 2**31 - 1  # ids are 32-bit integers on PostgreSQL
IdPath = Annotated[int, Path(ge=1, le=MAX_ID)]
LayerPath = Annotated[int, Path(ge=0, le=1000)]

_bearer = HTTPBearer(auto_error=False, description="An API token: lsk_<prefix>_<secret> (`station token create`).")


async def get_station(request: Request):
    """The :class:`station.service.daemon.Station` this app serves.  Routes open their own
    transactions (``with st.db.write() as s:``) so that a write is committed before its response
    is sent."""
    return request.app.state.station


StationDep = Annotated[object, Depends(get_station)]


@dataclasses.dataclass(frozen=True)
class Caller:
    token_id: int
    name: str
    role: str

    @property
    def actor(self) -> str:
        return f"{self.name} (token {self.token_id})"


def _unauthorized(message: str) -> HTTPException:
    return HTTPException(status_code=401, detail=message, headers={"WWW-Authenticate": 'Bearer realm="layerscan"'})


def _caller(request: Request, creds: HTTPAuthorizationCredentials | None, query_token: str | None = None) -> Caller:
    """The caller the gate (:mod:`station.service.api.gate`) authenticated; without a gate in
    front (an app used in-process), the token checked here."""
    caller = getattr(request.state, "caller", None)
    if caller is not None:
        return caller
    token = creds.credentials if creds is not None else query_token
    if creds is not None and creds.scheme.lower() != "bearer":
        raise _unauthorized("use Authorization: Bearer <token>")
    station = request.app.state.station
    try:
        with station.db.read() as s:  # no write lock per request
            row = authenticate(s, token, touch=False)
            caller, due = Caller(row.id, row.name, row.role), touch_due(row)
        if due:
            with station.db.write() as s:
                touch_if_due(s, s.get(type(row), row.id))
    except AuthError as e:
        request.state.audit_actor = "anonymous"
        raise _unauthorized(str(e)) from None
    request.state.audit_token_id = caller.token_id
    request.state.audit_actor = caller.actor
    return caller


def require(permission: str, allow_query_token: bool = False):
    """A dependency: the caller's token, whose role must grant ``permission`` (401 / 403 otherwise)."""
    if permission not in PERMISSIONS:
        raise ValueError(f"unknown permission {permission!r}")

    if allow_query_token:

        async def dep(request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
                      access_token: Annotated[str | None, Query(description="The token, for clients that cannot send headers (EventSource).")] = None) -> Caller:  # fmt: skip
            caller = getattr(request.state, "caller", None) or await run_in_threadpool(
                _caller, request, creds, access_token
            )
            return _check(caller, permission)

    else:

        async def dep(
            request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
        ) -> Caller:
            # Async, like the other dependencies here: no thread hand-off per request (the gate
            # has authenticated the caller already).
            caller = getattr(request.state, "caller", None) or await run_in_threadpool(_caller, request, creds)
            return _check(caller, permission)

    return dep


def _check(caller: Caller, permission: str) -> Caller:
    if not allowed(caller.role, permission):
        roles = " or ".join(PERMISSIONS[permission])
        raise HTTPException(
            status_code=403, detail=f"this needs the {roles} role; token {caller.name!r} has {caller.role}"
        )
    return caller


Viewer = Annotated[Caller, Depends(require("read"))]
ViewerOrQuery = Annotated[Caller, Depends(require("read", allow_query_token=True))]
Reviewer = Annotated[Caller, Depends(require("review"))]
Operator = Annotated[Caller, Depends(require("operate"))]
WebhookManager = Annotated[Caller, Depends(require("webhooks"))]
Admin = Annotated[Caller, Depends(require("admin"))]


@dataclasses.dataclass(frozen=True)
class Page:
    limit: int
    cursor: int | None


async def page(limit: Annotated[int, Query(ge=1, le=500, description="Items per page.")] = 50,
         cursor: Annotated[int | None, Query(ge=0, le=MAX_ID, description="next_cursor of the previous page.")] = None) -> Page:  # fmt: skip
    return Page(limit, cursor)


PageDep = Annotated[Page, Depends(page)]


def paginate(db: Session, query, id_column, p: Page, render) -> dict:
    """Keyset pagination, newest first: ``{"items": [...], "next_cursor": int | None}``."""
    if p.cursor is not None:
        query = query.where(id_column < p.cursor)
    rows = list(db.scalars(query.order_by(id_column.desc()).limit(p.limit + 1)))
    more = len(rows) > p.limit
    rows = rows[: p.limit]
    return {"items": [render(r) for r in rows], "next_cursor": rows[-1].id if more and rows else None}


def not_found(what: str) -> HTTPException:
    return HTTPException(status_code=404, detail=f"no {what}")


def refuse_declared_size(request: Request, limit: int, what: str, setting: str) -> None:
    """413 before reading a body whose declared Content-Length is over ``limit`` bytes (400 for a
    malformed one); the streamed body is counted against the limit too, by the route."""
    declared = request.headers.get("content-length")
    if declared is None:
        return
    try:
        n = int(declared)
    except ValueError:
        raise HTTPException(400, "invalid Content-Length") from None
    if n > limit:
        raise HTTPException(413, f"the {what} is {n} bytes; this station accepts at most {limit} ({setting})")
