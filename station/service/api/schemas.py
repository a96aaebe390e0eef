"""Request and response bodies of the API (separate models to create, update and read a resource)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _garment_names(v: list[str]) -> list[str]:
    from pipeline.synth.garments import CATALOGUE

    out = []
    for g in v:
        key = g.strip().lower()
        if key not in CATALOGUE:
            raise ValueError(f"unknown garment {g!r}; choose from: {', '.join(CATALOGUE)}")
        out.append(key)
    return out


class SessionCreate(_In):
    name: str = Field(min_length=1, max_length=200, description="Who is scanned (a label; no personal data needed).")
    subject_ref: str | None = Field(None, max_length=200, description="The studio's own id for the subject.")
    notes: str = Field("", max_length=10000)
    garments: list[str] = Field(default_factory=list, max_length=20, description="Planned garments, innermost first: layer K is captured wearing the first K.")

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
    layers: list[dict[str, Any]] | None = None


class CaptureCreate(_In):
    layer: int = Field(ge=0, le=20, description="0 = naked; K = wearing K garments.")
    garment: str | None = Field(None, max_length=64, description="The garment added for this layer (default: from the session's plan).")
    seconds: float | None = Field(None, ge=1.0, le=600.0, description="Duration of the revolution (default: the station's capture_seconds).")


class TokenCreate(_In):
    name: str = Field(min_length=1, max_length=120)
    role: Literal["asset", "reviewer", "operator", "admin"]
    expires_in_days: float | None = Field(None, gt=0, le=3650)


class WebhookCreate(_In):
    url: str = Field(min_length=8, max_length=1000)
    secret: str | None = Field(None, min_length=16, max_length=128, description="HMAC key (default: generated and returned once).")
    event_types: list[str] = Field(default_factory=list, max_length=50, description="Event type prefixes (scan., job.succeeded, ...); empty = all.")


class CalibrationUpload(BaseModel):
    """A ``station calibrate`` document (kind layerscan.axis_calibration)."""

    model_config = ConfigDict(extra="allow")
    kind: Literal["layerscan.axis_calibration"]
    direction: list[float] = Field(min_length=3, max_length=3)
    centre_m: list[float] = Field(min_length=3, max_length=3)
    residual_mm: float
    views: int = Field(ge=3)
    angles_deg: list[float]


class Page(BaseModel):
    items: list[dict[str, Any]]
    next_cursor: int | None


# --- typed resources (the review routes answer with these) ---------------------------------------


class JobOut(BaseModel):
    id: int
    kind: str
    session_id: int | None
    scan_id: int | None
    layer: int
    state: str
    progress: float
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
    state: str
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
    state: Literal["in_review", "approved", "extracting"] = Field(description="extracting: a submitted correction is being re-extracted.")
    scan_id: int
    scan_version: int
    vertices: list[list[float]] = Field(description="(V, 3) paint-mesh vertices, metres, the scan's frame.")
    quads: list[list[int]] = Field(description="(P, 4) quads; a triangle repeats its last index: [a, b, c, c].")
    labels: list[int] = Field(description="(V,) 1 = the new garment, 0 = not (skin or a lower layer).")
    garment_vertices: int
    garment_artifact_id: int
    scan_artifact_id: int | None
    approved_version: int | None
    versions: list[int] = Field(description="Every garment version of this scan: the extracted one, then each correction.")
    confidence: float | None = None


class SegmentationSubmit(_In):
    base_version: int = Field(ge=1, le=2**31 - 1, description="The version the labels were painted on (GET's version).")
    labels: list[Literal[0, 1]] = Field(min_length=1, max_length=1_000_000, description="(V,) painted labels, one per paint-mesh vertex: 1 = garment.")


class SegmentationSubmitted(BaseModel):
    job: JobOut = Field(description="The re-extraction; its artifact is the new garment version.")
    correction: ArtifactOut = Field(description="The painted labels, stored as they were sent.")
    base_version: int


class SegmentationApprove(_In):
    version: int = Field(ge=1, le=2**31 - 1, description="The garment version approved (GET's version).")


class SegmentationApproved(BaseModel):
    scan: ScanOut
    garment: ArtifactOut
    jobs: list[JobOut] = Field(description="What the approval started: the next layer's extraction, the dressed character.")
    layers_to_approve: list[int] = Field(description="Garment layers still to be approved before the dressed character is made.")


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
