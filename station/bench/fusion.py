"""``station bench fusion``: a full rotation through capture and the live fusion, against the
virtual subject's ground truth."""

from __future__ import annotations

import json
import os
import time

import numpy as np


def fusion(seconds: float = 30.0, fps: float = 30.0, time_scale: float = 10.0) -> dict:
    """A full rotation through capture (virtual camera, simulated turntable, time-scaled) with the
    live fusion the station uses (``station.live_fusion``: frames fused as they are recorded),
    naked and wearing three layers; accuracy against the virtual subject's ground truth.

    ``fusion_seconds``: the fusion process's time reading and integrating the frames;
    ``mesh_ready_seconds``: from the capture's end (last frame written) to the Scan written.
    The virtual camera renders each frame when it is read, so on this booth the frames arrive at
    the renderer's pace, not the camera's: the live fusion keeps up when it needs less time per
    frame than the camera's 1/30 s, which ``realtime_ratio`` = fusion_seconds / rotation_seconds
    states."""
    import tempfile
    from pathlib import Path

    import trimesh

    from pipeline.fusion import FusionSettings
    from pipeline.formats.rotation import read_rotation
    from pipeline.scan_accuracy import scan_accuracy, visible_samples
    from pipeline.synth.subject import make_subject, read_scan, write_subject
    from station.capture import CaptureSettings, capture_rotation
    from station.live_fusion import LiveFusion
    from station.rig import open_camera, open_turntable

    results = {}
    with tempfile.TemporaryDirectory(prefix="layerscan-bench-") as tmp:
        subject = Path(tmp) / "subject"
        write_subject(make_subject(1, ["tshirt", "trousers", "coat"]), subject, preview=False)
        for layer, name in ((0, "naked"), (3, "three_layers")):
            rot_dir = Path(tmp) / f"rotation_{layer}"
            print(
                f"{name}: capturing a {seconds:.0f} s rotation at {fps:.0f} frames/s (time scale {time_scale}), fusing it live",
                flush=True,
            )
            with open_turntable("simulated", time_scale) as (tt, sim):
                with open_camera(f"virtual:{subject}:{layer}", tt, sim, time_scale=time_scale, fps=fps) as cam:
                    K = cam.intrinsics
                    live = LiveFusion(
                        Path(tmp) / f"spool_{layer}", K.matrix, K.width, K.height, cam.extrinsics, FusionSettings()
                    )
                    t = time.perf_counter()
                    manifest = capture_rotation(
                        cam,
                        tt,
                        rot_dir,
                        CaptureSettings(seconds=seconds, time_scale=time_scale),
                        on_frame=live.on_frame,
                    )
                    capture_s = time.perf_counter() - t
            t = time.perf_counter()
            meta, _ = live.finish(manifest, Path(tmp) / f"scan_{layer}.ply")
            ready = time.perf_counter() - t
            mesh = trimesh.load(Path(tmp) / f"scan_{layer}.ply", process=False)
            rotation = read_rotation(rot_dir)
            truth_scan = read_scan(subject, layer)
            truth = [(np.asarray(m.vertices), np.asarray(m.faces)) for m in truth_scan.meshes]
            vis = visible_samples(
                truth, rotation.K, rotation.width, rotation.height, rotation.camera_to_turntable, np.arange(0, 360, 10)
            )
            acc = scan_accuracy(np.asarray(mesh.vertices), np.asarray(mesh.faces), truth, vis)
            fusion_s = float(meta["live"]["frame_seconds"])
            # The frames' angles (from the turntable's time-stamped reports) against where the
            # virtual platter really was: a busy host stamps reports late, which shows here first.
            angle_err = np.abs(np.array([f["angle_deg"] - f["truth_angle_deg"] for f in manifest["frames"]]))
            results[name] = {
                **acc,
                "drift_deg": None if meta["loop_drift_deg"] is None else round(abs(meta["loop_drift_deg"]), 4),
                "frames": len(manifest["frames"]),
                "frames_integrated": meta["frames_integrated"],
                "frames_fused_during_capture": meta["live"]["frames_fused_during_turn"],
                "capture_seconds": round(capture_s, 3),
                "fusion_seconds": round(fusion_s, 3),
                "fusion_cpu_seconds": meta["live"]["frame_cpu_seconds"],  # less disturbed by other work on the machine
                "ms_per_frame": round(1000 * fusion_s / max(len(manifest["frames"]), 1), 2),
                "mesh_ready_seconds": round(ready, 3),
                "vertices": meta["vertices"],
                "frame_angle_error_deg": {
                    "mean": round(float(angle_err.mean()), 4),
                    "max": round(float(angle_err.max()), 4),
                },
                "live": meta["live"],
            }
            print(f"{name}: {json.dumps(results[name])}", flush=True)
    worst = {
        "mean_error_mm": max(r["mean_error_mm"] for r in results.values()),
        "p95_error_mm": max(r["p95_error_mm"] for r in results.values()),
        "completeness": min(r["completeness"] for r in results.values()),
        "drift_deg": max((r["drift_deg"] or 0.0) for r in results.values()),
        "fusion_seconds": max(r["fusion_seconds"] for r in results.values()),
        "fusion_cpu_seconds": max(r["fusion_cpu_seconds"] for r in results.values()),
        "mesh_ready_seconds": max(r["mesh_ready_seconds"] for r in results.values()),
    }
    out = {
        "bench": "fusion",
        **worst,
        "rotation_seconds": seconds,
        "realtime_ratio": round(worst["fusion_seconds"] / seconds, 3),
        "realtime_ratio_cpu": round(worst["fusion_cpu_seconds"] / seconds, 3),
        "load_average": round(os.getloadavg()[0], 2),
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
