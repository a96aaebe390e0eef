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
