"""``station bench garments``: garment layers extracted from virtual subjects scanned through the real
capture and fusion path, against the subjects' exact ground truth.

Figures (the issue's):

- ``iou_mean``, ``iou_min``: segmentation IoU per layer, area-weighted over the scan's vertices:
  the true label of a scan vertex is garment k when the nearest of the true meshes worn in scan k
  (body, garments 1..k) is garment k's;
- ``garment_error_mm``: mean distance of the extracted garment's vertices to the true garment's
  outer surface (the mean over layers; ``garment_error_max_mm`` the worst layer);
- ``penetrating_vertices``: after layering (Eq. 7), vertices of any layer inside the body or a
  lower layer, all layers of all subjects;
- ``icp_outside_max_mm``: the largest distance a body vertex lies outside the new scan after the
  articulated ICP (Eq. 5-6), with ``..._before_projection`` for the ICP's own result;
- ``layers_not_extracted``: layers whose extraction refused its scan (a different person, nothing
  new, a corrupt scan: the error is in ``per_layer``); such a layer scores IoU 0, and the layers
  above it on that subject are not attempted;
- ``check_seen_within_10mm_min``: the same-person check's worst share (where the new scan has
  surface beside the head, hands and feet), against its limit of 0.8;
- ``seconds_per_layer``: extraction of one layer (alignment, segmentation, skinning, rest pose),
  median wall clock (``cpu_seconds_per_layer`` the process CPU time beside it: the machine is
  shared); layering is timed separately (``dress_seconds``).

Every subject is fused from its own rotations (about a minute per scan here), so the whole bench
takes a quarter of an hour; ``LAYERSCAN_BENCH_GARMENT_SEEDS=4 station bench garments`` runs only
the five-layer subject. ``LAYERSCAN_BENCH_GARMENT_DIR=DIR`` works in DIR instead of a temporary
folder and keeps it; a scan already fused there (``subject_S/scan_K.ply``) is read back instead of
fused again (the JSON says ``"reused_scans"``), for working on extraction and layering alone.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import numpy as np

# Virtual subjects wearing 1 to 5 layers, in orders people wear them (seed, garments innermost first).
SUBJECTS = (
    (5, ("trousers",)),
    (2, ("tshirt", "skirt", "coat")),
    (1, ("tshirt", "trousers", "longsleeve", "coat")),
    (4, ("tshirt", "trousers", "skirt", "longsleeve", "coat")),
)


def truth_labels(
    scan_vertices: np.ndarray, truth_meshes: list[tuple[np.ndarray, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) index of the nearest true mesh per scan vertex (0 = body, i = garment i) and (N,) its distance, metres."""
    from pipeline.scan_accuracy import distance_to

    d = np.stack([distance_to(scan_vertices, [m]) for m in truth_meshes])
    return np.argmin(d, axis=0), d.min(0)


def iou(pred: np.ndarray, true: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Intersection over union of two (N,) bool labellings, weighted (e.g. by vertex area)."""
    w = np.ones(len(pred)) if weights is None else weights
    union = float(w[pred | true].sum())
    return float(w[pred & true].sum()) / union if union > 0 else 1.0


def evaluate_extraction(
    ex, scan_vertices, scan_faces, truth_meshes, index: int, true_free: np.ndarray | None = None
) -> dict:
    """One extracted layer against the truth of its scan: IoU, garment error (mm), free-part agreement."""
    from pipeline.garments.segment import vertex_areas
    from pipeline.scan_accuracy import distance_to

    nearest, _ = truth_labels(scan_vertices, truth_meshes)
    true = nearest == index
    area = vertex_areas(np.asarray(scan_vertices, float), np.asarray(scan_faces))
    out = {
        "iou": round(iou(ex.segmentation.labels, true, area), 4),
        "iou_vertices": round(iou(ex.segmentation.labels, true), 4),
        "garment_error_mm": round(
            float(distance_to(ex.layer.scanned_vertices, [truth_meshes[index]]).mean() * 1000), 3
        ),
        "hems": len(ex.segmentation.hems),
        "hems_simple": bool(ex.segmentation.figures["hems_simple"]),
        "confidence": round(ex.layer.confidence, 4),
        "icp_outside_max_mm": ex.alignment.figures["body_max_outside_mm_after"],
        "icp_outside_max_mm_before_projection": ex.alignment.figures["body_max_outside_mm_before"],
        "icp_body_outside_1mm_before_projection": ex.alignment.figures["body_outside_1mm_before"],
        "check_seen": ex.alignment.figures["check_seen"],
        "check_seen_within_10mm": ex.alignment.figures["check_seen_within_10mm"],
        "check_seen_p90_mm": ex.alignment.figures["check_seen_p90_mm"],
        "data_mean_mm": ex.alignment.figures["data_mean_mm"],
        "seconds": ex.figures["seconds"],
        "cpu_seconds": ex.figures["cpu_seconds"],
    }
    if true_free is not None and ex.layer.free.any() | true_free.any():
        import scipy.spatial

        tv = truth_meshes[index][0]
        _, nn = scipy.spatial.cKDTree(tv).query(ex.layer.scanned_vertices)
        out["free_agreement"] = round(float((ex.layer.free == true_free[nn]).mean()), 4)
    return out


def garments(subjects=None) -> dict:
    """Every layer of every subject in :data:`SUBJECTS` (or of those whose seeds the environment
    variable ``LAYERSCAN_BENCH_GARMENT_SEEDS`` lists, comma-separated: each subject costs minutes of
    fusion): fit the naked scan, extract each garment, dress."""
    import contextlib
    import os
    import shutil
    import tempfile
    import types

    if subjects is None:
        seeds = [int(x) for x in os.environ.get("LAYERSCAN_BENCH_GARMENT_SEEDS", "").split(",") if x.strip()]
        subjects = tuple(s for s in SUBJECTS if s[0] in seeds) if seeds else SUBJECTS
        if not subjects:
            raise KeyError(
                f"LAYERSCAN_BENCH_GARMENT_SEEDS names none of the bench's subjects ({', '.join(str(s[0]) for s in SUBJECTS)})"
            )

    from pipeline.body.model import BodyModel
    from pipeline.fusion import write_scan
    from pipeline.synth.subject import make_subject, read_scan, write_subject
    from station.body import fit_scan_file
    from station.garments import dress_files, extract_garment_files
    from station.virtual_scan import capture_and_fuse

    from station.body import read_scan_file

    model = BodyModel.load()
    layers, dressed, seconds = [], [], []
    keep = os.environ.get("LAYERSCAN_BENCH_GARMENT_DIR", "").strip()
    reused = 0
    with (
        contextlib.nullcontext(keep) if keep else tempfile.TemporaryDirectory(prefix="layerscan-bench-garments-") as tmp
    ):
        for seed, names in subjects:
            root = Path(tmp) / f"subject_{seed}"
            subj = make_subject(seed, list(names), model=model)
            if not (root / "subject" / "manifest.json").exists():
                write_subject(subj, root / "subject", preview=False)
            scans = []
            for k in range(len(names) + 1):
                t = time.perf_counter()
                if keep and (root / f"scan_{k}.ply").exists():
                    v, f, _, _ = read_scan_file(root / f"scan_{k}.ply")
                    scans.append(types.SimpleNamespace(vertices=v, faces=f))
                    reused += 1
                    continue
                shutil.rmtree(root / f"rotation_{k}", ignore_errors=True)  # a fusion cut short
                scan = capture_and_fuse(root / "subject", k, root / f"rotation_{k}")
                write_scan(scan, root / f"scan_{k}.ply")
                scans.append(scan)
                print(f"subject {seed}: scan {k} fused in {time.perf_counter() - t:.0f} s", flush=True)
            if keep:
                for d in ["body", "character", *(f"layer_{k}" for k in range(1, len(names) + 1))]:
                    shutil.rmtree(root / d, ignore_errors=True)
            fit_scan_file(root / "scan_0.ply", root / "body", model=model)
            under = []
            for k, name in enumerate(names, start=1):
                out = root / f"layer_{k}"
                try:
                    doc, ex = extract_garment_files(
                        root / "body", root / f"scan_{k}.ply", name, under, out, model=model, return_extraction=True
                    )
                except ValueError as err:  # AlignError, NoNewGarment, CorruptScan: the layer is not extracted
                    layers.append({"subject": seed, "layer": k, "type": name, "error": f"{type(err).__name__}: {err}"})
                    print(f"subject {seed} layer {k} ({name}): not extracted: {type(err).__name__}: {err}", flush=True)
                    break  # the layers above need this one under them
                truth = [(np.asarray(m.vertices), np.asarray(m.faces)) for m in read_scan(root / "subject", k).meshes]
                e = evaluate_extraction(
                    ex, scans[k].vertices, scans[k].faces, truth, k, subj.scans[k].garments[k - 1].free
                )
                e |= {"subject": seed, "layer": k, "type": name, "warnings": doc["warnings"]}
                layers.append(e)
                seconds.append(ex.figures["seconds"])
                print(f"subject {seed} layer {k} ({name}): {json.dumps(e)}", flush=True)
                under.append(out)
            if not under:
                continue
            t = time.perf_counter()
            cdoc = dress_files(root / "body", under, root / "character")
            dress_s = time.perf_counter() - t
            pen = sum(r["after"]["inside"] for r in cdoc["layering"])
            dressed.append({"subject": seed, "layers": list(names), "penetrating_vertices": pen, "dress_seconds": round(dress_s, 2),
                            "layering": cdoc["layering"]})  # fmt: skip
            print(f"subject {seed}: dressed, {pen} penetrating vertices, {dress_s:.1f} s", flush=True)
    failed = [r for r in layers if "error" in r]
    done = [r for r in layers if "error" not in r] or [{"iou": 0.0, "garment_error_mm": float("nan"), "icp_outside_max_mm": float("nan"),
                                                          "icp_outside_max_mm_before_projection": float("nan"), "cpu_seconds": float("nan")}]  # fmt: skip
    ious = [0.0 if "error" in r else r["iou"] for r in layers]  # a layer not extracted scores 0
    errs = [r["garment_error_mm"] for r in done]
    out = {
        "bench": "garments",
        "subjects": len(subjects),
        "reused_scans": reused,
        "layers": len(layers),
        "layers_not_extracted": len(failed),
        "iou_mean": round(float(np.mean(ious)), 4),
        "iou_min": round(float(np.min(ious)), 4),
        "garment_error_mm": round(float(np.mean(errs)), 3),
        "garment_error_max_mm": round(float(np.max(errs)), 3),
        "penetrating_vertices": int(sum(d["penetrating_vertices"] for d in dressed)),
        "icp_outside_max_mm": max(r["icp_outside_max_mm"] for r in done),
        "icp_outside_max_mm_before_projection": max(r["icp_outside_max_mm_before_projection"] for r in done),
        "check_seen_within_10mm_min": min(
            (r.get("check_seen_within_10mm", 1.0) for r in layers if "error" not in r), default=None
        ),
        "seconds_per_layer": round(statistics.median(seconds), 3) if seconds else None,
        "seconds_per_layer_max": round(max(seconds), 3) if seconds else None,
        "cpu_seconds_per_layer": round(statistics.median(r["cpu_seconds"] for r in done), 3),
        "dress_seconds": round(statistics.median(d["dress_seconds"] for d in dressed), 3) if dressed else None,
        "dress_seconds_max": round(max(d["dress_seconds"] for d in dressed), 3) if dressed else None,
        "per_layer": layers,
        "dressed": dressed,
    }
    out["targets_met"] = {
        "every_layer_extracted": not failed,
        "iou_min>=0.95": out["iou_min"] >= 0.95,
        "garment_error_mm<=3": out["garment_error_max_mm"] <= 3.0,
        "penetrating_vertices==0": out["penetrating_vertices"] == 0,
        "icp_outside_max_mm<=1": out["icp_outside_max_mm"] <= 1.0,
        "seconds_per_layer<=10": out["seconds_per_layer"] is not None and out["seconds_per_layer"] <= 10.0,
    }
    return out
