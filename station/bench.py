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


BENCHMARKS = {"body-model": body_model}


def run(name: str) -> dict:
    if name not in BENCHMARKS:
        raise KeyError(f"unknown benchmark {name!r}; available: {', '.join(BENCHMARKS)}")
    result = BENCHMARKS[name]()
    print(json.dumps(result))
    return result
