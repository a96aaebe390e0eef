"""Jobs (list, inspect, cancel, retry) and artifacts (metadata, files with range requests)."""

from __future__ import annotations

from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, HTTPException, Path, Query
from fastapi.responses import FileResponse

from station.service import events
from station.service.api.deps import (
    MAX_ID,
    IdPath,
    LayerPath,
    Operator,
    PageDep,
    StationDep,
    Viewer,
    not_found,
    paginate,
)
from station.service.api.schemas import SafeText, ArtifactDetail, ArtifactOut, JobOut, Page, binary_content
from station.service.jobs import artifact_dict, cancel, job_dict
from station.service.models import JOB_STATES, Artifact, Job
from station.service.storage import MEDIA_TYPES, UnsafePath, media_type

router = APIRouter()


@router.get(
    "/jobs", response_model=Page[JobOut], response_model_exclude_unset=True, summary="Jobs, newest first", tags=["jobs"]
)
def list_jobs(st: StationDep, caller: Viewer, p: PageDep,
              state: Annotated[str | None, Query(pattern="^(" + "|".join(JOB_STATES) + ")$")] = None,
              kind: Annotated[str | None, Query(max_length=32), SafeText] = None,
              session_id: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None, scan_id: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None) -> dict:  # fmt: skip
    with st.db.read() as db:
        q = sa.select(Job)
        for col, v in ((Job.state, state), (Job.kind, kind), (Job.session_id, session_id), (Job.scan_id, scan_id)):
            if v is not None:
                q = q.where(col == v)
        return paginate(db, q, Job.id, p, job_dict)


@router.get(
    "/jobs/{job_id}", response_model=JobOut, response_model_exclude_unset=True, summary="One job", tags=["jobs"]
)
def get_job(job_id: IdPath, st: StationDep, caller: Viewer) -> dict:
    with st.db.read() as db:
        j = db.get(Job, job_id)
        if j is None:
            raise not_found(f"job {job_id}")
        return job_dict(j)


@router.post(
    "/jobs/{job_id}/cancel",
    response_model=JobOut,
    response_model_exclude_unset=True,
    summary="Cancel a queued or running job",
    tags=["jobs"],
)
def cancel_job(job_id: IdPath, st: StationDep, caller: Operator) -> dict:
    with st.db.write() as db:
        j = db.get(Job, job_id)
        if j is None:
            raise not_found(f"job {job_id}")
        try:
            cancel(db, j, caller.actor)
        except ValueError as e:
            raise HTTPException(409, str(e)) from None
        return job_dict(j)


@router.post(
    "/jobs/{job_id}/retry",
    status_code=202,
    response_model=JobOut,
    response_model_exclude_unset=True,
    summary="Run a failed or cancelled job again, with fresh attempts",
    tags=["jobs"],
)
def retry_job(job_id: IdPath, st: StationDep, caller: Operator) -> dict:
    from station.service.db import utcnow
    from station.service.models import Scan

    with st.db.write() as db:
        j = db.get(Job, job_id)
        if j is None:
            raise not_found(f"job {job_id}")
        if j.kind in ("capture", "calibrate"):
            raise HTTPException(409, f"a {j.kind} is not retried: start a new one")
        if j.state not in ("failed", "cancelled"):
            raise HTTPException(409, f"job {job_id} is {j.state}; only failed or cancelled jobs are retried")
        j.state, j.attempts, j.error, j.run_after, j.finished_at, j.progress = "queued", 0, None, None, None, 0.0
        j.enqueued_at, j.message = utcnow(), f"retry requested by {caller.actor}"
        scan = db.get(Scan, j.scan_id) if j.scan_id else None
        if scan is not None and scan.state == "failed":
            scan.state, scan.failure_reason = "processing", None
        events.publish(db, "job.queued", job_dict(j), j.session_id)
        out = job_dict(j)
    st.queue.enqueue(job_id)
    return out


# --- artifacts -------------------------------------------------------------------------------------


def artifact_out(st, a: Artifact) -> dict:
    """An artifact with its files (``missing`` when its folder is gone from the store)."""
    d = artifact_dict(a)
    try:
        d["files"] = st.store.files(a.path)
    except (UnsafePath, OSError):
        d["files"] = []
        d["missing"] = True
    return d


@router.get(
    "/artifacts",
    response_model=Page[ArtifactOut],
    response_model_exclude_unset=True,
    summary="Artifacts, newest first",
    tags=["artifacts"],
)
def list_artifacts(st: StationDep, caller: Viewer, p: PageDep, session_id: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None,
                   layer: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None, kind: Annotated[str | None, Query(max_length=32), SafeText] = None,
                   scan_id: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None) -> dict:  # fmt: skip
    with st.db.read() as db:
        q = sa.select(Artifact)
        for col, v in (
            (Artifact.session_id, session_id),
            (Artifact.layer, layer),
            (Artifact.kind, kind),
            (Artifact.scan_id, scan_id),
        ):
            if v is not None:
                q = q.where(col == v)
        return paginate(db, q, Artifact.id, p, artifact_dict)


@router.get(
    "/artifacts/{artifact_id}",
    response_model=ArtifactDetail,
    response_model_exclude_unset=True,
    summary="An artifact and its files",
    tags=["artifacts"],
)
def get_artifact(artifact_id: IdPath, st: StationDep, caller: Viewer) -> dict:
    with st.db.read() as db:
        a = db.get(Artifact, artifact_id)
        if a is None:
            raise not_found(f"artifact {artifact_id}")
        return artifact_out(st, a)


@router.get(
    "/artifacts/by-hash/{content_hash}",
    response_model=Page[ArtifactOut],
    response_model_exclude_unset=True,
    summary="Artifacts with this content hash",
    tags=["artifacts"],
)
def by_hash(content_hash: Annotated[str, Path(pattern="^[0-9a-f]{64}$")], st: StationDep, caller: Viewer) -> dict:
    with st.db.read() as db:
        rows = list(db.scalars(sa.select(Artifact).where(Artifact.content_hash == content_hash).order_by(Artifact.id)))
        if not rows:
            raise not_found(f"artifact with hash {content_hash}")
        return {"items": [artifact_dict(a) for a in rows], "next_cursor": None}


@router.get(
    "/sessions/{session_id}/layers/{layer}/artifacts/{kind}/{version}",
    response_model=ArtifactDetail,
    response_model_exclude_unset=True,
    summary="An artifact by its address (version: a number or 'latest')",
    tags=["artifacts"],
)
def by_address(session_id: IdPath, layer: LayerPath, kind: Annotated[str, Path(pattern="^[a-z_]{1,32}$")], version: Annotated[str, Path(pattern="^([0-9]{1,9}|latest)$")],
               st: StationDep, caller: Viewer) -> dict:  # fmt: skip
    with st.db.read() as db:
        q = sa.select(Artifact).where(Artifact.session_id == session_id, Artifact.layer == layer, Artifact.kind == kind)
        q = (
            q.order_by(Artifact.version.desc()).limit(1)
            if version == "latest"
            else q.where(Artifact.version == int(version))
        )
        a = db.scalar(q)
        if a is None:
            raise not_found(f"{kind} version {version} of layer {layer} in session {session_id}")
        return artifact_out(st, a)


# A file's media type follows its name (station.service.storage.MEDIA_TYPES).
_FILE_CONTENT = binary_content(*dict.fromkeys(["application/octet-stream", *MEDIA_TYPES.values()]))


@router.get("/artifacts/{artifact_id}/files/{name:path}", summary="Download one file of an artifact (Range requests supported)", tags=["artifacts"],
            response_class=FileResponse, responses={200: {"content": _FILE_CONTENT}, 206: {"description": "Partial content (a Range request)", "content": _FILE_CONTENT},
                                                 416: {"description": "Range not satisfiable"}})  # fmt: skip
def download(artifact_id: IdPath, name: str, st: StationDep, caller: Viewer):
    with st.db.read() as db:
        a = db.get(Artifact, artifact_id)
        if a is None:
            raise not_found(f"artifact {artifact_id}")
        rel, digest = a.path, a.content_hash
    try:
        path = st.store.member(rel, name)
    except UnsafePath as e:
        raise HTTPException(400, str(e)) from None
    except FileNotFoundError:
        raise not_found(f"file {name!r} in artifact {artifact_id}") from None
    etag = f'"{digest[:32]}-{path.stat().st_size}"'
    return FileResponse(path, media_type=media_type(path.name), filename=path.name, headers={"ETag": etag, "Cache-Control": "private, max-age=31536000, immutable"},
                        content_disposition_type="attachment")  # fmt: skip


@router.get("/artifacts/{artifact_id}/archive", summary="Download a whole artifact as one zip (files stored uncompressed)", tags=["artifacts"],
            response_class=FileResponse, responses={200: {"content": binary_content("application/zip")}})  # fmt: skip
def archive(artifact_id: IdPath, st: StationDep, caller: Viewer):
    import zipfile

    from starlette.background import BackgroundTask

    with st.db.read() as db:
        a = db.get(Artifact, artifact_id)
        if a is None:
            raise not_found(f"artifact {artifact_id}")
        rel, kind, version, layer, session_id = a.path, a.kind, a.version, a.layer, a.session_id
    try:
        base = st.store.folder(rel)
    except UnsafePath as e:
        raise HTTPException(500, str(e)) from None
    if not base.is_dir():
        raise not_found(f"files of artifact {artifact_id} (the store lost them)")
    tmp = st.store.staging(f"archive-{artifact_id}")
    out = tmp / "archive.zip"
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as z:
        for f in st.store.files(rel):
            z.write(base / f["path"], f["path"])
    name = f"session{session_id}_layer{layer}_{kind}_v{version}.zip"

    def cleanup() -> None:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)

    return FileResponse(out, media_type="application/zip", filename=name, background=BackgroundTask(cleanup))
