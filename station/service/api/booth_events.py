"""Devices, calibration, events (SSE and a JSON log)."""

from __future__ import annotations

import asyncio
import json
from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, Header, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response, StreamingResponse

from station.service import events
from station.service.api.deps import MAX_ID, Operator, PageDep, StationDep, Viewer, ViewerOrQuery, not_found, paginate
from station.service.api.schemas import (
    SafeText,
    Aborted,
    CalibrationOut,
    CalibrationStarted,
    CalibrationUpload,
    DevicesOut,
    EventOut,
    EVENT_STREAM,
    Page,
    binary_content,
)
from station.service.booth import BoothBusy, BoothUnavailable, CaptureRefused, activate_calibration, calibration_dict
from station.service.models import Calibration, Event

router = APIRouter()


@router.get(
    "/devices",
    response_model=DevicesOut,
    response_model_exclude_unset=True,
    summary="The booth's camera and turntable, and what runs on them",
    tags=["devices"],
)
async def devices(st: StationDep, caller: Viewer) -> dict:  # in memory: no thread hand-off
    from station.calibrate import ANGLES_DEG

    return {**st.booth.status(), "calibration_angles_deg": list(ANGLES_DEG)}


@router.get("/devices/preview/depth", summary="The newest depth frame of the running capture, as a PNG (near is bright, no depth black)", tags=["devices"],
            response_class=Response, responses={200: {"content": binary_content("image/png")}, 204: {"description": "Nothing to show: no capture is running, or no frame yet"}})  # fmt: skip
def preview_depth(st: StationDep, caller: Viewer) -> Response:
    # 204 rather than 404: "nothing yet" is the normal state between captures and before the first
    # frame, which a client polling the preview should not have to treat (or log) as an error.
    png = st.booth.preview_depth()
    if png is None:
        return Response(status_code=204, headers={"Cache-Control": "no-store"})
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})


@router.get("/devices/preview/mesh", summary="The running capture's growing partial surface (depth-frame surfaces in the subject's frame), as binary PLY", tags=["devices"],
            response_class=Response, responses={200: {"content": binary_content("application/octet-stream"), "description": "Binary PLY"}, 204: {"description": "Nothing to show: no capture is running, or no frame yet"}})  # fmt: skip
def preview_mesh(st: StationDep, caller: Viewer) -> Response:
    """The fusion runs after the capture (a job), so while the platter turns this is the union of
    the surfaces of one depth frame every 30 degrees and the newest one; the ETag changes with
    each new frame."""
    got = st.booth.preview_mesh()
    if got is None:
        return Response(status_code=204, headers={"Cache-Control": "no-store"})
    tag, data = got
    return Response(
        data, media_type="application/octet-stream", headers={"ETag": f'"{tag}"', "Cache-Control": "no-store"}
    )


@router.post(
    "/devices/abort",
    response_model=Aborted,
    response_model_exclude_unset=True,
    summary="Stop the platter now; the running capture or calibration fails",
    tags=["devices"],
)
def abort(st: StationDep, caller: Operator) -> dict:
    try:
        return {"aborted": st.booth.abort(caller.actor)}
    except CaptureRefused as e:
        raise HTTPException(409, str(e)) from None


@router.get(
    "/calibrations",
    response_model=Page[CalibrationOut],
    response_model_exclude_unset=True,
    summary="Axis calibrations, newest first",
    tags=["calibration"],
)
def list_calibrations(st: StationDep, caller: Viewer, p: PageDep) -> dict:
    with st.db.read() as db:
        return paginate(db, sa.select(Calibration), Calibration.id, p, calibration_dict)


@router.get(
    "/calibrations/current",
    response_model=CalibrationOut,
    response_model_exclude_unset=True,
    summary="The active axis calibration",
    tags=["calibration"],
)
def current_calibration(st: StationDep, caller: Viewer) -> dict:
    with st.db.read() as db:
        c = db.scalar(
            sa.select(Calibration).where(Calibration.active.is_(True)).order_by(Calibration.id.desc()).limit(1)
        )
        if c is None:
            raise not_found("active calibration: run one (POST /api/v1/calibrations/run) or upload one")
        return calibration_dict(c)


@router.post(
    "/calibrations",
    status_code=201,
    response_model=CalibrationOut,
    response_model_exclude_unset=True,
    summary="Upload a calibration (station calibrate's JSON) and make it active",
    tags=["calibration"],
)
def upload_calibration(body: CalibrationUpload, st: StationDep, caller: Operator) -> dict:
    with st.db.write() as db:
        try:
            return calibration_dict(activate_calibration(db, body.model_dump(), "upload", caller.actor))
        except ValueError as e:
            raise HTTPException(422, str(e)) from None


@router.post(
    "/calibrations/run",
    status_code=202,
    response_model=CalibrationStarted,
    response_model_exclude_unset=True,
    summary="Calibrate the turntable axis with the ChArUco board on the platter",
    tags=["calibration"],
)
def run_calibration(st: StationDep, caller: Operator) -> dict:
    try:
        return {"job": st.booth.start_calibration(caller.actor)}
    except BoothBusy as e:
        raise HTTPException(409, str(e)) from None
    except BoothUnavailable as e:
        raise HTTPException(503, str(e)) from None


@router.get(
    "/events/log",
    response_model=Page[EventOut],
    response_model_exclude_unset=True,
    summary="Events as JSON, newest first",
    tags=["events"],
)
def event_log(st: StationDep, caller: Viewer, p: PageDep, session_id: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None,
              type: Annotated[str | None, Query(max_length=64, description="A type prefix: job., scan.ready, ..."), SafeText] = None) -> dict:  # fmt: skip
    with st.db.read() as db:
        q = sa.select(Event)
        if session_id is not None:
            q = q.where(Event.session_id == session_id)
        if type:
            q = q.where(Event.type.startswith(type))
        return paginate(db, q, Event.id, p, events.as_dict)


@router.get("/events", summary="Server-sent events: everything that happens, live (resume with Last-Event-ID)", tags=["events"],
            response_class=StreamingResponse, responses={200: {"content": EVENT_STREAM}})  # fmt: skip
async def event_stream(request: Request, st: StationDep, caller: ViewerOrQuery,
                       session_id: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None,
                       types: Annotated[str | None, Query(max_length=500, description="Comma-separated type prefixes."), SafeText] = None,
                       after: Annotated[int | None, Query(ge=0, le=MAX_ID, description="Start after this event id (default: now; Last-Event-ID wins).")] = None,
                       last_event_id: Annotated[str | None, Header(include_in_schema=False)] = None,
                       max_seconds: Annotated[float | None, Query(gt=0, le=86400, description="Close the stream after this long.")] = None):  # fmt: skip
    prefixes = [t.strip() for t in types.split(",") if t.strip()] if types else None
    if last_event_id is not None:
        v = last_event_id.strip()
        if not (v.isascii() and v.isdigit() and len(v) <= 10 and int(v) <= MAX_ID):
            raise HTTPException(400, f"Last-Event-ID must be an event id (0 to {MAX_ID})")
        after = int(v)
    if after is None:
        with st.db.read() as db:
            after = events.last_id(db)
    start = after

    async def stream():
        cursor = start
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        last_send = t0
        yield "retry: 2000\n\n"
        while True:
            if await request.is_disconnected():
                return
            now = loop.time()
            if max_seconds is not None and now - t0 > max_seconds:
                return
            batch = await run_in_threadpool(_fetch, st, cursor, session_id, prefixes)
            for ev in batch:
                cursor = ev["id"]
                yield f"id: {ev['id']}\nevent: {ev['type']}\ndata: {json.dumps(ev, separators=(',', ':'))}\n\n"
                last_send = now
            if not batch:
                if now - last_send > 15:
                    yield ": keep-alive\n\n"
                    last_send = now
                await asyncio.sleep(0.1)

    return StreamingResponse(
        stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    )


def _fetch(st, cursor: int, session_id: int | None, prefixes: list[str] | None) -> list[dict]:
    with st.db.read() as db:
        return [events.as_dict(e) for e in events.after(db, cursor, 200, session_id, prefixes)]
