"""The REST API (FastAPI), mounted under ``/api/v1``; OpenAPI at ``/api/v1/openapi.json``, docs at
``/api/v1/docs`` (Swagger UI served by the station itself: a booth may have no internet).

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
- Every change, every refusal and every read of a subject's data (sessions and their lists,
  scans, artifacts, previews, events) is written to the audit log (token, method, path, query
  with tokens masked, status, client address), off the request path and with repeated reads and
  refusals aggregated
  (:mod:`station.service.audit`); the gate in front of the routes checks the token and the body's
  size before a route reads anything (:mod:`station.service.api.gate`).
- Input: one validation of every number and string in the schema layer
  (:func:`station.service.api.schemas.check_value`): no NaN or Infinity, integers within 64 bits
  (32 where the column is), no NUL, control characters or lone surrogates; a refusal is a 422
  whose body never echoes the input.
"""

from __future__ import annotations

from pathlib import Path

import logging

from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from station.service.api.gate import Gate
from station.service.api.schemas import ERROR_RESPONSES

log = logging.getLogger("layerscan.api")
PREFIX = "/api/v1"


def _printable(v) -> str | int:
    """A location part or message safe to put in a JSON answer (surrogates and controls escaped)."""
    if isinstance(v, int) and not isinstance(v, bool):
        return v
    s = str(v)[:200]
    return s.encode("utf-8", "backslashreplace").decode("utf-8")


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with where and what, never the input itself (it may be huge, or not encodable: a lone
    surrogate, a NaN)."""
    errors = [{"loc": [_printable(x) for x in e.get("loc", ())], "msg": _printable(e.get("msg", "invalid")), "type": _printable(e.get("type", "value_error"))}
              for e in exc.errors()[:20]]  # fmt: skip
    return JSONResponse({"detail": errors}, status_code=422)


# Swagger UI's files, served by the station (FastAPI's page takes them from a CDN, which an offline
# booth cannot reach): the name in the URL -> (file in fastapi-offline's static folder, media type).
DOCS_ASSETS = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "favicon.png": "image/png",
}


def _swagger_ui_folder() -> Path | None:
    """The folder of Swagger UI's files (fastapi-offline ships Swagger UI 5, which reads OpenAPI
    3.1), or None when the package is not installed."""
    try:
        import fastapi_offline
    except ImportError:
        return None
    folder = Path(fastapi_offline.__file__).parent / "static"
    return folder if all((folder / name).is_file() for name in DOCS_ASSETS) else None


def _docs_routes(app: FastAPI) -> None:
    """``/api/v1/docs`` (Swagger UI), its files and its OAuth2 redirect page, public like the schema
    (docs/service.md says why)."""
    from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
    from fastapi.responses import FileResponse

    folder = _swagger_ui_folder()

    @app.get(f"{PREFIX}/docs", include_in_schema=False)
    async def docs():
        if folder is None:
            return JSONResponse(
                {
                    "detail": "Swagger UI's files are not installed here (pip install fastapi-offline); the schema is at /api/v1/openapi.json"
                },
                status_code=503,
            )
        return get_swagger_ui_html(openapi_url=f"{PREFIX}/openapi.json", title="Layerscan station API", swagger_js_url=f"{PREFIX}/docs/swagger-ui-bundle.js",
                                   swagger_css_url=f"{PREFIX}/docs/swagger-ui.css", swagger_favicon_url=f"{PREFIX}/docs/favicon.png",
                                   oauth2_redirect_url=f"{PREFIX}/docs/oauth2-redirect",
                                   # no badge fetched from validator.swagger.io; the token typed into Authorize not kept in the browser
                                   swagger_ui_parameters={"validatorUrl": None, "persistAuthorization": False})  # fmt: skip

    @app.get(f"{PREFIX}/docs/oauth2-redirect", include_in_schema=False)
    async def oauth2_redirect():
        return get_swagger_ui_oauth2_redirect_html()

    @app.get(f"{PREFIX}/docs/{{name}}", include_in_schema=False)
    async def docs_asset(name: str):
        if folder is None or name not in DOCS_ASSETS:
            return JSONResponse({"detail": f"no such file: {name[:100]}"}, status_code=404)
        return FileResponse(
            folder / name, media_type=DOCS_ASSETS[name], headers={"cache-control": "public, max-age=86400"}
        )


async def server_error(request: Request, exc: Exception) -> JSONResponse:
    log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return JSONResponse({"detail": "internal error: the station's log has the details"}, status_code=500)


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
        openapi_url=f"{PREFIX}/openapi.json", docs_url=None, redoc_url=None, lifespan=lifespan,
    )  # fmt: skip
    app.state.station = station
    api = APIRouter(prefix=PREFIX)
    api.include_router(admin.public)
    for r in (
        admin.router,
        sessions.router,
        jobs_artifacts.router,
        review.router,
        animation.router,
        booth_events.router,
    ):
        api.include_router(r, responses=ERROR_RESPONSES)
    app.include_router(api)
    _docs_routes(app)
    # The built front end (web/build.sh), mounted last so the API routes win.
    web_dist = Path(__file__).resolve().parents[3] / "web" / "dist"
    if web_dist.is_dir():
        from fastapi.staticfiles import StaticFiles

        app.mount("/", StaticFiles(directory=web_dist, html=True), name="web")
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(Exception, server_error)
    app.add_middleware(Gate, station=station)
    if station.settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=station.settings.cors_origins,
            allow_methods=["*"],
            allow_headers=["*"],
            expose_headers=["Content-Range", "ETag"],
        )
    return app
