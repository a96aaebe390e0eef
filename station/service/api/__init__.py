"""The REST API (FastAPI), mounted under ``/api/v1``; OpenAPI at ``/api/v1/openapi.json``, docs at
``/api/v1/docs``.

Conventions:

- Authentication: ``Authorization: Bearer lsk_...`` on every route but ``/api/v1/health``; roles
  asset, reviewer, operator, admin (:mod:`station.service.auth`); ``GET /api/v1/me`` says whose
  token it is.  401 for a missing or bad token, 403
  for a missing role.
- Errors: ``{"detail": "what went wrong and what to do"}`` with 400 (malformed), 401, 403, 404,
  409 (the state forbids it: the booth is busy, the session is closed, a lower layer is missing),
  413 (upload too large), 416 (range), 422 (validation), 503 (no devices, database or queue away).
- Lists: ``{"items": [...], "next_cursor": N | null}``, newest first; pass ``cursor=N`` for the next
  page and ``limit`` (1-500, default 50).
- Long operations answer 202 with the job to follow (``GET /api/v1/jobs/{id}``, or the events).
- Every request that changes something, every read of a subject's data (a session, a scan, an
  artifact or its files: who viewed or downloaded what), and every refused request (401/403) is
  written to the audit log with the token, method, path, status and client address.
"""

from __future__ import annotations

from pathlib import Path

import logging
import re

from fastapi import APIRouter, FastAPI
from fastapi.middleware.cors import CORSMiddleware
from starlette.concurrency import run_in_threadpool

from station.service.models import AuditEntry
from station.service.api.schemas import ERROR_RESPONSES

log = logging.getLogger("layerscan.api")
PREFIX = "/api/v1"
# Reads of a subject's data (a session, its scans, artifacts and their files) are audited too.
_PERSONAL = re.compile(r"^/api/v1/(sessions/\d+|scans/\d+|artifacts/\d+)")


class AuditMiddleware:
    """Writes an audit entry for every non-read request and every 401/403 (pure ASGI, so streaming
    responses pass through untouched)."""

    def __init__(self, app, station):
        self.app = app
        self.station = station

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        status = {"code": 500}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            method = scope.get("method", "")
            code = status["code"]
            path = scope.get("path", "")
            if method not in ("GET", "HEAD", "OPTIONS") or code in (401, 403) or (method == "GET" and _PERSONAL.match(path)):
                state = scope.get("state") or {}
                client = scope.get("client")
                entry = dict(token_id=state.get("audit_token_id"), actor=state.get("audit_actor", "anonymous"), action=method,
                             target=scope.get("path", "")[:500], status=code, client=f"{client[0]}:{client[1]}" if client else "",
                             detail={"query": scope.get("query_string", b"").decode("latin-1")[:500]} if scope.get("query_string") else {})  # fmt: skip
                try:
                    await run_in_threadpool(self._write, entry)
                except Exception:
                    log.exception("writing the audit log")

    def _write(self, entry: dict) -> None:
        with self.station.db.write() as s:
            s.add(AuditEntry(**entry))


def create_app(station, manage: bool = False) -> FastAPI:
    """The API for ``station`` (a :class:`station.service.daemon.Station`).

    ``manage``: start and stop the station with the app (lifespan); ``station serve`` starts it
    itself, before uvicorn binds.
    """
    import contextlib

    from station.service.api import admin, animation, booth_events, jobs_artifacts, review, sessions

    @contextlib.asynccontextmanager
    async def lifespan(app):
        if manage:
            await run_in_threadpool(station.start)
        try:
            yield
        finally:
            if manage:
                await run_in_threadpool(station.stop)

    app = FastAPI(
        title="Layerscan station",
        version="1",
        description="The capture station's API: subject sessions scanned layer by layer, the jobs that process them, their artifacts, the booth's devices.",
        openapi_url=f"{PREFIX}/openapi.json", docs_url=f"{PREFIX}/docs", redoc_url=None, lifespan=lifespan,
    )  # fmt: skip
    app.state.station = station
    api = APIRouter(prefix=PREFIX)
    api.include_router(admin.public)
    for r in (admin.router, sessions.router, jobs_artifacts.router, review.router, animation.router, booth_events.router):
        api.include_router(r, responses=ERROR_RESPONSES)
    app.include_router(api)
    # The built front end (web/build.sh), mounted last so the API routes win.
    web_dist = Path(__file__).resolve().parents[3] / "web" / "dist"
    if web_dist.is_dir():
        from fastapi.staticfiles import StaticFiles

        app.mount("/", StaticFiles(directory=web_dist, html=True), name="web")
    app.add_middleware(AuditMiddleware, station=station)
    if station.settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=station.settings.cors_origins, allow_methods=["*"], allow_headers=["*"], expose_headers=["Content-Range", "ETag"])
    return app
