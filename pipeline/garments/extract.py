"""Garment layer k from scan k: align, segment, skin, bring to rest, split off the free part.

The stages, in the order of the flow (each in its own module):

1. ``align.py``: the character dressed up to layer k-1 (the previous scan, skinned) posed inside
   scan k by articulated ICP with the body kept inside (Eq. 5-6); the data term uses the parts the
   new garment's template says it does not cover.
2. ``templates.py``: the garment type's template transferred to scan k by the nearest vertex of the
   aligned body (Sec. 6.2).
3. ``segment.py``: the automatic refinement (offset from the previous layer, colour change, a
   graph cut) and the hem curves.
4. here: skin weights for scan k from the aligned body model (``pipeline.body.rig``), the garment
   re-posed to the character's rest placement, and its free part (``layer.py``).

Scan k, skinned, is returned too: it is the surface "dressed up to layer k" the next layer aligns.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.spatial

from pipeline.body.model import BodyModel
from pipeline.body.rig import RiggedBody, _dense_weights, sparse_influences, transfer_weights
from pipeline.garments.align import AlignError, Alignment, AlignSettings, align_to_scan
from pipeline.garments.skinned import GarmentLayer, SkinnedSurface
from pipeline.garments.layer import split_free
from pipeline.garments.segment import GarmentCut, Segmentation, SegmentSettings, cut_garment, segment_garment
from pipeline.garments.templates import GARMENT_TYPES, OUT, spec, template
from pipeline.layering import Surface
from pipeline.progress import Progress, part, silent

# Body parts no garment type covers: where the same-person check compares the scans.
UNCOVERED_PARTS = ("head", "hand_l", "hand_r", "foot_l", "foot_r")


@dataclasses.dataclass(frozen=True)
class ExtractSettings:
    """Settings of the stages, and when to flag the result.

    Attributes:
        align, segment: see :class:`AlignSettings`, :class:`SegmentSettings`.
        min_confidence: a type score below this is flagged as a likely wrong garment type.
        max_stature_change: the scan's height may differ from the previous scan's by this, metres
            (more: not the same person, or not standing).
    """

    align: AlignSettings = AlignSettings()
    segment: SegmentSettings = SegmentSettings()
    min_confidence: float = 0.75
    max_stature_change: float = 0.06


@dataclasses.dataclass
class ScanMesh:
    """Scan k as fused: vertices (N, 3), faces (F, 3), normals (N, 3), colours (N, 3) uint8, scan frame."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray


@dataclasses.dataclass
class Extraction:
    """What extracting layer k gives.

    Attributes:
        layer: the :class:`GarmentLayer` (rest placement, not yet layered).
        segmentation: labels, hems, evidence and scores on scan k.
        alignment: the character posed inside scan k.
        scan_surface: scan k skinned, at placement (theta_k, T_k): the next layer's "previous".
        garment_faces: (M,) scan face ids of the garment.  garment_vertex_ids: (N_g,) scan vertex ids.
        warnings: what looked wrong (low confidence, a hem count the type does not have).
        figures: timings and counts.
    """

    layer: GarmentLayer
    segmentation: Segmentation
    alignment: Alignment
    scan_surface: SkinnedSurface
    garment_faces: np.ndarray
    garment_vertex_ids: np.ndarray
    warnings: list[str]
    figures: dict


class CorruptScan(ValueError):
    """The scan's vertices are not a surface: not finite, or piled up at one point."""


def check_scan_vertices(vertices: np.ndarray, max_share: float = 0.001) -> None:
    """Refuse a scan whose vertices are not a surface: more than ``max_share`` of them not finite,
    at the origin (within 1 micrometre) or at exactly the position of another vertex.

    A fused scan has one vertex per place (fusion merges duplicates), and none at the platter's
    centre on its top (the person stands around it).  A bench run fused a scan whose 66,364
    vertices all came back within 1e-12 m of the origin (memory open3d had freed, in
    ``pipeline.fusion.clean_mesh``): by its height it was "not the same person"; one whose
    vertices turn to zeros past some index is as tall as the person and fails the same-person
    check instead.  Either is a broken fusion, to be fused again, not a different person.

    Raises:
        CorruptScan: with how many vertices are bad.
    """
    V = np.asarray(vertices, dtype=np.float64)
    n = len(V)
    finite = np.isfinite(V).all(1)
    origin = finite & (np.linalg.norm(np.where(finite[:, None], V, 0.0), axis=1) < 1e-6)
    _, first = np.unique(V[finite], axis=0, return_index=True)
    repeated = int(finite.sum()) - len(first)
    bad = int((~finite).sum()) + int(origin.sum()) + repeated
    if n and bad > max_share * n:
        raise CorruptScan(
            f"the scan is corrupt: of its {n} vertices {int((~finite).sum())} are not finite, {int(origin.sum())} lie at the "
            f"origin and {repeated} repeat another's position (a fused scan has none of these). Fuse the rotation again"
        )


def body_surface(body: RiggedBody) -> SkinnedSurface:
    """The rigged naked scan as a :class:`SkinnedSurface` (captured at its fitted placement)."""
    return SkinnedSurface(
        body.vertices, body.faces, body.colors, body.skin_indices, body.skin_weights, body.pose, body.global_transform
    )


# Where each step of an extraction starts in its 0..1: the steps' shares of the time here (a
# FAST t-shirt scan: alignment 9.1 s on a busy machine, 3.5 s idle; the cut 0.43 s; skinning
# and rest pose 0.21 s).
STEP_SHARES = {"cut": 0.93, "rest": 0.97}


def extract_garment(
    model: BodyModel,
    body: RiggedBody,
    previous: SkinnedSurface,
    scan: ScanMesh,
    garment: str,
    index: int,
    settings: ExtractSettings = ExtractSettings(),
    progress: Progress | None = None,
) -> Extraction:
    """Extract garment layer ``index`` from scan k (see the module docstring).

    Args:
        model: the body model.  body: the rigged naked scan (its fit gives shape and the rest placement).
        previous: the surface dressed up to layer k-1 (``body_surface(body)`` for the first garment,
            else the previous layer's ``scan_surface``).
        scan: scan k.  garment: its type (``templates.GARMENT_TYPES``).  index: k.
        progress: ``progress(fraction 0..1, message)`` through the alignment's iterations and as
            each later step starts (:data:`STEP_SHARES`).
    Returns:
        :class:`Extraction`.
    Raises:
        AlignError: a scan of a different person.  NoNewGarment: nothing new was put on.
        CorruptScan: the scan's vertices are not a surface (:func:`check_scan_vertices`).
        ValueError: an unknown garment type, or a scan that is not a triangle mesh.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    gs = spec(garment)
    s = settings
    V = np.asarray(scan.vertices, dtype=np.float64)
    F = np.asarray(scan.faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError(
            f"the scan must be a triangle mesh: vertices (N, 3) and faces (F, 3), got {V.shape} and {F.shape}"
        )
    check_scan_vertices(V)
    betas = body.betas
    warnings: list[str] = []
    stature_prev = float(np.ptp(previous.vertices[:, 1]))
    stature = float(np.ptp(V[:, 1]))
    if abs(stature - stature_prev) > s.max_stature_change:
        raise AlignError(
            f"this scan is {stature:.2f} m tall and the previous one {stature_prev:.2f} m: not the same person standing on the "
            f"platter (scans of one person differ by less than {100 * s.max_stature_change:.0f} cm). Scan the same person, "
            "or fit a new body for this one"
        )
    report = progress or silent
    # 1. Align (Eq. 5-6), the data term on what the new garment does not cover.
    report(0.0, f"aligning the body inside scan {index} (articulated ICP, the body kept inside)")
    t = time.perf_counter()
    tpl = template(model, gs.name)
    prev_model, _ = model.posed(betas, previous.pose, previous.transform)
    _, near_prev = scipy.spatial.cKDTree(prev_model).query(previous.vertices, workers=2)
    data_mask = tpl[near_prev] == OUT
    check_mask = np.isin(np.asarray(model.part_names)[model.part_labels[near_prev]], UNCOVERED_PARTS)
    scan_surface = Surface(V, F)
    alignment = align_to_scan(model, betas, previous, body_surface(body), scan_surface, data_mask, s.align, check_mask=check_mask,
                              progress=part(report, 0.0, STEP_SHARES["cut"]))  # fmt: skip
    t_align = time.perf_counter() - t
    # 2-3. Template transfer and the automatic refinement.
    report(
        STEP_SHARES["cut"], f"cutting the {gs.name} out: template, offset from the layer below, colour edges, graph cut"
    )
    t = time.perf_counter()
    _, nearest = scipy.spatial.cKDTree(alignment.body_vertices).query(V, workers=2)
    templates = {name: template(model, name)[nearest] for name in GARMENT_TYPES}
    prev_posed = Surface(alignment.surface, previous.faces)
    _, near_c = scipy.spatial.cKDTree(alignment.surface).query(V, workers=2)
    seg = segment_garment(
        V, F, scan.colors, templates[gs.name], prev_posed, previous.colors[near_c], gs.name, templates, s.segment
    )
    t_segment = time.perf_counter() - t
    # 4. Skin weights for scan k, the garment at rest, its free part.
    report(STEP_SHARES["rest"], f"skin weights and the {gs.name} at rest")
    t = time.perf_counter()
    W, _ = transfer_weights(V, F, alignment.body_vertices, model.faces, _dense_weights(model))
    sidx, sw = sparse_influences(W)
    scan_skinned = SkinnedSurface(
        V, F.astype(np.int32), np.asarray(scan.colors, dtype=np.uint8), sidx, sw, alignment.pose, alignment.transform
    )
    layer = layer_from_cut(model, body, scan_skinned, seg.garment, gs.name, index, seg.confidence)
    t_rest = time.perf_counter() - t
    # Flags.
    conf = seg.confidence
    best = max(seg.type_scores, key=seg.type_scores.get)
    if conf < s.min_confidence:
        hint = (
            f"; it looks more like a {best} ({seg.type_scores[best]:.2f})"
            if best != gs.name and seg.type_scores[best] > conf
            else ""
        )
        warnings.append(
            f"low confidence {conf:.2f} that this is a {gs.name}: where the scan shows a new garment does not match the {gs.name} "
            f"template{hint}. Check the garment type, or review the segmentation"
        )
    if gs.openings is not None and len(seg.hems) != gs.openings:
        warnings.append(
            f"the {gs.name} has {len(seg.hems)} hem curve(s) on this scan where {gs.openings} were expected: review the segmentation"
        )
    if not seg.figures["hems_simple"]:
        warnings.append("a hem curve touches itself or another: review the segmentation")
    figures = {
        "align_seconds": round(t_align, 3), "segment_seconds": round(t_segment, 3), "rest_seconds": round(t_rest, 3),
        "seconds": round(time.perf_counter() - t0, 3), "cpu_seconds": round(time.process_time() - c0, 3), "garment_vertices": int(len(layer.vertices)), "garment_faces": int(len(layer.faces)),
        "free_vertices": int(layer.free.sum()), "best_type": best,
    }  # fmt: skip
    return Extraction(
        layer,
        seg,
        alignment,
        scan_skinned,
        np.flatnonzero(seg.face_labels),
        np.flatnonzero(seg.labels),
        warnings,
        figures,
    )


def layer_from_cut(
    model: BodyModel,
    body: RiggedBody,
    scan: SkinnedSurface,
    cut: GarmentCut,
    garment: str,
    index: int,
    confidence: float,
    version: int = 1,
) -> GarmentLayer:
    """The GarmentLayer of a cut on a skinned scan: colours interpolated along the cut edges, skin
    weights of the nearer scan vertex, re-posed to the rest placement, free part split off."""
    gs = spec(garment)
    near = cut.nearest_source()
    colors = np.clip(np.round(cut.interpolate(scan.colors)), 0, 255).astype(np.uint8)
    garment_scan = SkinnedSurface(
        cut.vertices, cut.faces, colors, scan.skin_indices[near], scan.skin_weights[near], scan.pose, scan.transform
    )
    rest = garment_scan.posed(model, body.betas, body.pose, body.global_transform)
    if gs.free_part:
        rest_model, rest_joints = model.posed(body.betas, body.pose, body.global_transform)
        free = split_free(model, rest, rest_model, rest_joints)
    else:
        free = np.zeros(len(rest), dtype=bool)
    return GarmentLayer(
        index=int(index), type=gs.name, thickness=gs.thickness, vertices=rest, faces=cut.faces, colors=colors,
        skin_indices=garment_scan.skin_indices, skin_weights=garment_scan.skin_weights, free=free, scanned_vertices=cut.vertices,
        pose=scan.pose, transform=scan.transform, confidence=float(confidence), version=int(version),
    )  # fmt: skip


def reextract(model: BodyModel, body: RiggedBody, scan: SkinnedSurface, labels: np.ndarray, garment: str, index: int, version: int,
              settings: SegmentSettings = SegmentSettings()) -> tuple[GarmentLayer, Segmentation]:  # fmt: skip
    """The layer again from corrected labels on scan k (a reviewer's painting, ``remesh.labels_from_paint``).

    Args:
        scan: the layer's skinned scan (its ``scan_surface``, with the aligned placement).
        labels: (N,) bool per scan vertex.  version: the new artifact version.
    Raises:
        ValueError: no vertex is labelled garment, or the labels do not match the scan.
    """
    labels = np.asarray(labels, dtype=bool)
    if labels.shape != (len(scan.vertices),):
        raise ValueError(f"labels must be one per scan vertex, ({len(scan.vertices)},); got {labels.shape}")
    if not labels.any():
        raise ValueError("the corrected labels mark no garment at all")
    seg = cut_garment(scan.vertices, scan.faces, labels, settings)
    return layer_from_cut(model, body, scan, seg.garment, garment, index, 1.0, version), seg
