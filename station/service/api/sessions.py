"""Subject sessions, their captures and uploaded rotations, their scans."""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Any

import sqlalchemy as sa
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool

from station.service import events
from station.service.api.deps import (
    MAX_ID,
    IdPath,
    Operator,
    PageDep,
    StationDep,
    Viewer,
    not_found,
    paginate,
    refuse_declared_size,
)
from station.service.api.schemas import (SafeText, CaptureCreate, CaptureStarted, Page, RotationUploaded, ScanDetail, ScanOut, ScanReprocessed, SessionCreate,
                                         SessionDeleted, SessionDetail, SessionOut, SessionUpdate)  # fmt: skip
from station.service.booth import BoothBusy, BoothUnavailable, CaptureRefused
from station.service.jobs import artifact_dict, character_status, job_dict, plan_session, record_artifact, scan_dict
from station.service.models import Artifact, Calibration, Job, Scan, SubjectSession
from station.service.stages import PlanContext

router = APIRouter(tags=["sessions"])


def session_dict(s: SubjectSession) -> dict[str, Any]:
    return {"id": s.id, "name": s.name, "subject_ref": s.subject_ref, "notes": s.notes, "garments": s.garments, "state": s.state,
            "created_at": s.created_at.isoformat(), "updated_at": s.updated_at.isoformat()}  # fmt: skip


def scan_artifacts(db, settings, scan: Scan) -> dict[str, dict]:
    """kind -> artifact of a scan: its rotation and what each stage made from it (current parameters).

    For a garment layer, ``garment`` is the version under review (the approved one, else the
    newest correction of the extracted one), and ``segmentation`` names the same artifact: what
    ``GET .../layers/{layer}/segmentation`` shows."""
    ctx = PlanContext(db, scan, settings)
    out = {k: artifact_dict(a) for k, a in ctx.all().items()}
    if scan.layer >= 1:
        g = ctx.current_garment()
        if g is not None:
            out["garment"] = out["segmentation"] = artifact_dict(g)
    return out


def layers_summary(db, settings, session_id: int) -> list[dict[str, Any]]:
    """Per layer: the current scan (newest not failed, else newest), its artifacts, all versions,
    and (a garment layer in processing) the layers below whose approval it waits for."""
    scans = list(db.scalars(sa.select(Scan).where(Scan.session_id == session_id).order_by(Scan.layer, Scan.version)))
    out = []
    for layer in sorted({s.layer for s in scans}):
        mine = [s for s in scans if s.layer == layer]
        live = [s for s in mine if s.state != "failed"]
        cur = (live or mine)[-1]
        waiting: list[int] = []
        if (
            layer >= 1 and cur.state == "processing"
        ):  # a garment layer is extracted once the layers below it are approved
            ctx = PlanContext(db, cur, settings)
            waiting = [k for k in range(1, layer) if ctx.approved_garment(k) is None]
        out.append({
            "layer": layer, "garment": cur.garment, "state": cur.state, "scan": scan_dict(cur), "versions": [s.version for s in mine],
            "artifacts": scan_artifacts(db, settings, cur), "waiting_for_approval": waiting,
            "reopened": _reopened(db, cur) if layer >= 1 and cur.state in ("processing", "in_review") else None,
        })  # fmt: skip
    return out


def _reopened(db, scan: Scan) -> str | None:
    """The reason of the newest return of this scan from approved to processing
    (:func:`station.service.jobs.reopen_reason`, kept in its ``scan.processing`` event), or None."""
    from station.service.models import Event

    rows = db.scalars(
        sa.select(Event)
        .where(Event.session_id == scan.session_id, Event.type == "scan.processing")
        .order_by(Event.id.desc())
        .limit(50)
    )
    for ev in rows:
        d = ev.data or {}
        if d.get("id") == scan.id and d.get("reason"):
            return str(d["reason"])
    return None


def _session(db, session_id: int) -> SubjectSession:
    s = db.get(SubjectSession, session_id)
    if s is None:
        raise not_found(f"session {session_id}")
    return s


def _check_plan(st, garments: list[str] | None) -> None:
    """A plan the booth is known not to be able to scan is refused when it is made, not at the scan."""
    why = None if garments is None else st.booth.plan_refusal(garments)
    if why:
        raise HTTPException(422, f"garments: {why}")


@router.post(
    "/sessions",
    status_code=201,
    response_model=SessionOut,
    response_model_exclude_unset=True,
    summary="Create a subject session",
)
def create_session(body: SessionCreate, st: StationDep, caller: Operator) -> dict:
    _check_plan(st, body.garments)
    with st.db.write() as db:
        s = SubjectSession(name=body.name, subject_ref=body.subject_ref, notes=body.notes, garments=body.garments)
        db.add(s)
        db.flush()
        out = session_dict(s)
        events.publish(db, "session.created", out, s.id)
    return out


@router.get(
    "/sessions",
    response_model=Page[SessionOut],
    response_model_exclude_unset=True,
    summary="List sessions, newest first",
)
def list_sessions(
    st: StationDep, caller: Viewer, p: PageDep, state: Annotated[str | None, Query(pattern="^(open|closed)$")] = None
) -> dict:
    with st.db.read() as db:
        q = sa.select(SubjectSession)
        if state:
            q = q.where(SubjectSession.state == state)
        return paginate(db, q, SubjectSession.id, p, session_dict)


@router.get(
    "/sessions/{session_id}",
    response_model=SessionDetail,
    response_model_exclude_unset=True,
    summary="A session with its layers, scans and artifacts",
)
def get_session(session_id: IdPath, st: StationDep, caller: Viewer) -> dict:
    with st.db.read() as db:
        s = _session(db, session_id)
        status = character_status(db, st.settings, session_id)
        # A stale character is not offered as the session's character (the animation page, asset systems).
        current = status["artifact"] if status["state"] == "current" else None
        return {
            **session_dict(s),
            "layers": layers_summary(db, st.settings, session_id),
            "character": current,
            "character_status": status,
        }


@router.patch(
    "/sessions/{session_id}",
    response_model=SessionOut,
    response_model_exclude_unset=True,
    summary="Rename, annotate, plan garments, close or reopen a session",
)
def update_session(session_id: IdPath, body: SessionUpdate, st: StationDep, caller: Operator) -> dict:
    _check_plan(st, body.garments)
    with st.db.write() as db:
        s = _session(db, session_id)
        for k, v in body.model_dump(exclude_unset=True).items():
            if v is None and k in ("name", "notes", "garments", "state"):
                raise HTTPException(422, f"{k} cannot be null")
            setattr(s, k, v)
        db.flush()
        out = session_dict(s)
        events.publish(db, "session.updated", out, s.id)
    return out


@router.delete(
    "/sessions/{session_id}",
    response_model=SessionDeleted,
    response_model_exclude_unset=True,
    summary="Delete a subject: the session, its scans, jobs, events, and every artifact file only it used",
)
def delete_session(session_id: IdPath, st: StationDep, caller: Operator) -> dict:
    """Scans of people are personal data.  Running jobs are cancelled first (their workers discard
    what they were making); a capture running for the session must be aborted first (409).  The
    audit log keeps who deleted which session, not its content."""
    import shutil

    from station.service.jobs import cancel
    from station.service.models import Event

    cur = st.booth.status()["current"]
    if cur and cur.get("session_id") == session_id:
        raise HTTPException(409, "a capture is running for this session: abort it first (POST /api/v1/devices/abort)")
    with st.db.write() as db:
        _session(db, session_id)
        for j in db.scalars(sa.select(Job).where(Job.session_id == session_id, Job.state.in_(("queued", "running")))):
            if j.kind != "capture":
                cancel(db, j, caller.actor)
        paths = set(db.scalars(sa.select(Artifact.path).where(Artifact.session_id == session_id)))
        n_artifacts = db.scalar(
            sa.select(sa.func.count()).select_from(Artifact).where(Artifact.session_id == session_id)
        )
        db.execute(sa.delete(Event).where(Event.session_id == session_id))
        db.execute(sa.delete(Job).where(Job.session_id == session_id))
        db.execute(sa.delete(Artifact).where(Artifact.session_id == session_id))
        db.execute(sa.delete(Scan).where(Scan.session_id == session_id))
        db.execute(sa.delete(SubjectSession).where(SubjectSession.id == session_id))
        still_used = set(db.scalars(sa.select(Artifact.path).where(Artifact.path.in_(paths)))) if paths else set()
        events.publish(db, "session.deleted", {"id": session_id, "by": caller.actor}, None)
    # A live fusion still finishing one of its Scans holds a spool of the subject's frames: gone too.
    st.booth.discard_session(session_id)
    removed = 0
    for rel in sorted(paths - still_used):  # identical content of another session stays
        shutil.rmtree(st.store.folder(rel), ignore_errors=True)
        removed += 1
    return {
        "deleted": session_id,
        "artifacts": n_artifacts,
        "folders_removed": removed,
        "folders_kept_shared": len(paths & still_used),
    }


@router.post(
    "/sessions/{session_id}/captures",
    status_code=202,
    response_model=CaptureStarted,
    response_model_exclude_unset=True,
    summary="Capture a layer on the booth (one rotation); processing follows",
)
def start_capture(session_id: IdPath, body: CaptureCreate, st: StationDep, caller: Operator) -> dict:
    try:
        scan, job = st.booth.start_capture(session_id, body.layer, body.garment, body.seconds, caller.actor)
    except LookupError as e:
        raise HTTPException(404, str(e)) from None
    except BoothBusy as e:
        raise HTTPException(409, str(e)) from None
    except BoothUnavailable as e:
        raise HTTPException(503, str(e)) from None
    except CaptureRefused as e:
        raise HTTPException(e.status, str(e)) from None
    return {"scan": scan, "job": job}


@router.post(
    "/sessions/{session_id}/rotations",
    status_code=201,
    response_model=RotationUploaded,
    response_model_exclude_unset=True,
    summary="Upload a rotation (zip or tar of a station capture folder or a plain folder) as a new scan of a layer",
    openapi_extra={"requestBody": {"required": True, "content": {"application/zip": {"schema": {"type": "string", "format": "binary"}},
                                                                 "application/x-tar": {"schema": {"type": "string", "format": "binary"}}}}},
)  # fmt: skip
async def upload_rotation(session_id: IdPath, request: Request, st: StationDep, caller: Operator,
                          layer: Annotated[int, Query(ge=0, le=20)], garment: Annotated[str | None, Query(max_length=64), SafeText] = None) -> dict:  # fmt: skip
    """Refused before the body is read: over ``max_upload_bytes`` (413), more than
    ``max_concurrent_uploads`` at once (429), or less free space than the upload needs plus
    ``min_free_bytes`` (507).  Once unpacked: over ``max_unpacked_bytes``, or frames the fusion
    could not read (a depth PNG of the wrong bit depth or size, judged from its header; non-finite
    intrinsics): 422."""
    limit = st.settings.max_upload_bytes
    refuse_declared_size(request, limit, "upload", "max_upload_bytes")
    with upload_slot(st):
        declared = int(request.headers.get("content-length") or 0)
        await run_in_threadpool(_check_free, st, declared)
        await run_in_threadpool(_check_session_open, st, session_id, layer)
        staging = await run_in_threadpool(st.store.staging, f"upload-s{session_id}")
        archive = staging / "upload.bin"
        size = 0
        try:
            with open(archive, "wb") as fh:
                async for chunk in request.stream():
                    size += len(chunk)
                    if size > limit:
                        raise HTTPException(413, f"the upload exceeds {limit} bytes (max_upload_bytes)")
                    fh.write(chunk)
            if size == 0:
                raise HTTPException(422, "empty upload: send the archive as the request body")
            return await run_in_threadpool(
                _ingest_upload, st, session_id, layer, garment, staging, archive, caller.actor
            )
        finally:
            await run_in_threadpool(_remove, staging)


class upload_slot:
    """One of the station's ``max_concurrent_uploads`` (429 with Retry-After when none is free)."""

    def __init__(self, st):
        self.slots = getattr(st, "upload_slots", None)
        self.n = st.settings.max_concurrent_uploads

    def __enter__(self):
        if self.slots is not None and not self.slots.acquire(blocking=False):
            raise HTTPException(
                429,
                f"{self.n} uploads are being received already (max_concurrent_uploads): try again shortly",
                headers={"Retry-After": "5"},
            )
        return self

    def __exit__(self, *exc):
        if self.slots is not None:
            self.slots.release()
        return False


def _check_free(st, need: int) -> None:
    """507 when writing ``need`` more bytes would leave the store less than ``min_free_bytes``."""
    from station.service.uploads import free_bytes

    free = free_bytes(st.store.staging_root)
    if free - need < st.settings.min_free_bytes:
        raise HTTPException(
            507,
            f"not enough free space for this upload: {free // 2**20} MiB free, {need // 2**20} MiB needed and {st.settings.min_free_bytes // 2**20} MiB kept free (min_free_bytes)",
        )


def _remove(path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)


def _check_session_open(st, session_id: IdPath, layer: int) -> None:
    with st.db.read() as db:
        s = _session(db, session_id)
        if s.state != "open":
            raise HTTPException(409, f"session {session_id} is {s.state}: reopen it to add scans")
        _check_layer_order(db, session_id, layer)


def _check_layer_order(db, session_id: IdPath, layer: int) -> None:
    top = db.scalar(sa.select(sa.func.max(Scan.layer)).where(Scan.session_id == session_id, Scan.state != "failed"))
    highest = -1 if top is None else top
    if layer > highest + 1:
        raise HTTPException(
            409, f"add layer {highest + 1} first: layers come in order (0 = naked, then one more garment each time)"
        )


def _room(st) -> int:
    """Bytes an upload may still write before the store's file system is down to min_free_bytes."""
    from station.service.uploads import free_bytes

    return max(0, free_bytes(st.store.staging_root) - st.settings.min_free_bytes)


def _active_calibration_doc(st) -> dict | None:
    """The active axis calibration document, or None."""
    with st.db.read() as db:
        row = db.scalar(
            sa.select(Calibration).where(Calibration.active.is_(True)).order_by(Calibration.id.desc()).limit(1)
        )
        return None if row is None else dict(row.doc)


def _ingest_upload(st, session_id: IdPath, layer: int, garment: str | None, staging, archive, actor: str) -> dict:
    from pipeline.formats.calibration import calibration_from_document
    from pipeline.formats.rotation import RotationError, read_rotation
    from station.service.uploads import ArchiveError, unpack

    from station.service.uploads import check_rotation_files, declared_size

    folder = staging / "rotation"
    unpacked = declared_size(archive)
    if unpacked is not None:
        if unpacked > st.settings.max_unpacked_bytes:
            raise HTTPException(
                422,
                f"the archive unpacks to {unpacked} bytes; this station accepts at most {st.settings.max_unpacked_bytes} (max_unpacked_bytes)",
            )
        _check_free(st, unpacked)
    try:
        unpack(archive, folder, min(st.settings.max_unpacked_bytes, _room(st)))
    except ArchiveError as e:
        raise HTTPException(422, str(e)) from None
    archive.unlink(missing_ok=True)
    axis = None  # the station's calibration, for a rotation that carries no camera pose of its own
    try:
        try:
            rot = read_rotation(folder)
        except RotationError:
            axis = _active_calibration_doc(st)
            if axis is None:
                raise
            rot = read_rotation(folder, axis=calibration_from_document(axis))
        frames = len(rot)
    except RotationError as e:
        hint = (
            ""
            if axis is not None
            else "; this station has no active axis calibration to take the camera pose from (run one at the booth or POST it to /api/v1/calibrations)"
        )
        raise HTTPException(422, f"not a readable rotation: {str(e).replace(str(folder), 'upload')}{hint}") from None
    try:
        check_rotation_files(rot)
    except ValueError as e:
        raise HTTPException(422, f"not a usable rotation: {e}") from None
    stored = st.store.ingest(folder, "rotation")
    with st.db.write() as db:
        s = _session(db, session_id)
        _check_layer_order(db, session_id, layer)
        if garment is None and 1 <= layer <= len(s.garments):
            garment = s.garments[layer - 1]
        version = (
            db.scalar(sa.select(sa.func.max(Scan.version)).where(Scan.session_id == session_id, Scan.layer == layer))
            or 0
        ) + 1
        capture = {"frames": frames, "by": actor} | ({"axis": axis} if axis is not None else {})
        scan = Scan(
            session_id=session_id,
            layer=layer,
            version=version,
            garment=garment,
            source="upload",
            state="processing",
            capture=capture,
        )
        db.add(scan)
        db.flush()
        key = hashlib.sha256(f"upload:{scan.id}".encode()).hexdigest()
        art, _ = record_artifact(db, session_id=session_id, scan_id=scan.id, layer=layer, kind="rotation", stored=stored, inputs_key=key,
                                 meta={"source": "upload", "frames": frames}, job_id=None)  # fmt: skip
        events.publish(db, "scan.processing", scan_dict(scan), session_id)
        new = plan_session(db, st.settings, session_id)
        jobs = [job_dict(db.get(Job, j)) for j in new]
        out = {"scan": scan_dict(scan), "artifact": artifact_dict(art), "jobs": jobs}
    for j in new:
        st.queue.enqueue(j)
    return out


@router.get(
    "/sessions/{session_id}/scans",
    response_model=Page[ScanOut],
    response_model_exclude_unset=True,
    summary="Scans of a session, newest first",
)
def list_scans(
    session_id: IdPath,
    st: StationDep,
    caller: Viewer,
    p: PageDep,
    layer: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None,
) -> dict:
    with st.db.read() as db:
        _session(db, session_id)
        q = sa.select(Scan).where(Scan.session_id == session_id)
        if layer is not None:
            q = q.where(Scan.layer == layer)
        return paginate(db, q, Scan.id, p, scan_dict)


@router.get(
    "/scans/{scan_id}",
    response_model=ScanDetail,
    response_model_exclude_unset=True,
    summary="A scan with its jobs and artifacts",
    tags=["scans"],
)
def get_scan(scan_id: IdPath, st: StationDep, caller: Viewer) -> dict:
    with st.db.read() as db:
        s = db.get(Scan, scan_id)
        if s is None:
            raise not_found(f"scan {scan_id}")
        jobs = db.scalars(sa.select(Job).where(Job.scan_id == scan_id).order_by(Job.id))
        return {**scan_dict(s), "jobs": [job_dict(j) for j in jobs], "artifacts": scan_artifacts(db, st.settings, s)}


@router.post(
    "/scans/{scan_id}/reprocess",
    status_code=202,
    response_model=ScanReprocessed,
    response_model_exclude_unset=True,
    summary="Run the scan's stages again (same inputs give the same artifact versions)",
    tags=["scans"],
)
def reprocess_scan(scan_id: IdPath, st: StationDep, caller: Operator) -> dict:
    with st.db.write() as db:
        s = db.get(Scan, scan_id)
        if s is None:
            raise not_found(f"scan {scan_id}")
        if s.state == "capturing":
            raise HTTPException(409, "the scan is still being captured")
        has_rotation = db.scalar(sa.select(Artifact.id).where(Artifact.scan_id == scan_id, Artifact.kind == "rotation"))
        if has_rotation is None:
            raise HTTPException(409, "the scan has no rotation (its capture failed): capture the layer again")
        if s.state == "failed":
            s.state, s.failure_reason = "processing", None
            events.publish(db, "scan.processing", scan_dict(s), s.session_id)
        new = plan_session(db, st.settings, s.session_id, force_scan_id=scan_id)
        jobs = [job_dict(db.get(Job, j)) for j in new]
        out = {"scan": scan_dict(s), "jobs": jobs}
    for j in new:
        st.queue.enqueue(j)
    return out


def dumps(d: Any) -> str:
    return json.dumps(d, separators=(",", ":"))
