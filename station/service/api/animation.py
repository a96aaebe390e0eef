"""Animation of a session's dressed character: the motion clips on offer, BVH uploads, the
``animate`` job and its artifacts.

- ``GET /sessions/{id}/clips``: the station's clip library (the ``mocap_dir`` setting) and the
  clips uploaded to the session.
- ``POST /sessions/{id}/clips?name=walk.bvh`` (operator): upload a BVH (the request body); it
  must parse and drive the body model's skeleton, else 422 with the parser's message.
- ``POST /sessions/{id}/animations`` (operator) ``{clip, modes, seconds, weights}``: queue the
  ``animate`` job on the session's newest dressed character (409 while there is none; 404 for a
  clip that is not on offer).  Same character, clip and parameters: the same job while it runs,
  and the same artifact once made (the job completes as ``reused``).
- ``GET /sessions/{id}/animations``: the animation artifacts (kind ``animation``), newest first;
  each holds ``MODE/animation.glb`` (+ ``animation.json``, ``animation.npz``) per mode, fetched
  with ``GET /artifacts/{id}/files/MODE/animation.glb``.
"""

from __future__ import annotations

from typing import Annotated, Any

import sqlalchemy as sa
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool

from station.service import events
from station.service.api.deps import (
    IdPath,
    Operator,
    PageDep,
    StationDep,
    Viewer,
    not_found,
    paginate,
    refuse_declared_size,
)
from station.service.api.jobs_artifacts import artifact_out
from station.service.api.review import newest_character, no_character_reason
from station.service.api.schemas import AnimationCreate, AnimationStarted, ArtifactOut, ClipOut, Page
from station.service.clips import (
    NAME_PATTERN,
    UPLOAD_PREFIX,
    ClipError,
    clip_out,
    describe_bytes,
    library,
    library_file,
    session_uploads,
    store_clip,
)
from station.service.db import utcnow
from station.service.jobs import ACTIVE, artifact_dict, character_status, job_dict
from station.service.models import Artifact, Job, SubjectSession
from station.service.stages import ANIMATE, ANIMATION_MODES, inputs_key

router = APIRouter(tags=["animation"])
ANIMATION_FPS = 30.0  # animation and simulation rate of the bakes (pipeline.animation.SimSettings' default)


def _session(db, session_id: int) -> SubjectSession:
    s = db.get(SubjectSession, session_id)
    if s is None:
        raise not_found(f"session {session_id}")
    return s


@router.get(
    "/sessions/{session_id}/clips",
    response_model=Page[ClipOut],
    summary="Motion clips to animate the session's character with: the station's library and the session's uploads",
)
def list_clips(session_id: IdPath, st: StationDep, caller: Viewer) -> dict:
    with st.db.read() as db:
        _session(db, session_id)
        uploads = [clip_out(a) for a in session_uploads(db, session_id)]
    return {"items": library(st.settings.mocap_dir) + uploads, "next_cursor": None}


@router.post(
    "/sessions/{session_id}/clips",
    status_code=201,
    response_model=ClipOut,
    summary="Upload a BVH motion clip to the session (the request body); refused with the parser's message when it cannot drive the body",
    openapi_extra={"requestBody": {"required": True, "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}},
)  # fmt: skip
async def upload_clip(session_id: IdPath, request: Request, st: StationDep, caller: Operator,
                      name: Annotated[str, Query(pattern=NAME_PATTERN, description="The clip's name (its file name).")] = "upload.bvh") -> dict:  # fmt: skip
    from station.service.api.sessions import upload_slot

    limit = st.settings.max_clip_bytes
    refuse_declared_size(request, limit, "clip", "max_clip_bytes")
    with upload_slot(st):
        await run_in_threadpool(_check_session, st, session_id)
        chunks, size = [], 0
        async for chunk in request.stream():  # a BVH is text of a few MB: held in memory, capped
            size += len(chunk)
            if size > limit:
                raise HTTPException(413, f"the clip exceeds {limit} bytes (max_clip_bytes)")
            chunks.append(chunk)
        data = b"".join(chunks)
        if not data:
            raise HTTPException(422, "empty upload: send the BVH file as the request body")
        return await run_in_threadpool(_store_upload, st, session_id, name, data, caller.actor)


def _check_session(st, session_id: int) -> None:
    with st.db.read() as db:
        _session(db, session_id)


def _store_upload(st, session_id: int, name: str, data: bytes, actor: str) -> dict:
    try:
        doc = describe_bytes(
            data, name, check_humanoid=True
        )  # parse and retarget: a clip that cannot drive the body is refused now, not in a job
    except ClipError as e:
        raise HTTPException(422, f"not a usable motion clip: {e}") from None
    with st.db.write() as db:
        _session(db, session_id)
        a = store_clip(db, st.store, session_id, data, {"name": name, "source": "upload", "by": actor, **doc})
        return clip_out(a)


def _resolve_clip(db, st, session_id: int, clip_id: str) -> tuple[dict[str, Any], Any]:
    """(ClipOut of the clip, its artifact or the library file's path).  404 for a clip not on offer,
    422 for a library file the parser refuses."""
    if clip_id.startswith(UPLOAD_PREFIX):
        a = db.get(Artifact, int(clip_id[len(UPLOAD_PREFIX) :]))
        if a is None or a.kind != "clip" or a.session_id != session_id or (a.meta or {}).get("source") != "upload":
            raise not_found(
                f"clip {clip_id} in session {session_id}: upload it first (POST /api/v1/sessions/{session_id}/clips)"
            )
        return clip_out(a), a
    path = library_file(st.settings.mocap_dir, clip_id)
    if path is None:
        names = [c["id"] for c in library(st.settings.mocap_dir)]
        offer = (
            f"the library has {', '.join(names)}"
            if names
            else "the station's clip library (mocap_dir) is empty or missing"
        )
        raise not_found(f"clip {clip_id!r}: {offer}; or upload one (POST /api/v1/sessions/{session_id}/clips)")
    doc = next(c for c in library(st.settings.mocap_dir) if c["id"] == path.name)
    if doc["error"]:
        raise HTTPException(422, f"clip {clip_id!r} cannot be used: {doc['error']}")
    return doc, path


@router.post("/sessions/{session_id}/animations", status_code=202, response_model=AnimationStarted,
             summary="Animate the session's dressed character with a clip, in one or more modes (follow the job; its artifact holds one glTF per mode)")  # fmt: skip
def start_animation(session_id: IdPath, body: AnimationCreate, st: StationDep, caller: Operator) -> dict:
    s = st.settings
    if body.seconds is not None and body.seconds > s.animation_max_seconds:
        raise HTTPException(
            422,
            f"seconds: {body.seconds:g} s is more than this station bakes at once (animation_max_seconds = {s.animation_max_seconds:g} s)",
        )
    with st.db.write() as db:
        _session(db, session_id)
        character = newest_character(db, session_id)
        if character is None:
            raise HTTPException(
                409,
                f"session {session_id} has no dressed character to animate yet: {no_character_reason(db, session_id)}",
            )
        status = character_status(db, s, session_id)
        if status["state"] != "current":
            raise HTTPException(
                409, f"session {session_id}'s dressed character v{character.version} is out of date: {status['reason']}"
            )
        clip, source = _resolve_clip(db, st, session_id, body.clip)
        if not isinstance(
            source, Artifact
        ):  # a library clip: stored with the session, so the job's inputs are artifacts
            source = store_clip(db, st.store, session_id, source, {"name": clip["name"], "source": "library",
                                                                      **{k: clip[k] for k in ("frames", "fps", "duration_s", "joints", "warnings")}})  # fmt: skip
            clip = {**clip, "artifact_id": source.id}
        # The stretch baked: what was asked (default the station's cap), never past the clip's last frame,
        # so that "the whole 3 s clip" and "10 s of it" are the same inputs and the same artifact.
        seconds = min(body.seconds if body.seconds is not None else s.animation_max_seconds, s.animation_max_seconds)
        if clip.get("duration_s") is not None:
            seconds = min(seconds, float(clip["duration_s"]))
        params = {
            "modes": [m for m in ANIMATION_MODES if m in body.modes],
            "seconds": round(seconds, 4),
            "weights": body.weights,
            "fps": ANIMATION_FPS,
            "clip_name": clip["name"],
        }
        inputs = {"character": character, "clip": source}
        key = inputs_key(ANIMATE, inputs, params)
        job = db.scalar(
            sa.select(Job)
            .where(Job.kind == ANIMATE.name, Job.session_id == session_id, Job.inputs_key == key, Job.state.in_(ACTIVE))
            .order_by(Job.id.desc())
            .limit(1)
        )
        new = job is None
        if new:
            job = Job(kind=ANIMATE.name, session_id=session_id, scan_id=None, layer=character.layer, state="queued", inputs={k: a.id for k, a in inputs.items()},
                      inputs_key=key, params=params, max_attempts=s.job_max_attempts, enqueued_at=utcnow(),
                      message=f"{', '.join(params['modes'])} of {params['seconds']:g} s of {clip['name']}, asked by {caller.name}")  # fmt: skip
            db.add(job)
            db.flush()
            events.publish(db, "job.queued", job_dict(job), session_id)
        out = {"job": job_dict(job), "clip": clip, "character": artifact_dict(character), "params": params}
        job_id = job.id
    if new:
        st.queue.enqueue(job_id)
    return out


@router.get("/sessions/{session_id}/animations", response_model=Page[ArtifactOut], response_model_exclude_unset=True,
            summary="The session's animations (kind animation), newest first, with their files (MODE/animation.glb per mode)")  # fmt: skip
def list_animations(session_id: IdPath, st: StationDep, caller: Viewer, p: PageDep) -> dict:
    with st.db.read() as db:
        _session(db, session_id)
        return paginate(
            db,
            sa.select(Artifact).where(Artifact.session_id == session_id, Artifact.kind == "animation"),
            Artifact.id,
            p,
            lambda a: artifact_out(st, a),
        )
