"""Benchmarks: each prints progress lines and, as its last line, one JSON object of figures.

Speed figures are medians over repeated runs, with a peer measured in the same process so that the
ratio means something on a noisy machine.  Benchmarks never fail on a missed target: the JSON says.
"""

from __future__ import annotations

import json
import statistics
import time

import numpy as np


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm caches
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1000.0


def body_model(repeats: int = 50) -> dict:
    """Accuracy of the PCA and MVC joints on held-out anny bodies, and full-body LBS time."""
    from pipeline.body.model import BodyModel, load_heldout

    model = BodyModel.load()
    ho = load_heldout()
    verts = ho["vertices"].astype(np.float64)
    betas = model.project(verts)
    rec = model.shape(betas)
    pca_err = np.linalg.norm(rec - verts, axis=2) * 1000  # (N, V) mm
    print(f"PCA reconstruction of {len(verts)} held-out bodies: mean {pca_err.mean():.2f} mm")

    mvc_j = np.einsum("jv,nvc->njc", model.mvc, verts)
    joint_err = np.linalg.norm(mvc_j - ho["joints"], axis=2) * 1000  # (N, J) mm
    print(f"MVC joints vs anny's: mean {joint_err.mean():.2f} mm, max {joint_err.max():.2f} mm")
    worst = np.argsort(-joint_err.mean(0))[:3]
    print("  worst joints: " + ", ".join(f"{model.joint_names[j]} {joint_err[:, j].mean():.1f} mm" for j in worst))

    rng = np.random.default_rng(0)
    b = rng.normal(size=model.n_shape)
    rest = model.shape(b)
    J = model.joints(b)
    pose = rng.normal(0, 0.3, (model.n_joints, 3))

    def lbs():
        G = model.joint_transforms(pose, J)
        model.skin(rest, model.skinning_matrices(G, J))

    # Peer: the same skinning with a dense (V, J) weight matrix, the textbook formulation.
    W = np.zeros((model.n_vertices, model.n_joints))
    np.add.at(W, (np.arange(model.n_vertices)[:, None], model.skin_indices), model.skin_weights)

    def lbs_dense():
        G = model.joint_transforms(pose, J)
        A = model.skinning_matrices(G, J)
        M = np.einsum("vj,jcd->vcd", W, A)
        np.einsum("vcd,vd->vc", M[..., :3], rest) + M[..., 3]

    lbs_ms = _median_ms(lbs, repeats)
    dense_ms = _median_ms(lbs_dense, repeats)
    print(f"LBS {model.n_vertices} vertices, {model.n_joints} joints: {lbs_ms:.2f} ms/frame (dense peer {dense_ms:.2f} ms)")
    return {
        "bench": "body-model",
        "heldout_bodies": int(len(verts)),
        "pca_components": int(model.n_shape),
        "pca_heldout_mean_mm": round(float(pca_err.mean()), 3),
        "pca_heldout_p95_mm": round(float(np.percentile(pca_err, 95)), 3),
        "mvc_joint_mean_mm": round(float(joint_err.mean()), 3),
        "mvc_joint_max_mm": round(float(joint_err.max()), 3),
        "lbs_ms_per_frame": round(lbs_ms, 3),
        "lbs_dense_peer_ms_per_frame": round(dense_ms, 3),
        "lbs_speedup_vs_dense": round(dense_ms / lbs_ms, 2),
        "vertices": int(model.n_vertices),
        "repeats": repeats,
    }


def fusion(seconds: float = 30.0, fps: float = 30.0, time_scale: float = 10.0) -> dict:
    """A full rotation through capture (virtual camera, simulated turntable, time-scaled) and
    fusion, naked and wearing three layers; accuracy against the virtual subject's ground truth."""
    import tempfile
    from pathlib import Path

    from pipeline.fusion import Fusion, FusionSettings
    from pipeline.rotation import read_rotation
    from pipeline.scan_accuracy import scan_accuracy, visible_samples
    from pipeline.synth.subject import make_subject, read_scan, write_subject
    from station.capture import CaptureSettings, capture_rotation
    from station.rig import open_camera, open_turntable

    results = {}
    with tempfile.TemporaryDirectory(prefix="layerscan-bench-") as tmp:
        subject = Path(tmp) / "subject"
        write_subject(make_subject(1, ["tshirt", "trousers", "coat"]), subject, preview=False)
        for layer, name in ((0, "naked"), (3, "three_layers")):
            rot_dir = Path(tmp) / f"rotation_{layer}"
            print(f"{name}: capturing a {seconds:.0f} s rotation at {fps:.0f} frames/s (time scale {time_scale})", flush=True)
            with open_turntable("simulated", time_scale) as (tt, sim):
                with open_camera(f"virtual:{subject}:{layer}", tt, sim, time_scale=time_scale, fps=fps) as cam:
                    capture_rotation(cam, tt, rot_dir, CaptureSettings(seconds=seconds, time_scale=time_scale))
            rotation = read_rotation(rot_dir)
            frames = list(rotation.frames())  # read first: the timing is fusion's, not the disk's
            fu = Fusion(rotation.K, rotation.width, rotation.height, rotation.camera_to_turntable, FusionSettings())
            per_frame = []
            for f in frames:
                t = time.perf_counter()
                fu.add(f.depth, f.color, f.angle_deg)
                per_frame.append(time.perf_counter() - t)
            t = time.perf_counter()
            scan = fu.finish()
            ready = time.perf_counter() - t
            truth_scan = read_scan(subject, layer)
            truth = [(np.asarray(m.vertices), np.asarray(m.faces)) for m in truth_scan.meshes]
            vis = visible_samples(truth, rotation.K, rotation.width, rotation.height, rotation.camera_to_turntable, np.arange(0, 360, 10))
            acc = scan_accuracy(scan.vertices, scan.faces, truth, vis)
            fusion_s = float(sum(per_frame))
            results[name] = {
                **acc,
                "drift_deg": None if scan.meta["loop_drift_deg"] is None else round(abs(scan.meta["loop_drift_deg"]), 4),
                "frames": len(frames),
                "frames_integrated": scan.meta["frames_integrated"],
                "fusion_seconds": round(fusion_s, 3),
                "median_ms_per_frame": round(statistics.median(per_frame) * 1000, 2),
                "mesh_ready_seconds": round(ready, 3),
                "vertices": scan.meta["vertices"],
            }
            print(f"{name}: {json.dumps(results[name])}", flush=True)
    worst = {
        "mean_error_mm": max(r["mean_error_mm"] for r in results.values()),
        "p95_error_mm": max(r["p95_error_mm"] for r in results.values()),
        "completeness": min(r["completeness"] for r in results.values()),
        "drift_deg": max((r["drift_deg"] or 0.0) for r in results.values()),
        "fusion_seconds": max(r["fusion_seconds"] for r in results.values()),
        "mesh_ready_seconds": max(r["mesh_ready_seconds"] for r in results.values()),
    }
    out = {
        "bench": "fusion",
        **worst,
        "rotation_seconds": seconds,
        "realtime_ratio": round(worst["fusion_seconds"] / seconds, 3),
        "subjects": results,
    }
    out["targets_met"] = {
        "mean_error_mm<=2": out["mean_error_mm"] <= 2.0,
        "p95_error_mm<=5": out["p95_error_mm"] <= 5.0,
        "completeness>=0.98": out["completeness"] >= 0.98,
        "drift_deg<=0.5": out["drift_deg"] <= 0.5,
        "realtime_ratio<=1": out["realtime_ratio"] <= 1.0,
        "mesh_ready_seconds<=5": out["mesh_ready_seconds"] <= 5.0,
    }
    return out


BENCHMARKS = {"body-model": body_model, "fusion": fusion}


def run(name: str) -> dict:
    if name not in BENCHMARKS:
        raise KeyError(f"unknown benchmark {name!r}; available: {', '.join(BENCHMARKS)}")
    result = BENCHMARKS[name]()
    print(json.dumps(result))
    return result
