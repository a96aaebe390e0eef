"""Segmentation templates: per garment type, a rough labelling of the body model's vertices (paper Fig. 6).

A template gives each of the body model's V vertices one of three values:

- ``CORE`` (2): the garment type always covers it (a t-shirt covers the chest);
- ``BAND`` (1): it may or may not (sleeve length, hem height, a collar): the evidence decides;
- ``OUT`` (0): the garment type does not reach it (a t-shirt does not cover the shins).

The regions are defined once on the model's mean rest shape (A-pose) from its body-part labels,
the position along each limb (shoulder 0 .. wrist 1, hip 0 .. ankle 1) and heights relative to
the waist, hip joints and crotch, so a template is a fixed (V,) array in the model's topology that
fits every body shape and pose.  Scan vertices take the value of the nearest vertex of the aligned
body (paper Sec. 6.2): :func:`transfer`.

``other`` is the generic template for a garment the catalogue does not know: BAND everywhere but
the head, hands and feet, so the evidence alone decides.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache

import numpy as np
import scipy.spatial

from pipeline.body.model import BodyModel

OUT, BAND, CORE = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class GarmentSpec:
    """What extraction assumes about a garment type.

    Attributes:
        name: the type.
        openings: hem curves it has (neck, waist, sleeve ends, leg ends, bottom hem); None = any.
        thickness: tau, metres, the cloth thickness its layer keeps from what is below (Eq. 7).
        free_part: a skirt, dress or coat hangs free below the hips (split off for the animation).
        covers_legs_separately: trousers and shorts wrap each leg (they cannot go over a skirt).
    """

    name: str
    openings: int | None
    thickness: float
    free_part: bool = False
    covers_legs_separately: bool = False


SPECS: dict[str, GarmentSpec] = {
    s.name: s
    for s in [
        GarmentSpec("tshirt", openings=4, thickness=0.0015),
        GarmentSpec("longsleeve", openings=4, thickness=0.002),
        GarmentSpec("shorts", openings=3, thickness=0.0025, covers_legs_separately=True),
        GarmentSpec("trousers", openings=3, thickness=0.0025, covers_legs_separately=True),
        GarmentSpec("skirt", openings=2, thickness=0.002, free_part=True),
        GarmentSpec("dress", openings=4, thickness=0.002, free_part=True),
        GarmentSpec("coat", openings=4, thickness=0.005, free_part=True),
        GarmentSpec("other", openings=None, thickness=0.002),
    ]
}
GARMENT_TYPES = tuple(SPECS)


def spec(name: str) -> GarmentSpec:
    """The :class:`GarmentSpec` of a type name (case-insensitive)."""
    key = str(name).strip().lower()
    if key not in SPECS:
        raise ValueError(f"unknown garment type {name!r}; choose from: {', '.join(SPECS)}")
    return SPECS[key]


@dataclasses.dataclass(frozen=True)
class _Features:
    parts: np.ndarray  # (V,) part names
    arm: np.ndarray  # (V,) shoulder 0 .. wrist 1 (hands > 1), NaN off the arms
    leg: np.ndarray  # (V,) hip 0 .. ankle 1 (feet > 1), NaN off the legs
    y: np.ndarray  # (V,) height, metres
    y_waist: float
    y_hip: float
    y_crotch: float


@lru_cache(maxsize=4)
def _features(model: BodyModel) -> _Features:
    from pipeline.synth.garments import body_frame

    J = model.joints()
    G = model.joint_transforms(np.zeros((model.n_joints, 3)), J)
    f = body_frame(model, model.template, G[:, :3, 3])
    return _Features(f.parts, f.arm_t, f.leg_t, model.template[:, 1], f.y_waist, f.y_hip, f.y_crotch)


def _lt(a: np.ndarray, x: float) -> np.ndarray:
    return np.nan_to_num(a, nan=np.inf) < x


def template(model: BodyModel, garment: str) -> np.ndarray:
    """(V,) int8 template of ``garment`` on the body model's vertices: OUT 0, BAND 1, CORE 2."""
    name = spec(garment).name
    f = _features(model)
    p, y = f.parts, f.y
    torso = np.isin(p, ["torso_upper", "torso_lower"])
    pelvis = p == "pelvis"
    thighs = np.isin(p, ["thigh_l", "thigh_r"])
    hips = pelvis | thighs
    neck = p == "neck"
    extremities = np.isin(p, ["head", "hand_l", "hand_r", "foot_l", "foot_r"])
    above_crotch = y > f.y_crotch
    below_waist = y < f.y_waist - 0.02
    waistband = np.isin(p, ["torso_lower", "torso_upper"]) & (y < f.y_waist + 0.04)
    core = np.zeros(len(p), dtype=bool)
    band = np.zeros(len(p), dtype=bool)
    if name == "tshirt":
        core = torso | _lt(f.arm, 0.12) | (hips & (y > f.y_hip + 0.08))
        band = _lt(f.arm, 0.5) | (hips & above_crotch) | neck
    elif name == "longsleeve":
        core = torso | _lt(f.arm, 0.6) | (hips & (y > f.y_hip + 0.08))
        band = _lt(f.arm, 1.08) | (hips & above_crotch) | neck
    elif name == "shorts":
        core = (pelvis & below_waist) | _lt(f.leg, 0.15)
        band = waistband | _lt(f.leg, 0.65)
    elif name == "trousers":
        core = (pelvis & below_waist) | _lt(f.leg, 0.8)
        band = waistband | _lt(f.leg, 1.05)
    elif name == "skirt":
        core = pelvis & above_crotch & below_waist
        band = waistband | hips | _lt(f.leg, 0.85)
    elif name == "dress":
        core = torso | (pelvis & above_crotch)
        band = _lt(f.arm, 0.35) | neck | hips | _lt(f.leg, 0.85)
    elif name == "coat":
        core = torso | _lt(f.arm, 0.8) | (pelvis & above_crotch)
        band = _lt(f.arm, 1.1) | neck | hips | _lt(f.leg, 0.7)
    elif name == "other":
        band = ~extremities
    out = np.zeros(len(p), dtype=np.int8)
    out[band] = BAND
    out[core] = CORE
    return out


def transfer(labels: np.ndarray, body_vertices: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Labels of the nearest body vertex (paper Sec. 6.2).

    Args:
        labels: (V,) per body-model vertex (a template, or anything else per vertex).
        body_vertices: (V, 3) the body model aligned to the scan (posed, scan frame).
        points: (N, 3) scan vertices.
    Returns:
        (N,) the labels and (N,) int the nearest body vertex of each point.
    """
    _, nearest = scipy.spatial.cKDTree(body_vertices).query(points, workers=2)
    return np.asarray(labels)[nearest], nearest
