"""ISO 8559-1 body measurements on bodies in the model's topology (pipeline.body.measure).

Girths are checked against an independent computation (trimesh's plane section and scipy's convex
hull, perimeter walked by hand), the figures against a scaled and a moved copy of the same body,
and against the same body in another posture: the tolerances below are the ones the project must
meet comparing a fitted body to the true body, and the measurement itself must be well inside them.
"""

import json
import math
import time

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

from pipeline.body.measure import NAMES, measure, standard_posture, tape_girth
from pipeline.body.model import BodyModel

GIRTHS = ["neck_girth", "chest_girth", "waist_girth", "hip_girth", "thigh_girth", "upper_arm_girth"]
LENGTHS = ["stature", "shoulder_width", "arm_length", "inside_leg"]
PROJECT_GIRTH_TOL = 0.010  # fitted body vs true body, metres
PROJECT_LENGTH_TOL = 0.005
STABILITY = 0.003  # what this module promises for the same body in two postures


@pytest.fixture(scope="module")
def model():
    return BodyModel.load()


@pytest.fixture(scope="module")
def mean_body(model):
    return model.template.copy(), model.joints()


@pytest.fixture(scope="module")
def mean_measured(model, mean_body):
    return measure(*mean_body, model)


def _betas(model, seed):
    return np.clip(np.random.default_rng(seed).normal(size=model.n_shape), -2.0, 2.0)


def _world_axis(model, joint, axis, angle):
    """Axis-angle in the joint's rest bone frame for a rotation by ``angle`` about a world axis."""
    j = model.joint_index(joint)
    return model.rest_rotations[j].T @ (np.asarray(axis, dtype=np.float64) * angle)


def _pose(model, spread=0.0, lean=0.0, twist=0.0, stance=0.0):
    pose = np.zeros((model.n_joints, 3))
    z = np.array([0.0, 0.0, 1.0])
    pose[model.joint_index("upperarm_l")] = _world_axis(model, "upperarm_l", z, spread)
    pose[model.joint_index("upperarm_r")] = _world_axis(model, "upperarm_r", -z, spread)
    pose[model.joint_index("spine_01")] = _world_axis(model, "spine_01", [1.0, 0.0, 0.0], lean)
    pose[model.joint_index("spine_02")] = _world_axis(model, "spine_02", [0.0, 1.0, 0.0], twist)
    pose[model.joint_index("thigh_l")] = _world_axis(model, "thigh_l", z, stance)
    pose[model.joint_index("thigh_r")] = _world_axis(model, "thigh_r", -z, stance)
    pose[model.joint_index("calf_l")] = _world_axis(model, "calf_l", -z, stance)
    pose[model.joint_index("calf_r")] = _world_axis(model, "calf_r", z, stance)
    return pose


def _independent_girth(vertices, faces, origin, normal, keep_within=None):
    """trimesh section of the faces, then scipy's hull with its perimeter walked vertex by vertex."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    lines = trimesh.intersections.mesh_plane(mesh, plane_normal=normal, plane_origin=origin)
    if keep_within is not None:
        lines = lines[np.linalg.norm(lines.mean(axis=1) - origin, axis=1) < keep_within]
    n = normal / np.linalg.norm(normal)
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    p = lines.reshape(-1, 3) - origin
    p2 = np.stack([p @ e1, p @ e2], axis=1)
    ring = p2[ConvexHull(p2).vertices]
    return float(np.linalg.norm(ring - np.roll(ring, 1, axis=0), axis=1).sum()), lines


def _faces_of(model, *parts):
    return model.faces[model.part_mask(*parts)[model.faces].all(axis=1)]


# ---- the mean body ------------------------------------------------------------------------------


def test_mean_body_figures_are_plausible_adult_measurements(model, mean_body, mean_measured):
    r = mean_measured
    ranges = {
        "stature": (1.50, 1.95),
        "neck_girth": (0.30, 0.45),
        "chest_girth": (0.80, 1.20),
        "waist_girth": (0.60, 1.10),
        "hip_girth": (0.85, 1.25),
        "thigh_girth": (0.45, 0.75),
        "upper_arm_girth": (0.22, 0.40),
        "shoulder_width": (0.30, 0.46),
        "arm_length": (0.50, 0.70),
        "inside_leg": (0.65, 0.90),
    }
    for name, (lo, hi) in ranges.items():
        assert lo < getattr(r, name) < hi, f"{name} = {getattr(r, name):.3f} m outside [{lo}, {hi}]"
    # proportions of an adult
    assert r.waist_girth < r.chest_girth and r.waist_girth < r.hip_girth
    assert 0.42 < r.inside_leg / r.stature < 0.52
    assert r.thigh_girth < r.hip_girth / 1.5 and r.upper_arm_girth < r.thigh_girth
    V, J = mean_body
    # the mean body is the standard posture: nothing turned, and stature is its top vertex
    assert max(r.posture.values()) < 1e-9
    assert r.stature == pytest.approx(V[:, 1].max(), abs=1e-9)
    # landmarks where they belong
    L = r.landmarks
    assert (
        L["acromion_l"][0]
        > J[model.joint_index("upperarm_l"), 0]
        > 0
        > J[model.joint_index("upperarm_r"), 0]
        > L["acromion_r"][0]
    )
    assert L["acromion_l"][1] > J[model.joint_index("upperarm_l"), 1]
    assert r.shoulder_width == pytest.approx(np.linalg.norm(L["acromion_l"] - L["acromion_r"]), abs=1e-9)
    assert abs(L["crotch"][0]) < 0.01 and L["crotch"][1] < J[model.joint_index("thigh_l"), 1]
    lo, hi = r.planes["waist"][0][1], r.planes["chest"][0][1]
    assert r.planes["hip"][0][1] < lo < hi


def test_inside_leg_is_the_lowest_pelvis_point_between_the_legs(model, mean_body, mean_measured):
    V, J = mean_body
    hip_l, hip_r = J[model.joint_index("thigh_l")], J[model.joint_index("thigh_r")]
    across = (hip_l - hip_r) * np.array([1.0, 0.0, 1.0])
    mesh = trimesh.Trimesh(V, _faces_of(model, "pelvis"), process=False)
    lines = trimesh.intersections.mesh_plane(mesh, across / np.linalg.norm(across), (hip_l + hip_r) / 2)
    assert mean_measured.inside_leg == pytest.approx(lines[..., 1].min(), abs=1e-9)


def test_to_dict_is_millimetres_and_json(mean_measured):
    d = mean_measured.to_dict()
    for name in NAMES:
        assert d[f"{name}_mm"] == round(getattr(mean_measured, name) * 1000, 1)
    assert set(d["landmarks"]) >= {"acromion_l", "acromion_r", "elbow_l", "wrist_l", "crotch", "head_vertex"}
    assert set(d["planes"]) == {"neck", "chest", "waist", "hip", "thigh", "upper_arm"}
    for plane in d["planes"].values():
        assert np.linalg.norm(plane["normal"]) == pytest.approx(1.0, abs=1e-5)
    json.loads(json.dumps(d))


# ---- girths are tape measures of the right section ----------------------------------------------


def test_tape_girth_of_a_prism_is_its_polygon_perimeter():
    """A 24-sided prism tilted 20 degrees, cut perpendicular to its axis: the regular polygon."""
    r, n = 0.15, 24
    prism = trimesh.creation.cylinder(radius=r, height=1.0, sections=n)
    R = trimesh.transformations.rotation_matrix(math.radians(20), [1, 0, 0])[:3, :3]
    V = np.asarray(prism.vertices) @ R.T + [0.3, 1.0, -0.2]
    axis = R @ [0.0, 0.0, 1.0]
    origin = np.array([0.3, 1.0, -0.2]) + 0.1 * axis
    expected = 2 * n * r * math.sin(math.pi / n)
    assert tape_girth(V, np.asarray(prism.faces), origin, axis) == pytest.approx(expected, rel=1e-9)
    # around a point outside the prism: no loop contains it
    assert math.isnan(tape_girth(V, np.asarray(prism.faces), origin, axis, around=origin + 0.5 * R @ [1.0, 0, 0]))


@pytest.mark.parametrize("seed", [None, 4])
def test_girths_equal_the_hull_of_an_independent_section(model, seed):
    betas = None if seed is None else _betas(model, seed)
    V, J = model.posed(betas, _pose(model, spread=0.1, lean=0.02))
    r = measure(V, J, model)
    Vs, _, _ = standard_posture(V, J, model)  # the planes are those of the standard posture
    for name, plane, parts, within, one_loop in [
        ("chest_girth", "chest", ("torso_upper", "torso_lower"), None, True),
        ("waist_girth", "waist", ("torso_upper", "torso_lower", "pelvis"), None, True),
        ("hip_girth", "hip", ("torso_lower", "pelvis", "thigh_l", "thigh_r"), None, False),
        ("upper_arm_girth", "upper_arm", ("upperarm_l",), None, True),
        ("thigh_girth", "thigh", ("thigh_l", "pelvis"), 0.15, True),
        ("neck_girth", "neck", ("neck", "head", "torso_upper"), 0.10, True),
    ]:
        origin, normal = r.planes[plane]
        expected, lines = _independent_girth(Vs, _faces_of(model, *parts), origin, normal, within)
        assert getattr(r, name) == pytest.approx(expected, abs=1e-6), name
        if one_loop:  # a tape round one loop bridges its hollows: never longer than the outline
            outline = np.linalg.norm(lines[:, 1] - lines[:, 0], axis=1).sum()
            assert 0.9 * outline < getattr(r, name) <= outline + 1e-9, name


def test_chest_waist_hip_are_the_extreme_levels_of_their_bands(model):
    V, J = model.posed(_betas(model, 8))
    r = measure(V, J, model)
    Vs, _, _ = standard_posture(V, J, model)
    up = np.array([0.0, 1.0, 0.0])
    y_hip, y_waist, y_chest = (r.planes[k][0][1] for k in ("hip", "waist", "chest"))
    o = r.planes["waist"][0]
    torso = _faces_of(model, "torso_upper", "torso_lower")
    for y in np.linspace(y_waist, y_chest, 12)[1:-1]:
        assert _independent_girth(Vs, torso, o * [1, 0, 1] + [0, y, 0], up)[0] <= r.chest_girth + 1e-6
    hips = _faces_of(model, "torso_lower", "pelvis", "thigh_l", "thigh_r")
    for y in np.linspace(r.inside_leg + 0.01, y_waist, 12):
        assert _independent_girth(Vs, hips, o * [1, 0, 1] + [0, y, 0], up)[0] <= r.hip_girth + 1e-6
    waist = _faces_of(model, "torso_upper", "torso_lower", "pelvis")
    for y in np.linspace(y_waist - 0.04, y_waist + 0.04, 9):
        assert _independent_girth(Vs, waist, o * [1, 0, 1] + [0, y, 0], up)[0] >= r.waist_girth - 1e-6


# ---- invariances ----------------------------------------------------------------------------------


def test_scaled_body_gives_scaled_measurements(model, mean_body, mean_measured):
    V, J = mean_body
    big = measure(V * 1.1, J * 1.1, model)
    for name in NAMES:
        assert getattr(big, name) == pytest.approx(1.1 * getattr(mean_measured, name), rel=0.005), name


@pytest.mark.parametrize("seed", [None, 2])
def test_measurements_do_not_depend_on_where_the_body_stands(model, seed):
    V, J = model.posed(None if seed is None else _betas(model, seed))
    a = measure(V, J, model).values()
    t = math.radians(30)
    R = np.array([[math.cos(t), 0, math.sin(t)], [0, 1, 0], [-math.sin(t), 0, math.cos(t)]])
    shift = np.array([0.35, 0.0, -0.25])
    b = measure(V @ R.T + shift, J @ R.T + shift, model).values()
    for name in NAMES:
        assert abs(a[name] - b[name]) < 0.001, f"{name}: {a[name]:.4f} vs {b[name]:.4f}"


# ---- posture -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "posture",
    [dict(spread=0.15, lean=0.03), dict(spread=-0.1, lean=-0.03), dict(twist=0.03)],
    ids=["spread+lean", "arms-in+lean-back", "twist"],
)
def test_same_body_in_another_posture_measures_the_same(model, posture):
    worst = {}
    for seed in (None, 1, 5):
        betas = None if seed is None else _betas(model, seed)
        a = measure(*model.posed(betas), model).values()
        b = measure(*model.posed(betas, _pose(model, **posture)), model).values()
        for name in NAMES:
            worst[name] = max(worst.get(name, 0.0), abs(a[name] - b[name]))
    for name in GIRTHS:
        assert worst[name] < PROJECT_GIRTH_TOL, f"{name} moved {worst[name] * 1000:.1f} mm"
    for name in LENGTHS:
        assert worst[name] < PROJECT_LENGTH_TOL, f"{name} moved {worst[name] * 1000:.1f} mm"
    # and well inside those tolerances
    assert max(worst.values()) < STABILITY, {k: round(v * 1000, 2) for k, v in worst.items()}


def test_stance_changes_only_the_hips_as_a_tape_would(model):
    """The legs are measured as they stand: wider apart, the tape round the hips is longer."""
    betas = _betas(model, 1)
    a = measure(*model.posed(betas), model).values()
    b = measure(*model.posed(betas, _pose(model, stance=0.03)), model).values()
    assert 0.001 < b["hip_girth"] - a["hip_girth"] < PROJECT_GIRTH_TOL
    assert max(abs(a[n] - b[n]) for n in NAMES if n != "hip_girth") < STABILITY


def test_posture_changes_the_raw_mesh_more_than_the_measurements(model):
    """The premise of the standard posture: spreading the arms drags the chest wall under LBS."""
    betas = _betas(model, 1)
    V0, J0 = model.posed(betas)
    V1, J1 = model.posed(betas, _pose(model, spread=0.15))
    y = measure(V0, J0, model).planes["chest"][0][1] + 0.04  # a little higher: nearer the armpit
    torso = _faces_of(model, "torso_upper", "torso_lower")
    up = np.array([0.0, 1.0, 0.0])
    raw = abs(tape_girth(V1, torso, [0, y, 0], up) - tape_girth(V0, torso, [0, y, 0], up))
    std = abs(
        tape_girth(standard_posture(V1, J1, model)[0], torso, [0, y, 0], up)
        - tape_girth(standard_posture(V0, J0, model)[0], torso, [0, y, 0], up)
    )
    assert raw > 0.004 and std < raw / 4


# ---- people differ -------------------------------------------------------------------------------


def test_different_people_have_different_chests_consistent_with_their_sections(model):
    results = []
    for seed in (11, 12):
        V, J = model.posed(_betas(model, seed))
        r = measure(V, J, model)
        Vs, _, _ = standard_posture(V, J, model)
        origin, normal = r.planes["chest"]
        section, _ = _independent_girth(Vs, _faces_of(model, "torso_upper", "torso_lower"), origin, normal)
        assert r.chest_girth == pytest.approx(section, abs=1e-6)
        results.append(r)
    a, b = results
    assert abs(a.chest_girth - b.chest_girth) > 0.02
    assert sum(abs(a.values()[n] - b.values()[n]) > 0.005 for n in NAMES) >= 7


# ---- bad input and speed --------------------------------------------------------------------------


def test_bad_input_is_refused_with_a_clear_message(model, mean_body):
    V, J = mean_body
    with pytest.raises(ValueError, match=r"vertices must be \(13718, 3\).*got shape \(13717, 3\)"):
        measure(V[:-1], J, model)
    with pytest.raises(ValueError, match=r"vertices must be"):
        measure(V[:, :2], J, model)
    with pytest.raises(ValueError, match=r"joints must be \(53, 3\)"):
        measure(V, J[:-2], model)
    bad = V.copy()
    bad[100, 1] = np.nan
    with pytest.raises(ValueError, match=r"vertices contain NaN or inf \(1 of 13718"):
        measure(bad, J, model)
    badj = J.copy()
    badj[3, 0] = np.inf
    with pytest.raises(ValueError, match=r"joints contain NaN or inf"):
        measure(V, badj, model)
    with pytest.raises(ValueError, match=r"expected metres"):
        measure(V * 1000, J * 1000, model)  # millimetres


def test_one_body_is_measured_in_under_half_a_second(model, mean_body):
    V, J = model.posed(_betas(model, 3), _pose(model, spread=0.1))
    measure(V, J, model)
    cpu = []
    for _ in range(3):
        t = time.process_time()  # CPU time: others may share the machine's cores
        measure(V, J, model)
        cpu.append(time.process_time() - t)
    assert np.median(cpu) < 0.5
