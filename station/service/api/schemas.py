"""Request and response bodies of the API (separate models to create, update and read a resource)."""

from __future__ import annotations

from typing import Annotated, Any, Generic, Literal, TypeVar

import math
import re

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from pipeline.formats.calibration import CALIBRATION_KIND
from station.service.clips import CLIP_ID_PATTERN

# --- the one validation of every number and string that comes from outside --------------------
#
# Every request body (every model below that reads one) and every free-text query parameter goes
# through :func:`check_value` / :data:`SafeText`: strings hold no NUL, no other C0 control but
# tab, LF and CR, and no lone UTF-16 surrogate (none can be stored in PostgreSQL, encoded as
# UTF-8, or echoed back); numbers are finite (no NaN or Infinity, which JSON does not have) and
# integers fit in 64 bits (SQLite's INTEGER); nesting is at most MAX_DEPTH deep.  Fields stored in
# 32-bit columns are bounded by their own Field(le=...) too.

INT64_MAX = 2**63 - 1
MAX_DEPTH = 32
_BAD_TEXT = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ud800-\udfff]")


def text_problem(v: str) -> str | None:
    """Why ``v`` is not acceptable text, or None."""
    m = _BAD_TEXT.search(v)
    if m is None:
        return None
    c = m.group(0)
    if c == "\x00":
        return "NUL characters are not accepted"
    if "\ud800" <= c <= "\udfff":
        return "a lone UTF-16 surrogate is not text (send valid Unicode)"
    return f"control character U+{ord(c):04X} is not accepted"


def check_value(v: Any, where: str = "", depth: int = 0) -> None:
    """Raise ValueError naming the place of a non-finite number, an integer beyond 64 bits, bad
    text (:func:`text_problem`) or nesting deeper than MAX_DEPTH anywhere inside ``v``."""
    if depth > MAX_DEPTH:
        raise ValueError(f"{where or 'value'}: nested more than {MAX_DEPTH} deep")
    if isinstance(v, bool) or v is None:
        return
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{where or 'value'}: numbers must be finite (no NaN or Infinity)")
    elif isinstance(v, int):
        if not -INT64_MAX - 1 <= v <= INT64_MAX:
            raise ValueError(f"{where or 'value'}: integer out of range (at most 64 bits)")
    elif isinstance(v, str):
        why = text_problem(v)
        if why:
            raise ValueError(f"{where or 'value'}: {why}")
    elif isinstance(v, dict):
        for k, x in v.items():
            if isinstance(k, str) and text_problem(k):
                raise ValueError(f"{where or 'value'}: a key: {text_problem(k)}")
            check_value(x, f"{where}.{k}" if where else str(k)[:64], depth + 1)
    elif isinstance(v, (list, tuple)):
        types = set(map(type, v))
        if types == {int}:  # a long list of numbers (painted labels): checked at C speed
            if min(v) < -INT64_MAX - 1 or max(v) > INT64_MAX:
                raise ValueError(f"{where or 'value'}: integer out of range (at most 64 bits)")
            return
        if types == {float}:
            if not all(map(math.isfinite, v)):
                raise ValueError(f"{where or 'value'}: numbers must be finite (no NaN or Infinity)")
            return
        for i, x in enumerate(v):
            check_value(x, f"{where}[{i}]", depth + 1)


def _safe_text(v: str | None) -> str | None:
    if v is not None:
        why = text_problem(v)
        if why:
            raise ValueError(why)
    return v


SafeText = AfterValidator(_safe_text)
"""Add to the ``Annotated`` of a free-text query parameter: :func:`text_problem` refuses it."""


class _Checked(BaseModel):
    """A request body: every value in it passes :func:`check_value` before the fields are read."""

    model_config = ConfigDict(allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _values(cls, data: Any) -> Any:
        check_value(data)
        return data


class _In(_Checked):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _garment_names(v: list[str]) -> list[str]:
    """Known garments in an order that can be worn (a coat outermost, ...), normalised."""
    from pipeline.synth.garments import CATALOGUE, check_order

    out = []
    for g in v:
        key = g.strip().lower()
        if key not in CATALOGUE:
            raise ValueError(f"unknown garment {g!r}; choose from: {', '.join(CATALOGUE)}")
        out.append(key)
    check_order(out)  # ValueError: why that stack cannot be worn
    return out


class SessionCreate(_In):
    name: str = Field(min_length=1, max_length=200, description="Who is scanned (a label; no personal data needed).")
    subject_ref: str | None = Field(None, max_length=200, description="The studio's own id for the subject.")
    notes: str = Field("", max_length=10000)
    garments: list[str] = Field(
        default_factory=list,
        max_length=20,
        description="Planned garments, innermost first: layer K is captured wearing the first K.",
    )

    @field_validator("garments")
    @classmethod
    def _g(cls, v: list[str]) -> list[str]:
        return _garment_names(v)


class SessionUpdate(_In):
    name: str | None = Field(None, min_length=1, max_length=200)
    subject_ref: str | None = Field(None, max_length=200)
    notes: str | None = Field(None, max_length=10000)
    garments: list[str] | None = Field(None, max_length=20)
    state: Literal["open", "closed"] | None = None

    @field_validator("garments")
    @classmethod
    def _g(cls, v: list[str] | None) -> list[str] | None:
        return None if v is None else _garment_names(v)


class SessionOut(BaseModel):
    id: int
    name: str
    subject_ref: str | None
    notes: str
    garments: list[str]
    state: str
    created_at: str
    updated_at: str


class CaptureCreate(_In):
    layer: int = Field(ge=0, le=20, description="0 = naked; K = wearing K garments.")
    garment: str | None = Field(
        None, max_length=64, description="The garment added for this layer (default: from the session's plan)."
    )
    seconds: float | None = Field(
        None, ge=1.0, le=600.0, description="Duration of the revolution (default: the station's capture_seconds)."
    )


class TokenCreate(_In):
    name: str = Field(min_length=1, max_length=120, description="Who or what uses it (not blank).")
    role: Literal["asset", "reviewer", "operator", "admin"]
    expires_in_days: float | None = Field(None, gt=0, le=3650)

    @field_validator("name")
    @classmethod
    def _named(cls, v: str) -> str:
        v = v.strip()
        if not v:
            raise ValueError("a token needs a name (who or what uses it), not only spaces")
        return v


class WebhookCreate(_In):
    url: str = Field(min_length=8, max_length=1000)
    secret: str | None = Field(
        None, min_length=16, max_length=128, description="HMAC key (default: generated and returned once)."
    )
    event_types: list[str] = Field(
        default_factory=list, max_length=50, description="Event type prefixes (scan., job.succeeded, ...); empty = all."
    )


class CalibrationUpload(_Checked):
    """A ``station calibrate`` document (:data:`pipeline.formats.calibration.CALIBRATION_KIND`)."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False)
    kind: Literal[CALIBRATION_KIND]  # type: ignore[valid-type]  # one definition of the kind string
    direction: list[Annotated[float, Field(ge=-1e6, le=1e6)]] = Field(min_length=3, max_length=3)
    centre_m: list[Annotated[float, Field(ge=-100.0, le=100.0)]] = Field(
        min_length=3, max_length=3, description="Metres from the camera: within 100 m."
    )
    residual_mm: float = Field(ge=0, le=1e6)
    views: int = Field(ge=3, le=100_000)
    angles_deg: list[Annotated[float, Field(ge=-1e6, le=1e6)]] = Field(max_length=100_000)

    @model_validator(mode="after")
    def _small(self) -> CalibrationUpload:
        import json

        extra = self.model_extra or {}
        if len(json.dumps(extra)) > 64 * 1024:
            raise ValueError(
                "the calibration's other keys take more than 64 KiB: send the document station calibrate wrote"
            )
        return self


T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    """A list, newest first: pass ``next_cursor`` as ``cursor`` for the next page (None: the last)."""

    items: list[T]
    next_cursor: int | None


# --- typed resources (the review routes answer with these) ---------------------------------------


class JobOut(BaseModel):
    id: int
    kind: str
    session_id: int | None
    scan_id: int | None
    layer: int
    state: str
    progress: float = Field(description="Fraction done, 0..1; only grows while an attempt runs.")
    seconds_left: float | None = Field(
        None,
        description="While it runs: the seconds it should still take, from the pace of its own progress (null until that pace is known), counted at the moment of this answer.",
    )
    expected_end_at: str | None = Field(
        None, description="While it runs: when it should be done (UTC), the same estimate."
    )
    message: str
    error: str | None
    attempts: int
    max_attempts: int
    inputs: dict[str, Any]
    inputs_key: str
    params: dict[str, Any]
    artifact_id: int | None
    reused: bool
    worker: str | None
    created_at: str | None
    started_at: str | None
    finished_at: str | None
    run_after: str | None


class ArtifactOut(BaseModel):
    id: int
    session_id: int
    scan_id: int | None
    layer: int
    kind: str
    version: int
    content_hash: str
    inputs_key: str
    size_bytes: int
    file_count: int
    meta: dict[str, Any]
    job_id: int | None
    created_at: str | None
    files: list[dict[str, Any]] | None = None
    missing: bool | None = None


class ScanOut(BaseModel):
    id: int
    session_id: int
    layer: int
    version: int
    garment: str | None
    source: str
    state: str = Field(
        description="capturing, processing, ready (layer 0), in_review, approved (garment layers) or failed (failure_reason says why)."
    )
    step: str | None = Field(
        None,
        description="The last processing step done: captured, fused, then fitted (layer 0) or extracted (garment layers).",
    )
    failure_reason: str | None
    capture: dict[str, Any]
    approved_artifact_id: int | None
    approved_by: str | None
    approved_at: str | None
    created_at: str | None
    updated_at: str | None


class MeOut(BaseModel):
    token_id: int
    name: str
    role: Literal["asset", "reviewer", "operator", "admin"]
    permissions: list[str] = Field(description="What the role may do: read, review, operate, webhooks, admin.")


class SegmentationOut(BaseModel):
    """A garment layer's segmentation for review: the quad remesh of its scan and the labels."""

    session_id: int
    layer: int
    garment: str | None = Field(description="The garment type.")
    version: int = Field(description="The garment artifact version shown (submit and approve name it).")
    state: Literal["in_review", "approved", "extracting"] = Field(
        description="extracting: a submitted correction is being re-extracted."
    )
    scan_id: int
    scan_version: int
    vertices: list[list[float]] = Field(description="(V, 3) paint-mesh vertices, metres, the scan's frame.")
    quads: list[list[int]] = Field(description="(P, 4) quads; a triangle repeats its last index: [a, b, c, c].")
    labels: list[int] = Field(description="(V,) 1 = the new garment, 0 = not (skin or a lower layer).")
    garment_vertices: int
    garment_artifact_id: int
    scan_artifact_id: int | None
    approved_version: int | None
    versions: list[int] = Field(
        description="Every garment version of this scan: the extracted one, then each correction."
    )
    confidence: float | None = None
    correction: CorrectionOutcome | None = Field(
        None,
        description="When this version is a reviewer's correction: what it kept of the painting, and why not the rest.",
    )


class CorrectionReverted(BaseModel):
    kind: Literal["addition", "removal"]
    vertices: int = Field(description="Paint vertices in this painted region.")
    kept: int = Field(description="Of them, the ones the new version kept.")
    reason: str = Field(description="Why the rest went, and what to paint instead.")


class CorrectionOutcome(BaseModel):
    """What a re-extraction kept of a painting, counted on the paint mesh against the version painted on."""

    base_version: int | None = None
    added: int = Field(description="Paint vertices painted garment that were not.")
    added_kept: int
    removed: int = Field(description="Paint vertices painted not garment that were.")
    removed_kept: int
    changed_unpainted: int = Field(
        description="Vertices not painted whose label changed (the hem smoothed beside a stroke)."
    )
    reverted: list[CorrectionReverted] = Field(description="Each painted region not kept in full, with the reason.")
    min_piece_cm2: float = Field(
        description="A piece painted apart, or a hole painted inside, smaller than this is not kept, cm²."
    )


class SegmentationSubmit(_In):
    base_version: int = Field(ge=1, le=2**31 - 1, description="The version the labels were painted on (GET's version).")
    labels: list[Literal[0, 1]] = Field(
        min_length=1, max_length=1_000_000, description="(V,) painted labels, one per paint-mesh vertex: 1 = garment."
    )


class SegmentationSubmitted(BaseModel):
    job: JobOut = Field(description="The re-extraction; its artifact is the new garment version.")
    correction: ArtifactOut = Field(description="The painted labels, stored as they were sent.")
    base_version: int


class SegmentationApprove(_In):
    version: int = Field(ge=1, le=2**31 - 1, description="The garment version approved (GET's version).")


class SegmentationReopen(_In):
    version: int = Field(ge=1, le=2**31 - 1, description="The approved garment version being reopened (GET's version).")
    reason: str = Field("", max_length=500, description="Why it goes back to review (kept in the event log).")


class SegmentationReopened(BaseModel):
    scan: ScanOut
    version: int = Field(description="The version now in review again (the one that was approved).")
    layers_above: list[int] = Field(
        description="Approved layers above, extracted on this one: approving another version sends them back to review."
    )
    character_kept: bool = Field(
        description="True when a dressed character exists: it stays until every layer is approved again."
    )


class SegmentationApproved(BaseModel):
    scan: ScanOut
    garment: ArtifactOut
    jobs: list[JobOut] = Field(
        description="What the approval started: the next layer's extraction, the dressed character."
    )
    layers_to_approve: list[int] = Field(
        description="Garment layers still to be approved before the dressed character is made."
    )


class ScalarMeshOut(BaseModel):
    """A per-vertex scalar on a mesh, for a colour map."""

    vertices: list[list[float]]
    faces: list[list[int]]
    values: list[float]
    unit: str
    summary: dict[str, float]
    layer: int
    version: int = Field(description="The version of the artifact the values are on.")
    below: str | None = Field(None, description="Clearance: what the distance is measured to (body, or layer K).")
    garment_artifact_id: int | None = Field(None, description="Clearance: the garment version the values are on.")
    body_artifact_id: int | None = Field(None, description="Fit residual: the body the values are on.")
    scan_artifact_id: int | None = Field(None, description="Fit residual: the scan the distance is measured to.")


# --- typed resources of the other routes -----------------------------------------------------------
# Each mirrors the dict the route builds (station.service.jobs.*_dict, booth.py, webhooks.py, ...).
# Routes whose dicts leave optional keys out answer with response_model_exclude_unset, so a key
# absent today stays absent.


class FileOut(BaseModel):
    path: str = Field(description="The file's path inside the artifact (GET .../files/{path}).")
    size: int
    media_type: str


class ArtifactDetail(ArtifactOut):
    """An artifact with its files; ``missing`` (true) when the store lost them."""

    files: list[FileOut]
    missing: bool | None = None


class SessionDeleted(BaseModel):
    deleted: int = Field(description="The session id.")
    artifacts: int = Field(description="Artifact rows deleted.")
    folders_removed: int
    folders_kept_shared: int = Field(description="Folders another session's identical artifact still uses.")


class LayerSummary(BaseModel):
    layer: int
    garment: str | None
    state: str
    scan: ScanOut = Field(description="The current scan of the layer: the newest not failed, else the newest.")
    versions: list[int] = Field(description="Every scan version of the layer.")
    artifacts: dict[str, ArtifactOut] = Field(
        description="kind -> artifact of the current scan; garment and segmentation name the version under review."
    )
    waiting_for_approval: list[int] = Field(
        description="Garment layers below whose approval this layer's extraction waits for."
    )
    reopened: str | None = Field(
        None,
        description="Why this approved layer went back to processing and review (a layer below it was scanned or approved again), while it is not approved.",
    )


class CharacterStatus(BaseModel):
    state: Literal["none", "current", "stale", "building"] = Field(
        description="current: made from the layers as they are; stale: a layer changed since (reason); building: its successor is being made."
    )
    artifact: ArtifactOut | None = Field(description="The newest dressed character, stale or not.")
    reason: str | None = Field(description="Why it is stale, and what makes it current again.")
    job: JobOut | None = Field(description="The dress job of the current layers, if there is one.")


class SessionDetail(SessionOut):
    layers: list[LayerSummary]
    character: ArtifactOut | None = Field(
        description="The dressed character of the layers as they are (None while the newest is stale: see character_status)."
    )
    character_status: CharacterStatus | None = Field(
        None, description="The newest dressed character and whether it is current."
    )


class CaptureStarted(BaseModel):
    scan: ScanOut
    job: JobOut = Field(description="The capture job (follow it, or the capture.progress events).")


class RotationUploaded(BaseModel):
    scan: ScanOut
    artifact: ArtifactOut = Field(description="The stored rotation.")
    jobs: list[JobOut] = Field(description="The processing the upload queued.")


class ScanDetail(ScanOut):
    jobs: list[JobOut]
    artifacts: dict[str, ArtifactOut] = Field(
        description="kind -> artifact: the rotation and what each stage made from it."
    )


class ScanReprocessed(BaseModel):
    scan: ScanOut
    jobs: list[JobOut]


class ErrorOut(BaseModel):
    """Every refused request answers with this body (a malformed one with FastAPI's list of
    validation errors, HTTP 422)."""

    detail: str = Field(description="What is wrong and, where there is one, what to do about it.")


ERROR_RESPONSES: dict[int | str, dict] = {
    400: {"model": ErrorOut, "description": "A malformed request: a bad path, cursor or range"},
    401: {"model": ErrorOut, "description": "No token, or not a valid one"},
    403: {"model": ErrorOut, "description": "The token's role may not do this"},
    404: {"model": ErrorOut, "description": "No such resource (or not visible to this token)"},
    409: {"model": ErrorOut, "description": "Not now: the resource's state does not allow it (the detail says why)"},
    413: {"model": ErrorOut, "description": "An upload larger than the station accepts"},
}


class HealthOut(BaseModel):
    status: Literal["ok", "degraded"]
    checks: dict[str, str | int] = Field(
        description="database, queue: ok or what is wrong; workers: how many are alive (when the rest is ok)."
    )
    devices: bool


class DaemonOut(BaseModel):
    id: str
    started_at: str
    recovered_scans: list[int] = Field(description="Scans failed at start: captures the previous daemon left running.")


class EmbeddedWorkerOut(BaseModel):
    pid: int | None
    restarts: int


class WorkerOut(BaseModel):
    id: str
    kind: str
    host: str
    pid: int
    state: str
    alive: bool
    started_at: str
    last_seen_at: str
    current_job_id: int | None


class QueueOut(BaseModel):
    """pending and scheduled tasks, or the error reaching the queue."""

    pending: int | None = None
    scheduled: int | None = None
    error: str | None = None


class SystemOut(BaseModel):
    daemon: DaemonOut
    embedded_worker: EmbeddedWorkerOut | None
    workers: list[WorkerOut]
    queue: QueueOut
    jobs: dict[str, int] = Field(description="Job state -> count.")
    settings: dict[str, Any] | None = Field(
        description="The effective settings, secrets masked (admin only; None for other roles)."
    )


class TokenOut(BaseModel):
    id: int
    name: str
    role: str
    prefix: str
    created_by: str
    created_at: str
    expires_at: str | None
    last_used_at: str | None
    revoked_at: str | None


class TokenCreated(TokenOut):
    token: str = Field(description="The secret: shown only in this answer.")


class WebhookOut(BaseModel):
    id: int
    url: str
    event_types: list[str]
    active: bool
    last_event_id: int
    created_by: str
    created_at: str


class WebhookCreated(WebhookOut):
    secret: str = Field(description="The HMAC key: shown only in this answer.")


class DeliveryOut(BaseModel):
    id: int
    webhook_id: int
    event_id: int
    state: str
    attempts: int
    last_status: int | None
    last_error: str | None
    next_attempt_at: str | None
    delivered_at: str | None


class AuditOut(BaseModel):
    id: int
    at: str
    token_id: int | None
    actor: str
    action: str
    target: str
    status: int
    client: str
    detail: dict[str, Any]


class BoothRun(BaseModel):
    """What runs on the booth: a capture (scan, session, layer, angle, frames, phase) or a calibration."""

    kind: str = Field(description="capture or calibrate.")
    job_id: int
    started_at: str
    fraction: float = Field(
        description="A capture's progress: angle_deg over degrees (the turn the frames read cover), what its job row and events say too."
    )
    scan_id: int | None = None
    session_id: int | None = None
    layer: int | None = None
    angle_deg: float | None = Field(
        None,
        description="Degrees of the turn covered by the frames read so far (0 to degrees; the platter may be ahead).",
    )
    platter_deg: float | None = Field(
        None, description="Degrees the platter has turned in this rotation (its status reports)."
    )
    degrees: float | None = Field(None, description="The turn commanded, degrees.")
    frames: int | None = Field(None, description="Frames received so far.")
    phase: str | None = None
    message: str | None = Field(None, description="The capture job's message (the same text as its row).")
    live_fusion_pid: int | None = Field(
        None,
        description="The process fusing this capture's frames as they come (station.live_fusion), when live fusion is on.",
    )


class CameraStatus(BaseModel):
    spec: str
    virtual: bool
    subject_dir: str | None
    subject_ready: bool
    subject_error: str | None
    layers_available: int | None
    subject_garments: list[str] | None = Field(
        None,
        description="The garments the virtual subject wears, innermost first: a plan must be these or a prefix of them.",
    )


class TurntableStatus(BaseModel):
    spec: str
    connected: bool
    state: str | None
    angle_deg: float | None
    firmware: str | None


class DevicesOut(BaseModel):
    owns_devices: bool
    busy: bool
    current: BoothRun | None
    camera: CameraStatus
    turntable: TurntableStatus
    time_scale: float
    fps: float
    capture_seconds: float
    last_error: str | None
    calibration_angles_deg: list[float] = Field(
        default_factory=list, description="The board angles a calibration run takes, degrees from where it stands."
    )


class Aborted(BaseModel):
    aborted: BoothRun = Field(description="What was running (it fails with the reason).")


class CalibrationOut(BaseModel):
    id: int
    created_at: str
    source: str
    residual_mm: float
    views: int
    active: bool
    created_by: str
    doc: dict[str, Any] = Field(
        description=f"The calibration document (kind {CALIBRATION_KIND}: direction, centre_m, residual_mm, views, angles_deg, ...)."
    )


class CalibrationStarted(BaseModel):
    job: JobOut


class EventOut(BaseModel):
    id: int
    type: str
    at: str
    session_id: int | None
    data: dict[str, Any] = Field(description="What the event type carries (station.service.events).")


class ClipOut(BaseModel):
    """A motion clip the animation can use: one of the station's library (``mocap_dir``) or one
    uploaded to the session."""

    id: str = Field(description="What POST .../animations names: the library file name, or upload:<artifact id>.")
    name: str
    source: Literal["library", "upload"]
    artifact_id: int | None = Field(
        description="The clip artifact (uploads; a library clip gets one once it is animated)."
    )
    frames: int | None
    fps: float | None
    duration_s: float | None = Field(description="Time of the last frame, seconds.")
    joints: int | None
    warnings: list[str] = Field(
        description="What the parser recovered from (a frame count that does not match the rows, ...)."
    )
    error: str | None = Field(
        description="Why the clip cannot be used (a library file the parser refuses); None when it can."
    )


class AnimationCreate(_In):
    clip: str = Field(
        min_length=1,
        max_length=140,
        pattern=CLIP_ID_PATTERN,
        description="A clip id from GET .../clips: a library file name or upload:<artifact id>.",
    )
    modes: list[Literal["lbs", "physics", "blend"]] = Field(default_factory=lambda: ["lbs", "physics", "blend"], min_length=1, max_length=3,
                                                            description="lbs (skinning only), physics (cloth simulation only), blend (Eq. 8); one bake and glTF each.")  # fmt: skip
    seconds: float | None = Field(
        None,
        gt=0,
        le=600,
        description="Only the first SECONDS of the clip (default, and at most: the station's animation_max_seconds).",
    )
    weights: Literal["smooth", "paper"] = Field(
        "smooth", description="Physics weights of the blend: smooth (per vertex) or paper (Eq. 9, per garment part)."
    )

    @field_validator("modes")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError("each mode at most once")
        return v


class AnimationStarted(BaseModel):
    job: JobOut = Field(
        description="The animate job (follow it; its artifact is the animation, kind animation, one MODE/animation.glb per mode)."
    )
    clip: ClipOut
    character: ArtifactOut = Field(description="The dressed character animated (the session's newest).")
    params: dict[str, Any] = Field(description="What the bake runs with: modes, seconds, weights, fps.")


# --- non-JSON answers -----------------------------------------------------------------------------


def binary_content(*media_types: str) -> dict[str, Any]:
    """The ``content`` of an OpenAPI response whose body is a file of one of ``media_types``."""
    return {m: {"schema": {"type": "string", "format": "binary"}} for m in media_types}


EVENT_STREAM = {
    "text/event-stream": {
        "schema": {
            "type": "string",
            "description": "Server-sent events: `id:` the event id, `event:` its type, `data:` the event as JSON (EventOut).",
        }
    }
}
