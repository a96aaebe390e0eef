"""``station bench body-model`` and ``station bench fit``: the body model against held-out anny
bodies, and the fit and rig against virtual subjects' exact bodies (and bodies from outside the
model's sample).

Speed figures are medians over repeated runs, with a peer measured in the same process so that the
ratio means something on a noisy machine.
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
    print(
        f"LBS {model.n_vertices} vertices, {model.n_joints} joints: {lbs_ms:.2f} ms/frame (dense peer {dense_ms:.2f} ms)"
    )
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


def _posed_distance_mm(model, rigged, fit_pose, true_rest, true_pose, true_T) -> float:
    """Mean distance (mm) from the rigged scan posed by a known change of pose to the true body posed the same way."""
    import open3d as o3d

    from pipeline.body.rig import compose_pose

    change = [
        ("lowerarm_l", (0.0, 0.0, 60.0)),
        ("upperarm_r", (30.0, 0.0, 0.0)),
        ("thigh_l", (-25.0, 0.0, 0.0)),
        ("spine_02", (10.0, 0.0, 0.0)),
    ]
    p_fit, p_true = fit_pose, true_pose
    for joint, xyz in change:
        p_fit = compose_pose(model, p_fit, joint, xyz)
        p_true = compose_pose(model, p_true, joint, xyz)
    posed_scan = rigged.posed(model, p_fit)
    J = model.mvc @ true_rest
    G = model.joint_transforms(p_true, J)
    tv = model.skin(true_rest, model.skinning_matrices(G, J), true_T)
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(tv.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(model.faces.astype(np.uint32))
    scene.add_triangles(mesh)
    d = scene.compute_distance(o3d.core.Tensor(posed_scan.astype(np.float32))).numpy()
    return float(d.mean() * 1000)


def evaluate_fit(model, fit, true_vertices, true_joints, true_rest, true_betas=None) -> dict:
    """A fit against the truth: vertex and joint errors (mm), measurements on the rest shape, shape coefficients."""
    from pipeline.body.fit import ALL_JOINTS
    from pipeline.body.measure import measure

    ve = np.linalg.norm(fit.vertices - true_vertices, axis=1) * 1000
    je = np.linalg.norm(fit.joints - true_joints, axis=1) * 1000
    body = [model.joint_index(n) for n in ALL_JOINTS]
    m_fit = measure(model.shape(fit.betas), model.joints(fit.betas), model).to_dict()
    m_true = measure(true_rest, model.mvc @ true_rest, model).to_dict()
    girths = [k for k in m_fit if k.endswith("girth_mm")]
    lengths = [k for k in m_fit if k in ("stature_mm", "shoulder_width_mm", "arm_length_mm", "inside_leg_mm")]
    out = {
        "vertex_error_mm": float(ve.mean()),
        "vertex_p95_mm": float(np.percentile(ve, 95)),
        "joint_error_mm": float(je.mean()),
        "body_joint_error_mm": float(je[body].mean()),
        "girth_error_mm": float(np.mean([abs(m_fit[k] - m_true[k]) for k in girths])),
        "length_error_mm": float(np.mean([abs(m_fit[k] - m_true[k]) for k in lengths])),
        "measurement_errors_mm": {k: round(m_fit[k] - m_true[k], 1) for k in girths + lengths},
        "scan_to_model_mean_mm": fit.residuals["scan_to_model_mean_mm"],
        "fit_seconds": fit.seconds,
        "fit_cpu_seconds": fit.cpu_seconds,
    }
    if true_betas is not None:
        b = np.asarray(true_betas)
        out["beta_rms_error"] = float(np.sqrt(np.mean((fit.betas - b) ** 2)))
        out["beta_correlation"] = float(np.corrcoef(fit.betas, b)[0, 1])
    return out


def fit(subjects: int = 10) -> dict:
    """Fit and rig over virtual subjects: fused through the real path (capture + fusion), and the raw
    true meshes for comparison; plus scans from other tools (T-pose, lean, held-out anny bodies)."""
    import tempfile
    from pathlib import Path

    import trimesh

    from pipeline.body.fit import fit_body
    from pipeline.body.model import BodyModel
    from pipeline.body.rig import rig_scan
    from pipeline.synth.raw_scan import make_raw_scan
    from pipeline.synth.subject import make_subject, write_subject
    from station.virtual_scan import capture_and_fuse

    model = BodyModel.load()
    fused, raw, rig_s, posed = [], [], [], []
    with tempfile.TemporaryDirectory(prefix="layerscan-bench-fit-") as tmp:
        for seed in range(1, subjects + 1):
            subj = make_subject(seed, [], body="random", model=model)
            sdir = Path(tmp) / f"subject_{seed}"
            write_subject(subj, sdir, preview=False)
            truth = subj.scans[0]
            t = time.perf_counter()
            scan = capture_and_fuse(sdir, 0, Path(tmp) / f"rotation_{seed}")
            scan_s = time.perf_counter() - t
            f = fit_body(scan.vertices, scan.normals, model)
            e = evaluate_fit(model, f, truth.body, truth.joints, subj.rest_vertices, subj.betas)
            t = time.perf_counter()
            rigged = rig_scan(scan.vertices, scan.faces, f, model, scan.colors)
            rig_s.append(time.perf_counter() - t)
            posed.append(_posed_distance_mm(model, rigged, f.pose, subj.rest_vertices, truth.pose, None))
            fused.append(e)
            mesh = trimesh.Trimesh(truth.body, model.faces, process=False)
            fr = fit_body(mesh.vertices, mesh.vertex_normals, model)
            raw.append(evaluate_fit(model, fr, truth.body, truth.joints, subj.rest_vertices, subj.betas))
            print(f"subject {seed}: scanned in {scan_s:.0f} s; fused: vertex {e['vertex_error_mm']:.2f} mm, joints {e['joint_error_mm']:.2f} mm, "
                  f"girths {e['girth_error_mm']:.1f} mm, lengths {e['length_error_mm']:.1f} mm, fit {e['fit_seconds']:.1f} s ({e['fit_cpu_seconds']:.1f} s CPU), rig {rig_s[-1]:.1f} s, "
                  f"posed {posed[-1]:.2f} mm; raw: vertex {raw[-1]['vertex_error_mm']:.2f} mm, joints {raw[-1]['joint_error_mm']:.2f} mm", flush=True)  # fmt: skip
    others = {}
    for name, kw in {
        "t_pose": dict(seed=101, arm_raise=0.8),
        "lean_twist_arms_up": dict(seed=102, arm_raise=0.45, lean=0.08, twist=0.1),
        "arms_close_noisy": dict(seed=103, arm_raise=-0.1, noise=0.004),
        "heldout_extreme_build": dict(seed=104, body="heldout:9"),
        "heldout_t_pose": dict(seed=105, body="heldout:7", arm_raise=0.8),
    }.items():
        r = make_raw_scan(model=model, **kw)
        try:
            f = fit_body(r.points, r.normals, model)
            others[name] = {
                k: round(v, 2) if isinstance(v, float) else v
                for k, v in evaluate_fit(model, f, r.body, r.joints, r.rest, r.betas).items()
            }
        except ValueError as ex:
            others[name] = {"failed": str(ex)}
        print(f"{name}: {json.dumps(others[name])}", flush=True)

    outside = _outside_sample(model)

    def mean(rows, k):
        return round(float(np.mean([r[k] for r in rows])), 3)

    out = {
        "bench": "fit",
        "subjects": subjects,
        "vertex_error_mm": mean(fused, "vertex_error_mm"),
        "joint_error_mm": mean(fused, "joint_error_mm"),
        "body_joint_error_mm": mean(fused, "body_joint_error_mm"),
        "girth_error_mm": mean(fused, "girth_error_mm"),
        "length_error_mm": mean(fused, "length_error_mm"),
        "beta_rms_error": mean(fused, "beta_rms_error"),
        "beta_correlation": mean(fused, "beta_correlation"),
        "fit_seconds": round(statistics.median(r["fit_seconds"] for r in fused), 3),
        "fit_cpu_seconds": round(statistics.median(r["fit_cpu_seconds"] for r in fused), 3),
        "load_average": round(__import__("os").getloadavg()[0], 2),
        "rig_seconds": round(statistics.median(rig_s), 3),
        "posed_vertex_distance_mm": round(float(np.mean(posed)), 3),
        "raw": {
            k: mean(raw, k)
            for k in (
                "vertex_error_mm",
                "joint_error_mm",
                "girth_error_mm",
                "length_error_mm",
                "beta_rms_error",
                "fit_seconds",
            )
        },
        "other_tools": others,
        "outside_sample": outside,
    }
    out["targets_met"] = {
        "vertex_error_mm<=6": out["vertex_error_mm"] <= 6.0,
        "joint_error_mm<=15": out["joint_error_mm"] <= 15.0,
        "girth_error_mm<=10": out["girth_error_mm"] <= 10.0,
        "length_error_mm<=5": out["length_error_mm"] <= 5.0,
        "fit_seconds<=10": out["fit_seconds"] <= 10.0,
        "outside_two_way_mean_mm<=10": outside["two_way_mean_mm_max"] <= 10.0,
        "outside_fit_seconds<=10": outside["fit_seconds_median"] <= 10.0,
    }
    return out


def _outside_sample(model) -> dict:
    """Bodies from outside the model's sample (pipeline.body.outside), each pose and placement of
    issue 18: two-way mean distance to the true body, body-joint error, fit seconds."""
    import trimesh

    from pipeline.body.fit import ALL_JOINTS, FitError, fit_body
    from pipeline.body.outside import POSES, make_outside_body, two_way_mean_mm

    body = [model.joint_index(n) for n in ALL_JOINTS]
    rows = {}
    cases = [(shape, False) for shape in ("far", "reproportioned", "heldout:7")] + [("reproportioned", True)]
    for k, (shape, cloud) in enumerate(cases):
        for i, pose in enumerate(POSES):
            b = make_outside_body(model, shape, pose, seed=100 + 10 * k + i)
            mesh = trimesh.Trimesh(b.vertices, b.faces, process=False)
            pts, nrm = (
                (trimesh.sample.sample_surface(mesh, 30000, seed=k)[0], None)
                if cloud
                else (b.vertices, mesh.vertex_normals)
            )
            name = f"{shape}{' cloud' if cloud else ''} / {pose}"
            try:
                f = fit_body(pts, nrm, model)
                refused = None
            except FitError as e:
                f, refused = getattr(e, "attempt", None), str(e)
            if f is None:
                rows[name] = {"failed": refused}
                continue
            a, c = two_way_mean_mm(f.vertices, model.faces, b.true_vertices, model.faces)
            je = np.linalg.norm(f.joints - b.true_joints, axis=1)[body] * 1000
            rows[name] = {"two_way_mean_mm": round((a + c) / 2, 2), "body_joint_error_mm": round(float(je.mean()), 1),
                          "body_joint_max_mm": round(float(je.max()), 1), "fit_seconds": round(f.seconds, 2),
                          "fit_cpu_seconds": round(f.cpu_seconds, 2), "refused": refused, "heading_deg": b.description["heading_deg"]}  # fmt: skip
            print(f"outside the sample, {name}: {json.dumps(rows[name])}", flush=True)
    ok = [r for r in rows.values() if "two_way_mean_mm" in r]
    by_pose = {
        p: round(max(r["two_way_mean_mm"] for n, r in rows.items() if n.endswith(p) and "two_way_mean_mm" in r), 2)
        for p in POSES
    }
    return {
        "bodies": rows,
        "two_way_mean_mm_by_pose_worst": by_pose,
        "two_way_mean_mm_max": max(r["two_way_mean_mm"] for r in ok),
        "two_way_mean_mm_mean": round(float(np.mean([r["two_way_mean_mm"] for r in ok])), 2),
        "body_joint_error_mm_mean": round(float(np.mean([r["body_joint_error_mm"] for r in ok])), 1),
        "refused": sum(r.get("refused") is not None or "failed" in r for r in rows.values()),
        "fit_seconds_median": round(statistics.median(r["fit_seconds"] for r in ok), 2),
        "fit_cpu_seconds_median": round(statistics.median(r["fit_cpu_seconds"] for r in ok), 2),
    }
