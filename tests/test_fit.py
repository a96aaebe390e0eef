"""Fitting the body model to naked scans (Eq. 4), rigging the scan, the body folder and its CLI.

Ground truth: virtual subjects (their true posed body and joints in the model topology) scanned
through the real path (simulated turntable, virtual camera with its noise model, fusion), and raw
scans "from other tools" (resampled true surfaces with noise and holes, any facing, A- to T-pose).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from pipeline.body import fit as fitmod
from pipeline.body.fit import ALL_JOINTS, FitError, fit_body, prepare_scan
from pipeline.body.model import BodyModel
from pipeline.body.rig import RiggedBody, compose_pose, rig_scan
from pipeline.synth.raw_scan import make_raw_scan
from pipeline.synth.subject import make_subject, write_subject
from station.bench.body import _posed_distance_mm, evaluate_fit
from pipeline.formats.body import load_body_dir


@pytest.fixture(scope="module")
def model():
    return BodyModel.load()


@pytest.fixture(scope="module")
def fused(model, tmp_path_factory):
    """A naked virtual subject scanned and fused through the station's real path, and its fit."""
    from station.virtual_scan import capture_and_fuse

    tmp = tmp_path_factory.mktemp("fused")
    subj = make_subject(3, [], body="random", model=model)
    write_subject(subj, tmp / "subject", preview=False)
    scan = capture_and_fuse(tmp / "subject", 0, tmp / "rotation")
    f = fit_body(scan.vertices, scan.normals, model)
    path = tmp / "scan.ply"
    trimesh.Trimesh(scan.vertices, scan.faces, vertex_colors=scan.colors, process=False).export(path)
    return {"subject": subj, "scan": scan, "fit": f, "path": path, "tmp": tmp}


def test_jacobian_is_exact_against_finite_differences(model):
    """The analytic derivatives (global, shape, every fitted joint) against central differences of the skinned vertices."""
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(1000, 3))
    prob = fitmod._Problem(model, pts, pts / np.linalg.norm(pts, axis=1, keepdims=True), fitmod.FitSettings())
    joints = [model.joint_index(n) for n in ALL_JOINTS]
    pose = np.zeros((model.n_joints, 3))
    pose[joints] = rng.normal(0, 0.3, (len(joints), 3))
    from scipy.spatial.transform import Rotation

    state = (
        rng.normal(0, 1, model.n_shape),
        pose,
        Rotation.from_rotvec([0.1, 0.7, -0.05]).as_matrix(),
        np.array([0.2, 0.01, -0.1]),
    )
    ev = prob.evaluate(*state)
    vid = rng.choice(model.n_vertices, 300)
    n = rng.normal(size=(300, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    centre = ev["vw"].mean(0)
    rows = prob.jacobian_rows(ev, state[2], joints, centre, vid, n)
    eps = 1e-6
    for k in range(rows.shape[1]):
        d = np.zeros(rows.shape[1])
        d[k] = eps
        plus = prob.evaluate(*prob.apply(state, d, joints, ev, centre))["vw"][vid]
        minus = prob.evaluate(*prob.apply(state, -d, joints, ev, centre))["vw"][vid]
        fd = np.einsum("nc,nc->n", n, plus - minus) / (2 * eps)
        assert np.abs(fd - rows[:, k]).max() <= 1e-5 * max(1.0, np.abs(fd).max()), f"parameter {k}"


@pytest.mark.slow
def test_fit_of_a_fused_scan_meets_the_error_bounds(model, fused):
    subj, f = fused["subject"], fused["fit"]
    truth = subj.scans[0]
    e = evaluate_fit(model, f, truth.body, truth.joints, subj.rest_vertices, subj.betas)
    assert e["vertex_error_mm"] <= 6.0, e
    assert e["joint_error_mm"] <= 15.0, e
    assert e["girth_error_mm"] <= 10.0, e
    assert e["length_error_mm"] <= 5.0, e
    assert e["beta_correlation"] > 0.6, e
    # It reports its residuals: the fused scan lies within a couple of millimetres of the fit.
    assert f.residuals["scan_to_model_mean_mm"] < 3.0
    assert f.residuals["scan_within_20mm"] > 0.99


@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    [
        dict(seed=11, arm_raise=0.8),  # T-pose, as other tools scan
        dict(seed=12, arm_raise=0.45, lean=0.08, twist=0.1),  # arms half up, leaning and twisted
        dict(seed=13, arm_raise=-0.1, noise=0.004),  # arms close to the sides, noisier
    ],
    ids=["t_pose", "lean_twist", "arms_close_noisy"],
)
def test_fit_of_raw_scans_from_other_tools(model, case):
    """Point clouds with holes (soles, crown, armpits), any facing and position on the floor."""
    r = make_raw_scan(model=model, **case)
    f = fit_body(r.points, r.normals, model)
    e = evaluate_fit(model, f, r.body, r.joints, r.rest, r.betas)
    assert e["vertex_error_mm"] <= 6.0, e
    assert e["joint_error_mm"] <= 15.0, e


@pytest.mark.slow
def test_rigged_scan_poses_like_the_true_body(model, fused):
    """Bend the elbow, raise an arm, swing a leg, twist the spine on both: the posed scan lies on the posed true body."""
    subj, f, scan = fused["subject"], fused["fit"], fused["scan"]
    rigged = rig_scan(scan.vertices, scan.faces, f, model, scan.colors)
    np.testing.assert_allclose(rigged.skin_weights.sum(1), 1.0, atol=1e-9)
    assert rigged.skin_indices.shape[1] <= 8
    # Unchanged pose: the scan stays where it is.
    np.testing.assert_allclose(rigged.posed(model, f.pose), scan.vertices, atol=1e-9)
    d = _posed_distance_mm(model, rigged, f.pose, subj.rest_vertices, subj.scans[0].pose, None)
    assert d < 6.0, f"posed scan is {d:.2f} mm from the posed true body on average"
    # The elbow bends the forearm and hand, not the torso or the other arm.
    bent = rigged.posed(model, compose_pose(model, f.pose, "lowerarm_l", (0, 0, 70)))
    moved = np.linalg.norm(bent - scan.vertices, axis=1)
    hand_l = f.joints[model.joint_index("hand_l")]
    hand_r = f.joints[model.joint_index("hand_r")]
    near = lambda p: np.linalg.norm(scan.vertices - p, axis=1) < 0.05  # noqa: E731
    assert moved[near(hand_l)].mean() > 0.1
    assert moved[near(hand_r)].max() < 1e-6
    assert moved[near(f.joints[model.joint_index("spine_02")])].max() < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize(
    "shape, pose, cloud, seed",
    [
        # Before the starts from the scan (one facing pair, arms only raised, normals outward from
        # the whole slice's centre) this one folded the left forearm away: 10.4 mm two-way, its fingers 0.5 m off.
        ("heldout:7", "arms_hanging_pelvis_origin", True, 10),
        ("reproportioned", "a_pose_feet_on_floor", False, 1),
        ("far", "t_pose_pelvis_origin", False, 2),
        ("reproportioned", "arms_hanging_bent_feet_on_floor", False, 3),
    ],
    ids=[
        "heldout_build_arms_hanging_pelvis_origin_cloud",
        "other_proportions_a_pose_floor",
        "far_shape_t_pose_pelvis_origin",
        "other_proportions_arms_hanging_bent_floor",
    ],
)
def test_bodies_from_outside_the_sample_fit_in_any_placement_and_pose(model, shape, pose, cloud, seed):
    """Issue 18: a body the model was not built from (held-out anny build, a second generator's
    proportions, shape coefficients at 2.5-3 sigma), retopologised through Poisson (hands fused to
    the thighs where they touch), at any heading, pelvis at the origin or feet on a floor somewhere,
    arms from hanging to a T-pose with elbows and knees bent: fitted within 10 mm two-way mean of
    the true body, its body joints within 25 mm (the generator's joints, not the model's MVC)."""
    from pipeline.body.outside import make_outside_body, two_way_mean_mm

    b = make_outside_body(model, shape, pose, seed=seed)
    mesh = trimesh.Trimesh(b.vertices, b.faces, process=False)
    if cloud:  # a point cloud without normals, as another tool writes it
        pts, nrm = trimesh.sample.sample_surface(mesh, 30000, seed=1)[0], None
    else:
        pts, nrm = b.vertices, mesh.vertex_normals
    f = fit_body(pts, nrm, model)
    a, c = two_way_mean_mm(f.vertices, model.faces, b.true_vertices, model.faces)
    body = [model.joint_index(n) for n in ALL_JOINTS]
    je = np.linalg.norm(f.joints - b.true_joints, axis=1)[body] * 1000
    assert (a + c) / 2 <= 10.0, (a, c, b.description, f.stages[0])
    assert je.mean() <= 25.0, (dict(zip(ALL_JOINTS, je.round(1))), b.description)
    # Point 2: displaced vertex by vertex toward the scan, the surface follows what 15 components
    # cannot (measured 2.8 -> 1.5 mm and 3.4 -> 2.0 mm two-way), joints re-placed on it stay as good.
    # A body the components span (0.6 mm) goes to the scan itself, which the Poisson mesh puts
    # about 0.8 mm from the truth: hence the 1.5 mm floor.
    from pipeline.body.detail import displace_to_scan

    d = displace_to_scan(model, f, pts, nrm if nrm is not None else fitmod.estimate_normals(pts))
    a2, c2 = two_way_mean_mm(d.vertices, model.faces, b.true_vertices, model.faces)
    assert (a2 + c2) / 2 <= max(0.8 * (a + c) / 2, 1.5), ((a, c), (a2, c2))
    assert np.linalg.norm(d.joints - b.true_joints, axis=1)[body].mean() * 1000 <= je.mean() + 2.0


def test_weight_transfer_is_smooth_between_the_legs(model):
    """A scan whose thighs touch (bridged crotch): no vertex takes weights of both legs in a jump."""
    from pipeline.body.rig import transfer_weights

    r = make_raw_scan(model=model, seed=5, arm_raise=0.0, holes=False, noise=0.0, yaw=0.0)
    # The model itself as the "scan", with its own pose: weights must come back as the model's.
    verts, joints = model.posed(r.betas, r.pose)
    W_model = fitmod._Problem(model, verts, verts, fitmod.FitSettings()).dense_weights
    W, amb = transfer_weights(verts, model.faces, verts, model.faces, W_model)
    assert amb.mean() < 0.05
    ok = ~amb
    np.testing.assert_allclose(W[ok], W_model[ok], atol=1e-6)


def test_prepare_scan_detects_units_and_up_axis(model):
    r = make_raw_scan(model=model, seed=21)
    p, T, w = prepare_scan(r.points * 1000.0)
    assert any("millimetres" in s for s in w)
    np.testing.assert_allclose(p, r.points, atol=1e-9)
    zup = r.points[:, [0, 2, 1]] * np.array([1, -1, 1])  # (x, y, z) -> (x, -z, y): Z up
    p, T, w = prepare_scan(zup)
    assert any("Z-up" in s for s in w)
    np.testing.assert_allclose(p, r.points, atol=1e-9)
    np.testing.assert_allclose(p, (np.c_[zup, np.ones(len(zup))] @ T.T)[:, :3], atol=1e-9)
    # fitted.ply goes back through the inverse: into the input's frame and units.
    from station.body import _to_input

    mm_zup = zup * 1000.0
    p, T, w = prepare_scan(mm_zup)
    np.testing.assert_allclose(_to_input(p, T), mm_zup, atol=1e-6)


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((0, 3)), "no points"),
        (np.full((1000, 3), np.nan), "NaN"),
        (np.random.default_rng(0).random((1000, 3)) * 20.0, "0.9-2.6 m"),
    ],
    ids=["empty", "nan", "twenty_units"],
)
def test_prepare_scan_refuses_what_no_person_is(points, message):
    with pytest.raises(FitError, match=message):
        prepare_scan(points)


@pytest.mark.slow
def test_a_box_is_not_a_person_and_its_attempt_is_left(model, tmp_path):
    """A 1.7 m box, tall as a person, in millimetres and Z-up: `station fit` refuses it from its
    residuals, exits 1 naming where the attempt is, and leaves fitted.ply (in the input's own frame
    and units) and fit.json (the reason, the residual per vertex, the conversions)."""
    box = trimesh.creation.box(extents=(500.0, 300.0, 1700.0)).subdivide_to_size(40.0)
    box.apply_translation((200.0, -100.0, 850.0))
    path = tmp_path / "box_mm_zup.ply"
    box.export(path)
    out = tmp_path / "body"
    r = _run("fit", str(path), "--out", str(out))
    assert r.returncode == 1, r.stderr
    assert "does not fit this scan" in r.stderr and f"best attempt is in {out}" in r.stderr, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["fit.json", "fitted.ply"]
    doc = json.loads((out / "fit.json").read_text())
    assert doc["kind"] == "layerscan.fit-attempt" and doc["status"] == "refused"
    assert doc["reason"].startswith("the body model does not fit this scan")
    assert len(doc["vertex_residual_mm"]) == model.n_vertices
    assert np.percentile(doc["vertex_residual_mm"], 90) > 30.0  # the attempt shows where it misses
    assert any("millimetres" in c for c in doc["frames"]["conversions"]) and any(
        "Z-up" in c for c in doc["frames"]["conversions"]
    )
    fitted = trimesh.load(out / "fitted.ply", process=False)
    lo, hi = fitted.bounds
    # In the input's frame: millimetres, standing along +Z over the box's footprint.
    assert 1500.0 < hi[2] - lo[2] < 1900.0 and abs(lo[2]) < 100.0, fitted.bounds
    assert np.linalg.norm(fitted.bounds.mean(0)[:2] - (200.0, -100.0)) < 150.0, fitted.bounds
    with pytest.raises(ValueError, match="refused fit's attempt"):
        load_body_dir(out)


def _check_glb_in_tools(path, n_vertices, n_joints):
    """The Khronos validator finds no errors; Blender imports one armature with every bone, bound to the mesh."""
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parents[1] / "tools"))
    import gltf_check

    try:
        report = gltf_check.validate(path)
    except gltf_check.ToolMissingError as e:
        pytest.skip(f"glTF validator unavailable: {e}")
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    try:
        b = gltf_check.blender_import(path)
    except gltf_check.ToolMissingError as e:
        pytest.skip(f"Blender unavailable: {e}")
    assert b["armatures"] == 1 and b["bones"] == n_joints and b["vertices"] == n_vertices, b
    assert b["armature_modifier"] and b["vertex_groups_are_joints"], b


def _run(*args):
    return subprocess.run([sys.executable, "-m", "station.cli", *args], capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_cli_fit_and_pose_write_a_body_folder(model, fused, tmp_path):
    body = tmp_path / "body"
    r = _run("fit", str(fused["path"]), "--out", str(body))
    assert r.returncode == 0, r.stderr
    assert "stage 2" in r.stderr  # progress
    doc = json.loads((body / "fit.json").read_text())
    assert set(doc["joints"]) == set(model.joint_names)
    assert len(doc["betas"]) == model.n_shape
    for k in (
        "stature",
        "neck_girth",
        "chest_girth",
        "waist_girth",
        "hip_girth",
        "thigh_girth",
        "upper_arm_girth",
        "shoulder_width",
        "arm_length",
        "inside_leg",
    ):
        assert 0.1 < doc["measurements"][f"{k}_mm"] / 1000 < 2.2, k
    assert doc["residuals"]["scan_to_model_mean_mm"] < 3.0
    fitted = trimesh.load(body / "fitted.ply", process=False)
    assert len(fitted.vertices) == model.n_vertices
    rigged = RiggedBody.load(body / "rigged.npz")
    assert len(rigged.vertices) == len(fused["scan"].vertices)
    glb = trimesh.load(body / "rigged.glb")
    assert sum(len(g.vertices) for g in glb.geometry.values()) == len(rigged.vertices)
    _check_glb_in_tools(body / "rigged.glb", len(rigged.vertices), model.n_joints)
    posed = tmp_path / "posed.ply"
    r = _run("pose", str(body), "--joint", "lowerarm_l", "--angles", "0,0,60", "--out", str(posed))
    assert r.returncode == 0, r.stderr
    p = trimesh.load(posed, process=False)
    moved = np.linalg.norm(np.asarray(p.vertices) - rigged.vertices, axis=1)
    assert 0.02 < moved.mean() < 0.2 or (moved > 0.05).sum() > 100
    assert (moved > 0.005).mean() < 0.2  # only the forearm and hand
    r = _run("pose", str(body), "--joint", "elbow_left", "--angles", "0,0,60", "--out", str(posed))
    assert r.returncode != 0 and "no joint 'elbow_left'" in r.stderr


def test_cli_fit_refuses_an_empty_file(tmp_path):
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    r = _run("fit", str(empty), "--out", str(tmp_path / "body"))
    assert r.returncode == 1
    assert "empty" in r.stderr
    assert not (tmp_path / "body").exists()
