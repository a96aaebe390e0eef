"""Segmentation review of the garment layers, their clearance map, and the dressed character.

A garment layer (``layer >= 1``) is ``in_review`` once its garment is extracted.  The reviewer
gets the quad remesh of its scan with the automatic labels (``GET .../segmentation``), paints
corrections and submits them (``POST .../segmentation``: the labels are stored as a
``correction`` artifact and a ``correct`` job re-extracts the garment into a *new* garment
version; nothing is overwritten), and approves one version (``POST .../segmentation/approve``).
Approving moves the session on: the next layer's extraction starts (it needs the approved layer
below it), and once every planned layer is approved the ``dress`` job makes the
dressed character (``GET /sessions/{id}/character``; event and webhook ``character.ready``).
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from typing import Any

import numpy as np
import sqlalchemy as sa
from fastapi import APIRouter, HTTPException

from station.service import events
from station.service.api.deps import IdPath, LayerPath, Reviewer, StationDep, Viewer, not_found
from station.service.api.jobs_artifacts import artifact_out
from station.service.api.schemas import (ArtifactOut, ScalarMeshOut, SegmentationApprove, SegmentationApproved, SegmentationOut, SegmentationReopen,
                                         SegmentationReopened, SegmentationSubmit, SegmentationSubmitted)  # fmt: skip
from station.service.db import utcnow
from station.service.jobs import (
    ACTIVE,
    artifact_dict,
    character_status,
    job_dict,
    plan_session,
    planned_layers,
    record_artifact,
    scan_dict,
)
from station.service.models import SCAN_LIVE, Artifact, Job, Scan, SubjectSession
from station.service.stages import CORRECT, PlanContext, inputs_key
from station.service.storage import UnsafePath

router = APIRouter(tags=["review"])


# --- small caches of what is derived from write-once artifacts ----------------------------------


class _Cache:
    """A few derived values per artifact id (artifacts never change, so nothing goes stale)."""

    def __init__(self, size: int = 8):
        self.size = size
        self.items: OrderedDict = OrderedDict()
        self.lock = threading.Lock()

    def get(self, key, make):
        with self.lock:
            if key in self.items:
                self.items.move_to_end(key)
                return self.items[key]
        value = make()
        with self.lock:
            self.items[key] = value
            while len(self.items) > self.size:
                self.items.popitem(last=False)
        return value


_PAINT = _Cache()
_CLEARANCE = _Cache()


def _file(st, a: Artifact, name: str):
    try:
        return st.store.member(a.path, name)
    except (UnsafePath, FileNotFoundError):
        raise HTTPException(409, f"{a.kind} v{a.version} (artifact {a.id}) has no {name}: reprocess the scan") from None


def _paint_mesh(st, a: Artifact) -> dict[str, Any]:
    """vertices, quads (triangles left unpaired as [a, b, c, c]) and labels of a garment's paint mesh."""

    def make():
        with np.load(_file(st, a, "paint.npz")) as z:
            V, F, Q, L = z["vertices"], z["faces"], z["quads"], z["labels"]
        covered = set()
        for q in Q:
            a_, b, c, d = (int(x) for x in q)
            for tri in ((a_, b, c), (a_, c, d), (a_, b, d), (b, c, d)):
                covered.add(tuple(sorted(tri)))
        single = [
            [int(f[0]), int(f[1]), int(f[2]), int(f[2])] for f in F if tuple(sorted(int(x) for x in f)) not in covered
        ]
        return {
            "vertices": np.round(V, 5).tolist(),
            "quads": Q.astype(int).tolist() + single,
            "labels": (L > 0).astype(int).tolist(),
        }

    return _PAINT.get(a.id, make)


# --- finding the layer under review --------------------------------------------------------------


def _target(db, settings, session_id: int, layer: int) -> tuple[Scan, PlanContext, Artifact]:
    """The current scan of a garment layer, its planning context and the garment version under review."""
    if db.get(SubjectSession, session_id) is None:
        raise not_found(f"session {session_id}")
    if layer < 1:
        raise not_found("garment in layer 0: it is the naked scan (its body is reviewed in the fit residual)")
    scans = list(
        db.scalars(
            sa.select(Scan).where(Scan.session_id == session_id, Scan.layer == layer).order_by(Scan.version.desc())
        )
    )
    if not scans:
        raise not_found(f"scan of layer {layer} in session {session_id}")
    live = [s for s in scans if s.state in SCAN_LIVE]
    if not live:
        s = scans[0]
        raise HTTPException(
            409,
            f"layer {layer} is {s.state}{': ' + s.failure_reason if s.failure_reason else ''}; scan or reprocess it",
        )
    scan = live[0]
    ctx = PlanContext(db, scan, settings)
    garment = ctx.current_garment()
    if garment is None:
        raise HTTPException(
            409,
            f"layer {layer} is {scan.state}: its garment is not extracted yet (it waits for the layer below to be approved, or its job runs)",
        )
    return scan, ctx, garment


def _active_correction(db, scan: Scan) -> Job | None:
    return db.scalar(
        sa.select(Job)
        .where(Job.kind == CORRECT.name, Job.scan_id == scan.id, Job.state.in_(ACTIVE))
        .order_by(Job.id.desc())
        .limit(1)
    )


def _outcome(garment: Artifact) -> dict | None:
    """What a corrected version kept of the painting (``correction_outcome``, stored by the correct
    job); None for an automatic extraction, or a correction made before the outcome was recorded."""
    return ((garment.meta or {}).get("correction") or {}).get("outcome")


def _versions(db, ctx: PlanContext, layer: int) -> list[int]:
    root = ctx.artifact("garment")
    if root is None:
        return []
    rows = db.scalars(
        sa.select(Artifact)
        .where(Artifact.session_id == ctx.session_id, Artifact.layer == layer, Artifact.kind == "garment")
        .order_by(Artifact.version)
    )
    return [a.version for a in rows if a.id == root.id or (a.meta or {}).get("root_artifact_id") == root.id]


# --- routes ----------------------------------------------------------------------------------------


@router.get("/sessions/{session_id}/layers/{layer}/segmentation", response_model=SegmentationOut,
            summary="A garment layer's segmentation for review: its scan's quad remesh and the garment labels")  # fmt: skip
def get_segmentation(session_id: IdPath, layer: LayerPath, st: StationDep, caller: Reviewer) -> dict:
    with st.db.read() as db:
        scan, ctx, garment = _target(db, st.settings, session_id, layer)
        running = _active_correction(db, scan)
        approved = db.get(Artifact, scan.approved_artifact_id) if scan.approved_artifact_id else None
        scan_art = ctx.artifact("scan")
        out = {
            "session_id": session_id, "layer": layer, "garment": scan.garment, "version": garment.version,
            "state": "approved" if scan.state == "approved" else "extracting" if running is not None else "in_review",
            "scan_id": scan.id, "scan_version": scan.version, "garment_artifact_id": garment.id, "scan_artifact_id": scan_art.id if scan_art else None,
            "approved_version": approved.version if approved else None, "versions": _versions(db, ctx, layer),
            "confidence": (garment.meta or {}).get("confidence"), "correction": _outcome(garment),
        }  # fmt: skip
        g = garment
    paint = _paint_mesh(st, g)
    return {**out, **paint, "garment_vertices": int(sum(paint["labels"]))}


@router.post("/sessions/{session_id}/layers/{layer}/segmentation", status_code=202, response_model=SegmentationSubmitted,
             summary="Submit painted labels: the garment is re-extracted into a new version (follow the job)")  # fmt: skip
def submit_segmentation(
    session_id: IdPath, layer: LayerPath, body: SegmentationSubmit, st: StationDep, caller: Reviewer
) -> dict:
    def check(db) -> tuple[Scan, PlanContext, Artifact]:
        scan, ctx, garment = _target(db, st.settings, session_id, layer)
        if scan.state == "approved":
            raise HTTPException(
                409, f"layer {layer} is approved (version {garment.version}); scan the layer again to change it"
            )
        if scan.state != "in_review":
            raise HTTPException(409, f"layer {layer} is {scan.state}: wait for its extraction")
        running = _active_correction(db, scan)
        if running is not None:
            raise HTTPException(
                409,
                f"a correction of layer {layer} is being re-extracted (job {running.id}): wait for it, then paint on the new version",
            )
        if body.base_version != garment.version:
            raise HTTPException(
                409,
                f"the labels were painted on version {body.base_version}, but version {garment.version} is current: reload and paint again",
            )
        return scan, ctx, garment

    with st.db.read() as db:
        _, _, garment = check(db)
        g = garment
    n = len(_paint_mesh(st, g)["labels"])
    if len(body.labels) != n:
        raise HTTPException(
            422, f"labels has {len(body.labels)} values; the paint mesh of version {g.version} has {n} vertices"
        )
    painted = np.asarray(body.labels, dtype=np.int8)
    staging = st.store.staging(f"correction-s{session_id}")
    try:
        np.save(staging / "painted.npy", painted)
        stored = st.store.ingest(staging, "correction")
    finally:
        import shutil

        shutil.rmtree(staging, ignore_errors=True)
    with st.db.write() as db:
        scan, ctx, garment = check(db)
        body_art = ctx.artifact("body", layer=0)
        root = ctx.artifact("garment")
        if body_art is None or root is None:
            raise HTTPException(
                409, "the body of layer 0 or this layer's extracted garment is gone: reprocess the scans"
            )
        key = hashlib.sha256(f"correction:{garment.content_hash}:{stored.content_hash}".encode()).hexdigest()
        corr, _ = record_artifact(db, session_id=session_id, scan_id=scan.id, layer=layer, kind="correction", stored=stored, inputs_key=key,
                                  meta={"base_artifact_id": garment.id, "base_version": garment.version, "by": caller.actor, "paint_vertices": n,
                                        "garment_vertices": int(painted.sum())}, job_id=None)  # fmt: skip
        inputs = {"body": body_art, "garment": garment, "correction": corr}
        params = {"root_artifact_id": root.id}
        job = Job(kind=CORRECT.name, session_id=session_id, scan_id=scan.id, layer=layer, state="queued", inputs={k: a.id for k, a in inputs.items()},
                  inputs_key=inputs_key(CORRECT, inputs, params), params=params, max_attempts=st.settings.job_max_attempts,
                  message=f"re-extracting version {garment.version} with {caller.name}'s corrections", enqueued_at=utcnow())  # fmt: skip
        db.add(job)
        db.flush()
        events.publish(db, "job.queued", job_dict(job), session_id)
        events.publish(db, "segmentation.submitted", {"layer": layer, "scan_id": scan.id, "base_version": garment.version, "job_id": job.id,
                                                      "correction_artifact_id": corr.id, "by": caller.actor}, session_id)  # fmt: skip
        out = {"job": job_dict(job), "correction": artifact_dict(corr), "base_version": garment.version}
        job_id = job.id
    st.queue.enqueue(job_id)
    return out


@router.post("/sessions/{session_id}/layers/{layer}/segmentation/approve", response_model=SegmentationApproved,
             summary="Approve a garment version: the session moves on (next layer's extraction, then the dressed character)")  # fmt: skip
def approve_segmentation(
    session_id: IdPath, layer: LayerPath, body: SegmentationApprove, st: StationDep, caller: Reviewer
) -> dict:
    with st.db.write() as db:
        scan, ctx, garment = _target(db, st.settings, session_id, layer)
        new: list[int] = []
        if scan.state == "approved":
            if body.version != garment.version:
                raise HTTPException(
                    409,
                    f"layer {layer} is approved with version {garment.version} already; scan the layer again to change it",
                )
        else:
            if scan.state != "in_review":
                raise HTTPException(409, f"layer {layer} is {scan.state}: wait for its extraction")
            running = _active_correction(db, scan)
            if running is not None:
                raise HTTPException(
                    409,
                    f"a correction of layer {layer} is being re-extracted (job {running.id}): wait for it and review the new version",
                )
            if body.version != garment.version:
                raise HTTPException(
                    409, f"version {garment.version} is current, not {body.version}: reload and review it"
                )
            scan.state, scan.approved_artifact_id, scan.approved_by, scan.approved_at = (
                "approved",
                garment.id,
                caller.actor,
                utcnow(),
            )
            db.flush()
            events.publish(
                db,
                "scan.approved",
                {**scan_dict(scan), "garment_artifact_id": garment.id, "garment_version": garment.version},
                session_id,
            )
            new = plan_session(db, st.settings, session_id)
        n = planned_layers(db, session_id)
        todo = [k for k in range(1, n + 1) if PlanContext(db, scan, st.settings).approved_garment(k) is None]
        out = {
            "scan": scan_dict(scan),
            "garment": artifact_dict(garment),
            "jobs": [job_dict(db.get(Job, j)) for j in new],
            "layers_to_approve": todo,
        }
    for j in new:
        st.queue.enqueue(j)
    return out


@router.post("/sessions/{session_id}/layers/{layer}/segmentation/reopen", response_model=SegmentationReopened,
             summary="Reopen an approved garment layer for review (painting and a new approval), without a re-scan")  # fmt: skip
def reopen_segmentation(
    session_id: IdPath, layer: LayerPath, body: SegmentationReopen, st: StationDep, caller: Reviewer
) -> dict:
    """The approval is withdrawn and the approved version is in review again; nothing is deleted.
    The layers above keep their approval until this layer is approved again: with the same
    version they stand, with another they go back to review (their inputs changed).  Audited as
    every change is, and published as ``scan.reopened`` with who and why."""
    with st.db.write() as db:
        scan, ctx, garment = _target(db, st.settings, session_id, layer)
        if scan.state != "approved":
            raise HTTPException(
                409, f"layer {layer} is {scan.state}, not approved: there is nothing to reopen (review it as it is)"
            )
        if body.version != garment.version:
            raise HTTPException(
                409,
                f"version {garment.version} of layer {layer} is the approved one, not {body.version}: reload and reopen it",
            )
        was = {
            "approved_by": scan.approved_by,
            "approved_at": scan.approved_at.isoformat() if scan.approved_at else None,
        }
        scan.state, scan.approved_artifact_id, scan.approved_by, scan.approved_at = "in_review", None, None, None
        db.flush()
        above = [k for k in range(layer + 1, planned_layers(db, session_id) + 1) if ctx.approved_garment(k) is not None]
        kept = newest_character(db, session_id) is not None
        events.publish(db, "scan.reopened", {**scan_dict(scan), "garment_version": garment.version, "by": caller.actor, "reason": body.reason, "was": was,
                                             "layers_above": above}, session_id)  # fmt: skip
        return {"scan": scan_dict(scan), "version": garment.version, "layers_above": above, "character_kept": kept}


@router.get("/sessions/{session_id}/layers/{layer}/clearance", response_model=ScalarMeshOut,
            summary="Clearance of a garment layer: signed distance of each of its vertices to the layer below (body or garment), mm")  # fmt: skip
def clearance(session_id: IdPath, layer: LayerPath, st: StationDep, caller: Viewer) -> dict:
    """In the rest placement (the naked scan's pose), before layering (Eq. 7 pushes out what is
    below the layer's thickness): positive outside the layer below, negative inside it."""
    with st.db.read() as db:
        scan, ctx, garment = _target(db, st.settings, session_id, layer)
        if layer == 1:
            below, what = ctx.artifact("body", layer=0), "body"
        else:
            below, what = ctx.approved_garment(layer - 1) or ctx.current_garment(layer - 1), f"layer {layer - 1}"
        if below is None:
            raise HTTPException(409, f"the {what} under layer {layer} is not there: reprocess it")
        g, b = garment, below
    out = _CLEARANCE.get((g.id, b.id), lambda: _clearance(st, g, b, what))
    return {**out, "layer": layer, "below": what, "garment_artifact_id": g.id, "version": g.version}


def _clearance(st, garment: Artifact, below: Artifact, what: str) -> dict:
    import trimesh
    from scipy.spatial import cKDTree

    from pipeline.formats.garment_layer import load_garment_layer

    g = load_garment_layer(_file(st, garment, "layer.npz"))
    if below.kind == "body":
        from pipeline.formats.body import load_body_dir

        rigged, _ = load_body_dir(st.store.folder(below.path))
        BV, BF = np.asarray(rigged.vertices, dtype=np.float64), np.asarray(rigged.faces)
    else:
        lower = load_garment_layer(_file(st, below, "layer.npz"))
        BV, BF = np.asarray(lower.vertices, dtype=np.float64), np.asarray(lower.faces)
    normals = np.asarray(trimesh.Trimesh(BV, BF, process=False).vertex_normals)
    V = np.asarray(g.vertices, dtype=np.float64)
    _, idx = cKDTree(BV).query(V, k=1)
    # Point-to-plane at the nearest vertex: signed (outside +), and close to the true distance on a smooth surface.
    d = np.einsum("ij,ij->i", V - BV[idx], normals[idx]) * 1000.0
    vals = np.round(d, 3)
    return {"vertices": np.round(V, 5).tolist(), "faces": np.asarray(g.faces).astype(int).tolist(), "values": vals.tolist(), "unit": "mm",
            "summary": {"median_mm": float(np.median(d)), "inside_vertices": float((d < 0).sum()), "below_thickness_vertices": float((d < g.thickness * 1000).sum()),
                        "thickness_mm": float(g.thickness * 1000)}}  # fmt: skip


@router.get("/sessions/{session_id}/layers/{layer}/fit/residual", response_model=ScalarMeshOut,
            summary="The fit residual of the naked layer: distance from each vertex of the fitted body to the scan, mm")  # fmt: skip
def fit_residual(session_id: IdPath, layer: LayerPath, st: StationDep, caller: Viewer) -> dict:
    """Large where the scan has no surface (hands outside the capture cylinder, the soles)."""
    with st.db.read() as db:
        if db.get(SubjectSession, session_id) is None:
            raise not_found(f"session {session_id}")
        if layer != 0:
            raise not_found(f"fit in layer {layer}: the body is fitted to the naked scan (layer 0)")
        scan = db.scalar(
            sa.select(Scan)
            .where(Scan.session_id == session_id, Scan.layer == 0, Scan.state.in_(SCAN_LIVE))
            .order_by(Scan.version.desc())
            .limit(1)
        )
        if scan is None:
            raise not_found(f"scan of layer 0 in session {session_id}")
        ctx = PlanContext(db, scan, st.settings)
        body, mesh = ctx.artifact("body"), ctx.artifact("scan")
        if body is None or mesh is None:
            raise HTTPException(409, f"layer 0 is {scan.state}: the body is not fitted yet")
    out = _CLEARANCE.get(("residual", body.id, mesh.id), lambda: _residual(st, body, mesh))
    return {**out, "layer": 0, "version": body.version, "body_artifact_id": body.id, "scan_artifact_id": mesh.id}


def _residual(st, body: Artifact, mesh: Artifact) -> dict:
    import trimesh

    b = trimesh.load(_file(st, body, "fitted.ply"), process=False)
    s = trimesh.load(_file(st, mesh, "scan.ply"), process=False)
    _, d, _ = trimesh.proximity.closest_point(s, b.vertices)
    d = np.asarray(d) * 1000.0
    return {"vertices": np.round(np.asarray(b.vertices), 5).tolist(), "faces": np.asarray(b.faces).astype(int).tolist(), "values": np.round(d, 3).tolist(),
            "unit": "mm", "summary": {"median_mm": float(np.median(d)), "p95_mm": float(np.percentile(d, 95)), "within_10mm": float((d < 10).mean())}}  # fmt: skip


def newest_character(db, session_id: int) -> Artifact | None:
    """The session's newest dressed character artifact, or None."""
    return db.scalar(
        sa.select(Artifact)
        .where(Artifact.session_id == session_id, Artifact.kind == "character")
        .order_by(Artifact.id.desc())
        .limit(1)
    )


def no_character_reason(db, session_id: int) -> str:
    """Why a session has no dressed character yet, as what to do: the layers still to approve."""
    todo = []
    n = planned_layers(db, session_id)
    for k in range(1, n + 1):
        s = db.scalar(
            sa.select(Scan)
            .where(Scan.session_id == session_id, Scan.layer == k, Scan.state.in_(SCAN_LIVE))
            .order_by(Scan.version.desc())
            .limit(1)
        )
        if s is None or s.state != "approved":
            todo.append(k)
    return (
        f"approve layer(s) {', '.join(map(str, todo))} first"
        if todo
        else ("plan and scan a garment layer first" if n < 1 else "it is being made")
    )


@router.get("/sessions/{session_id}/character", response_model=ArtifactOut, tags=["artifacts"],
            summary="The session's dressed character (the rigged body with every approved layer), with its files")  # fmt: skip
def character(session_id: IdPath, st: StationDep, caller: Viewer) -> dict:
    with st.db.read() as db:
        if db.get(SubjectSession, session_id) is None:
            raise not_found(f"session {session_id}")
        a = newest_character(db, session_id)
        if a is None:
            raise not_found(f"dressed character for session {session_id} yet: {no_character_reason(db, session_id)}")
        status = character_status(db, st.settings, session_id)
        if status["state"] != "current":  # the newest one stays readable as an artifact, not as the session's character
            raise HTTPException(
                409,
                f"session {session_id}'s dressed character v{a.version} is out of date: {status['reason']} (it stays readable as artifact {a.id})",
            )
        return artifact_out(st, a)
