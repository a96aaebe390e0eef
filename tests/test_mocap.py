"""Motion capture: BVH import (real clips, units, axes, bad input) and retargeting onto the body model."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import typer
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from pipeline.body.model import BodyModel
from pipeline.geometry import rodrigues
from pipeline.mocap import (
    BVHError,
    Clip,
    RetargetError,
    detect_frame,
    format_bvh,
    forward_kinematics,
    map_joints,
    parse_bvh,
    read_bvh,
    retarget,
)
from pipeline.mocap.retarget import reference_jump, swing
from station.cli.mocap import mocap

MOCAP = Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap"  # the three real clips, beside the checkout
CMU, WALK, MIXAMO = (MOCAP / n for n in ("cmu_01_01.bvh", "games105_walk60.bvh", "games105_mixamo_motion.bvh"))
CLIPS = {"cmu": CMU, "walk": WALK, "mixamo": MIXAMO}
LIMBS = [("upperarm", "lowerarm"), ("lowerarm", "hand"), ("thigh", "calf"), ("calf", "foot")]


@pytest.fixture(scope="module")
def model():
    return BodyModel.load()


@pytest.fixture(scope="module")
def clips():
    return {k: read_bvh(p) for k, p in CLIPS.items()}


@pytest.fixture(scope="module")
def motions(model, clips):
    return {k: retarget(c, model) for k, c in clips.items()}


def angle_deg(a, b):
    cos = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def rot_angle_deg(R):
    return np.degrees(np.linalg.norm(Rotation.from_matrix(np.reshape(R, (-1, 3, 3))).as_rotvec(), axis=-1))


# ---- the real clips: parsing, units, axes ------------------------------------------------------
@pytest.mark.parametrize(
    "key, root, joints, frames, fps, channels, order",
    [
        ("cmu", "Hips", 31, 2752, 120.0, 6 + 30 * 3, "ZYX"),
        ("walk", "RootJoint", 20, 182, 60.0, 6 + 19 * 3, "XYZ"),
        ("mixamo", "mixamorig:Hips", 65, 250, 60.0, 6 + 64 * 3, "XYZ"),
    ],
)
def test_real_clips_parse(clips, key, root, joints, frames, fps, channels, order):
    c = clips[key]
    assert c.names[0] == root and c.n_joints == joints and c.n_frames == frames
    assert c.fps == pytest.approx(fps, rel=1e-4)
    assert c.n_channels == channels and c.frames.shape == (frames, channels)
    assert {"".join(ch[0] for ch in chans if ch.endswith("rotation")) for chans in c.channels} == {order}
    assert c.channels[0][:3] == ("Xposition", "Yposition", "Zposition")
    assert c.warnings == ()
    assert np.isfinite(c.frames).all()


@pytest.mark.parametrize(
    "key, unit, factor, rel",
    [("cmu", "unit-less", 0.056, 0.03), ("walk", "metres", 1.0, 1e-12), ("mixamo", "centimetres", 0.01, 1e-12)],
)
def test_units_and_axes_detected(clips, key, unit, factor, rel):
    """README: CMU about 5.6 cm per unit (thigh 7.1, shin 7.4 units), GAMES-105 walk metres, Mixamo cm."""
    f = detect_frame(clips[key])
    assert f.unit_name == unit and f.unit_factor == pytest.approx(factor, rel=rel)
    assert (f.up, f.front) == ("+Y", "+Z") and f.warnings == ()
    kin = forward_kinematics(clips[key], f)
    # in metres: a standing adult, hips about a metre up, the head above them
    hips = kin.positions[0, 0]
    assert 0.8 < hips[1] < 1.15
    assert (kin.rest_end_positions[:, 1].max() - kin.rest_positions[0, 1]) > 0.4


def test_retarget_real_clips_mapping(motions):
    rep = {k: m.report for k, m in motions.items()}
    assert (
        rep["cmu"].convention == "CMU"
        and rep["walk"].convention == "GAMES-105"
        and rep["mixamo"].convention == "Mixamo"
    )
    to = {k: {s: t for s, t, _ in r.mapping} for k, r in rep.items()}
    # "shoulder" is the clavicle in CMU and Mixamo, the upper arm in GAMES-105: the hierarchy decides
    assert to["cmu"]["LeftShoulder"] == "clavicle_l" and to["mixamo"]["mixamorig:RightShoulder"] == "clavicle_r"
    assert to["walk"]["lShoulder"] == "upperarm_l" and to["walk"]["rTorso_Clavicle"] == "clavicle_r"
    assert to["cmu"]["LeftArm"] == "upperarm_l" and to["cmu"]["Neck"] is None and to["cmu"]["Neck1"] == "neck_01"
    assert to["mixamo"]["mixamorig:Spine1"] == "spine_02" and to["cmu"]["Spine1"] == "spine_03"
    assert to["mixamo"]["mixamorig:LeftHandIndex2"] == "index_02_l"
    for r in rep.values():
        assert {"pelvis", "thigh_l", "calf_r", "upperarm_r", "lowerarm_l"} <= set(r.targets_driven)


@pytest.mark.parametrize("key", ["cmu", "walk", "mixamo"])
def test_retargeted_motion_is_plausible(model, clips, motions, key):
    clip, mo = clips[key], motions[key]
    first = mo.report.first_frame  # the CMU clip's frame 0 is its T-pose (test_a_reference_first_frame_is_left_out)
    F = clip.n_frames - first
    assert mo.poses.shape == (F, model.n_joints, 3) and mo.root_translation.shape == (F, 3)
    assert np.isfinite(mo.poses).all() and np.isfinite(mo.root_translation).all()
    assert mo.fps == pytest.approx(clip.fps)
    idx = {n: i for i, n in enumerate(model.joint_names)}
    J = model.joints()
    W = mo.world_joints(model)
    kin = forward_kinematics(clip)
    kin_positions = kin.positions[first:]
    src = {t: clip.index(s) for s, t, _ in mo.report.mapping if t}

    # every mapped limb bone points where the source bone points, in every frame
    for a, b in LIMBS:
        for s in "lr":
            ta, tb = idx[f"{a}_{s}"], idx[f"{b}_{s}"]
            err = angle_deg(W[:, tb] - W[:, ta], kin_positions[:, src[f"{b}_{s}"]] - kin_positions[:, src[f"{a}_{s}"]])
            assert err.max() < 10.0, f"{a}_{s}: {err.max():.2f} deg"
    # the head stays above the pelvis; frame 0 has the lowest foot vertex on the floor
    assert (W[:, idx["head"], 1] - W[:, idx["pelvis"], 1]).min() > 0.3
    feet = model.part_mask("foot_l", "foot_r")
    assert mo.world_vertices(model, 0)[feet, 1].min() == pytest.approx(0.0, abs=1e-9)
    # the feet come down to the floor: the lower ankle at its lowest is within 3 cm of its rest height,
    # and over the clip the lowest foot vertex is typically within 4 cm of the floor
    lower_ankle = np.minimum(W[:, idx["foot_l"], 1], W[:, idx["foot_r"], 1])
    assert abs(lower_ankle.min() - J[idx["foot_l"], 1]) < 0.03
    lowest = mo.world_vertices(model, np.arange(0, F, max(1, F // 150)), vertices=feet)[..., 1].min(axis=1)
    assert abs(np.median(lowest)) < 0.04
    # the hips stay at a standing height (crouches and jumps aside)
    hips = W[:, idx["pelvis"], 1] / J[idx["pelvis"], 1]
    assert 0.9 < np.median(hips) < 1.1


def test_a_reference_first_frame_is_left_out(model, clips, motions):
    """Exporters write the bind pose as frame 0 (the CMU clip: a T-pose, 136 deg from frame 1):
    left out with a warning, the motion otherwise as retargeted.  Tried: the walk with its rest
    pose (every rotation channel 0, a T-pose) put in front of it, which must come out as the walk;
    the real walk and mixamo clips, whose first frames are motion, keep them."""
    cmu = motions["cmu"]
    assert cmu.report.first_frame == 1 and cmu.n_frames == clips["cmu"].n_frames - 1
    assert any("frame 1 of the clip is a reference pose" in w and "136 deg" in w for w in cmu.report.warnings)
    jump, after = reference_jump(cmu.poses, cmu.fps)
    assert jump < 10 and after < 10  # what is left starts with motion
    for key in ("walk", "mixamo"):
        assert motions[key].report.first_frame == 0 and not any(
            "reference pose" in w for w in motions[key].report.warnings
        )
    walk = clips["walk"]
    rest = walk.frames[:1].copy()
    for j, chans in enumerate(walk.channels):
        for c in chans:
            if c.endswith("rotation"):
                rest[0, walk.channel_column(j, c)] = 0.0
    posed = retarget(dataclasses.replace(walk, frames=np.vstack([rest, walk.frames])), model)
    assert posed.report.first_frame == 1 and posed.n_frames == walk.n_frames
    np.testing.assert_allclose(posed.poses, motions["walk"].poses, atol=1e-9)
    np.testing.assert_allclose(posed.root_translation, motions["walk"].root_translation, atol=1e-9)
    # a clip whose first frames are a real fast turn is not cut: the walk played 4x faster
    fast = retarget(dataclasses.replace(walk, frames=walk.frames[::4]), model)
    assert fast.report.first_frame == 0


def test_walk_alternates_feet_on_the_floor(model, motions):
    mo = motions["walk"]
    idx = {n: i for i, n in enumerate(model.joint_names)}
    J = model.joints()
    W = mo.world_joints(model)
    heading = W[-1, idx["pelvis"], [0, 2]] - W[0, idx["pelvis"], [0, 2]]
    assert np.linalg.norm(heading) > 3.0  # the walk covers about 3.7 m
    heading /= np.linalg.norm(heading)
    ahead = (W[:, idx["foot_l"], [0, 2]] - W[:, idx["foot_r"], [0, 2]]) @ heading
    flips = np.flatnonzero(np.diff(np.sign(ahead)) != 0)
    assert len(flips) >= 4 and ahead.max() > 0.4 and ahead.min() < -0.4  # left and right feet lead in turn
    hips = W[:, idx["pelvis"], 1] / J[idx["pelvis"], 1]
    assert hips.min() > 0.9 and hips.max() < 1.1
    feet = model.part_mask("foot_l", "foot_r")
    lowest = mo.world_vertices(model, np.arange(mo.n_frames), vertices=feet)[..., 1].min(axis=1)
    assert lowest.min() > -0.03 and lowest.max() < 0.03  # some foot is on the floor in every frame


def test_root_motion_scales_with_leg_length(model, clips, motions):
    idx = {n: i for i, n in enumerate(model.joint_names)}

    def leg(betas):
        J = model.joints(betas)
        return np.mean(
            [
                np.linalg.norm(J[idx[f"thigh_{s}"]] - J[idx[f"calf_{s}"]])
                + np.linalg.norm(J[idx[f"calf_{s}"]] - J[idx[f"foot_{s}"]])
                for s in "lr"
            ]
        )

    base = leg(None)
    k = int(np.argmax([abs(leg(2.0 * np.eye(model.n_shape)[i]) - base) for i in range(model.n_shape)]))
    betas = 2.0 * np.eye(model.n_shape)[k]
    assert abs(leg(betas) / base - 1) > 0.02
    a, b = motions["walk"], retarget(clips["walk"], model, betas=betas)

    def path(m):
        return np.linalg.norm(np.diff(m.root_translation[:, [0, 2]], axis=0), axis=1).sum()

    assert path(b) / path(a) == pytest.approx(leg(betas) / base, rel=1e-9)
    src = forward_kinematics(clips["walk"]).positions[:, 0, :]
    assert path(a) == pytest.approx(
        np.linalg.norm(np.diff(src[:, [0, 2]], axis=0), axis=1).sum() * a.report.scale, rel=1e-9
    )
    assert a.report.scale == pytest.approx(base / 0.80, rel=1e-6)  # GAMES-105 legs: 0.41 + 0.39 m
    # the vertical motion is kept too (scaled): the hips bob as the source's do
    bob_src = np.ptp(src[:, 1])
    assert np.ptp(a.root_translation[:, 1]) == pytest.approx(bob_src * a.report.scale, rel=1e-9)


# ---- synthetic clips ----------------------------------------------------------------------------
# A T-pose humanoid, metres, +Y up, facing +Z: (name, parent, offset, end site offset or None).
SKELETON = [
    ("Hips", None, (0.0, 0.95, 0.0), None),
    ("Spine", "Hips", (0.0, 0.10, 0.0), None),
    ("Spine1", "Spine", (0.0, 0.12, 0.0), None),
    ("Spine2", "Spine1", (0.0, 0.12, 0.0), None),
    ("Neck", "Spine2", (0.0, 0.18, 0.0), None),
    ("Head", "Neck", (0.0, 0.10, 0.02), (0.0, 0.18, 0.0)),
    *[
        row
        for side, x in (("Left", 1.0), ("Right", -1.0))
        for row in (
            (f"{side}Shoulder", "Spine2", (0.03 * x, 0.14, 0.0), None),
            (f"{side}Arm", f"{side}Shoulder", (0.14 * x, 0.0, 0.0), None),
            (f"{side}ForeArm", f"{side}Arm", (0.28 * x, 0.0, 0.0), None),
            (f"{side}Hand", f"{side}ForeArm", (0.25 * x, 0.0, 0.0), (0.15 * x, 0.0, 0.0)),
        )
    ],
    *[
        row
        for side, x in (("Left", 1.0), ("Right", -1.0))
        for row in (
            (f"{side}UpLeg", "Hips", (0.09 * x, -0.06, 0.0), None),
            (f"{side}Leg", f"{side}UpLeg", (0.0, -0.42, 0.0), None),
            (f"{side}Foot", f"{side}Leg", (0.0, -0.41, 0.0), None),
            (f"{side}ToeBase", f"{side}Foot", (0.0, -0.05, 0.12), (0.0, 0.0, 0.06)),
        )
    ],
]
Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # +Y up, +Z front -> +Z up, -Y front


def make_clip(names, parents, offsets, ends, local, root_pos, layouts, frame_time=1 / 30):
    """A Clip from local rotation matrices (F, J, 3, 3) and root positions (F, 3), channels per ``layouts``."""
    cols = []
    for j, chans in enumerate(layouts):
        rot = "".join(c[0] for c in chans if c.endswith("rotation"))
        euler = Rotation.from_matrix(local[:, j]).as_euler(rot.upper(), degrees=True) if rot else None
        for c in chans:
            if c.endswith("position"):
                axis = "XYZ".index(c[0])
                cols.append(root_pos[:, axis] if j == 0 else np.full(len(local), offsets[j][axis]))
            else:
                cols.append(euler[:, rot.index(c[0])])
    end_parents = [j for j, e in enumerate(ends) if e is not None]
    return Clip(
        names=tuple(names), parents=np.array(parents), offsets=np.array(offsets), channels=tuple(layouts),
        frame_time=frame_time, frames=np.column_stack(cols), end_parents=np.array(end_parents, dtype=np.int64),
        end_offsets=np.array([ends[j] for j in end_parents]).reshape(-1, 3),
    )  # fmt: skip


def synthetic_motion(n_joints, frames=48, seed=3, amplitude=0.5):
    """Smooth local rotations (F, J, 3, 3), a turning root, and a root path walking forward with a bob."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / 30.0
    axes = rng.normal(size=(n_joints, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    phase = rng.uniform(0, 2 * np.pi, n_joints)
    amp = amplitude * rng.uniform(0.3, 1.0, n_joints)
    rv = amp[None, :, None] * np.sin(2 * np.pi * 0.8 * t[:, None, None] + phase[None, :, None]) * axes[None]
    local = Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(frames, n_joints, 3, 3)
    yaw = Rotation.from_euler("y", np.linspace(0, 1.2, frames)[:, None]).as_matrix()
    local[:, 0] = yaw @ local[:, 0]
    root = np.column_stack([0.1 * np.sin(t), 0.93 + 0.03 * np.sin(2 * np.pi * 1.6 * t), 1.1 * t])
    return local, root


def skeleton_arrays(skel=SKELETON):
    names = [r[0] for r in skel]
    parents = [-1 if r[1] is None else names.index(r[1]) for r in skel]
    return names, parents, [r[2] for r in skel], [r[3] for r in skel]


def yup_metres_clip(local=None, root=None):
    names, parents, offsets, ends = skeleton_arrays()
    if local is None:
        local, root = synthetic_motion(len(names))
    layouts = [("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")] + [
        ("Zrotation", "Xrotation", "Yrotation")
    ] * (len(names) - 1)
    return make_clip(names, parents, offsets, ends, local, root, layouts)


def zup_cm_clip(local=None, root=None, M=Y_TO_Z, unit=100.0):
    """The same motion with +Z up, -Y front (or axes ``M``), centimetres (file units per metre ``unit``),
    six channels on every joint, mixed rotation orders."""
    names, parents, offsets, ends = skeleton_arrays()
    if local is None:
        local, root = synthetic_motion(len(names))
    offsets = [tuple(unit * M @ np.array(o)) for o in offsets]
    ends = [None if e is None else tuple(unit * M @ np.array(e)) for e in ends]
    orders = ["XYZ", "ZYX", "YXZ", "ZXY", "YZX", "XZY"]
    layouts = []
    for j in range(len(names)):
        rot = tuple(f"{a}rotation" for a in orders[j % 6])
        pos = ("Xposition", "Yposition", "Zposition")
        layouts.append(pos + rot if j % 2 == 0 else rot + pos)
    return make_clip(names, parents, offsets, ends, M @ local @ M.T, unit * root @ M.T, layouts)


def test_zup_cm_six_channel_clip_retargets_like_yup_metres(model):
    a = parse_bvh(format_bvh(yup_metres_clip()))
    b = parse_bvh(format_bvh(zup_cm_clip()))
    assert all(len(c) == 6 for c in b.channels) and len({c[-3:] for c in b.channels}) > 1
    fa, fb = detect_frame(a), detect_frame(b)
    assert (fa.unit_name, fa.up, fa.front) == ("metres", "+Y", "+Z")
    assert (fb.unit_name, fb.unit_factor, fb.up, fb.front) == ("centimetres", 0.01, "+Z", "-Y")
    np.testing.assert_allclose(forward_kinematics(b).positions, forward_kinematics(a).positions, atol=1e-6)
    ma, mb = retarget(a, model), retarget(b, model)
    assert (
        ma.report.convention == mb.report.convention == "Mixamo"
        and ma.report.matched_by == mb.report.matched_by == "structure"
    )
    np.testing.assert_allclose(rodrigues(mb.poses), rodrigues(ma.poses), atol=1e-6)
    np.testing.assert_allclose(mb.root_translation, ma.root_translation, atol=1e-6)
    # and the body does move: not the rest pose, and the root walks about 1.7 m forward (scaled)
    assert np.abs(ma.poses).max() > 0.3
    assert ma.root_translation[-1, 2] - ma.root_translation[0, 2] == pytest.approx(
        1.1 * 47 / 30 * ma.report.scale, rel=1e-6
    )


def test_clip_facing_back_in_millimetres_retargets_like_facing_front(model):
    """Rest pose facing -Z (toes to -Z, left on -X), millimetres: found from the toes and the legs."""
    turn = np.diag([-1.0, 1.0, -1.0])
    b = parse_bvh(format_bvh(zup_cm_clip(M=turn, unit=1000.0)))
    f = detect_frame(b)
    assert (f.unit_name, f.unit_factor, f.up, f.front) == ("millimetres", 0.001, "+Y", "-Z")
    ma, mb = retarget(yup_metres_clip(), model), retarget(b, model)
    np.testing.assert_allclose(rodrigues(mb.poses), rodrigues(ma.poses), atol=1e-6)
    np.testing.assert_allclose(mb.root_translation, ma.root_translation, atol=1e-6)


def test_tpose_source_onto_apose_body_keeps_twist(model):
    """A T-pose source drives the body into a T-pose; arms lowered onto the body's rest directions give
    the body's rest A-pose; a twist of the source forearm about its own axis twists the body's forearm."""
    names, parents, offsets, ends = skeleton_arrays()
    idx = {n: i for i, n in enumerate(model.joint_names)}
    J = model.joints()
    local = np.broadcast_to(np.eye(3), (3, len(names), 3, 3)).copy()
    root = np.tile([0.0, 0.95, 0.0], (3, 1))
    # frame 1: both arms (shoulder to hand) along the body's rest upper arm and forearm directions
    for s, side in (("l", "Left"), ("r", "Right")):
        d_up = J[idx[f"lowerarm_{s}"]] - J[idx[f"upperarm_{s}"]]
        d_fore = J[idx[f"hand_{s}"]] - J[idx[f"lowerarm_{s}"]]
        x = np.array([1.0 if s == "l" else -1.0, 0.0, 0.0])
        A = swing(x, d_up)
        local[1, names.index(f"{side}Arm")] = A
        local[1, names.index(f"{side}ForeArm")] = A.T @ swing(x, d_fore)  # world = A @ local
    # frame 2: T-pose with the left forearm turned 60 degrees about its own axis (+X)
    local[2, names.index("LeftForeArm")] = Rotation.from_rotvec([np.radians(60), 0, 0]).as_matrix()
    mo = retarget(
        parse_bvh(format_bvh(make_clip(names, parents, offsets, ends, local, root, yup_metres_clip().channels))), model
    )
    G = model.joint_transforms(mo.poses, J)
    W = G[..., :3, 3]
    for s, x in (("l", 1.0), ("r", -1.0)):
        for a, b in (("upperarm", "lowerarm"), ("lowerarm", "hand")):
            assert angle_deg(W[0, idx[f"{b}_{s}"]] - W[0, idx[f"{a}_{s}"]], np.array([x, 0, 0])) < 1e-4  # T-pose
    for j in ("upperarm_l", "lowerarm_l", "upperarm_r", "lowerarm_r"):
        assert rot_angle_deg(G[1, idx[j], :3, :3])[0] < 1e-4  # the body's own rest, twist included
    twist = G[2, idx["lowerarm_l"], :3, :3] @ G[0, idx["lowerarm_l"], :3, :3].T
    rv = Rotation.from_matrix(twist).as_rotvec()
    assert (
        np.degrees(np.linalg.norm(rv)) == pytest.approx(60.0, abs=1e-4) and abs(rv[0]) / np.linalg.norm(rv) > 1 - 1e-9
    )
    hand_twist = G[2, idx["hand_l"], :3, :3] @ G[0, idx["hand_l"], :3, :3].T
    assert rot_angle_deg(hand_twist @ twist.T)[0] < 1e-4  # the hand turns with the forearm
    assert rot_angle_deg(G[2, idx["upperarm_l"], :3, :3] @ G[0, idx["upperarm_l"], :3, :3].T)[0] < 1e-4


def test_body_skeleton_round_trip_is_exact(model):
    """A clip of the body model's own skeleton (game-engine names) retargets onto exactly its own world
    rotations, twist included, and its joint positions."""
    J = model.joints()
    names = list(model.joint_names)
    parents = [int(p) for p in model.parents]
    offsets = [tuple(J[j] - (J[p] if p >= 0 else 0.0)) for j, p in enumerate(parents)]
    leaves = set(range(len(names))) - set(parents)
    ends = [tuple(0.04 * model.rest_rotations[j][:, 1]) if j in leaves else None for j in range(len(names))]
    local, root = synthetic_motion(len(names), frames=24, seed=11, amplitude=0.4)
    layouts = [("Xposition", "Yposition", "Zposition", "Yrotation", "Xrotation", "Zrotation")] + [
        ("Zrotation", "Xrotation", "Yrotation")
    ] * (len(names) - 1)
    clip = parse_bvh(format_bvh(make_clip(names, parents, offsets, ends, local, root, layouts)))
    mo = retarget(clip, model)
    assert (
        mo.report.convention == "game engine (Unreal)"
        and mo.report.matched_by == "structure"
        and mo.report.scale == pytest.approx(1.0, abs=1e-9)
    )
    assert set(mo.report.targets_at_rest) == {"Root"}
    kin = forward_kinematics(clip)
    G = model.joint_transforms(mo.poses, J)
    err = rot_angle_deg(np.swapaxes(G[:, 1:, :3, :3], -1, -2) @ kin.rotations[:, 1:])
    assert err.max() < 1e-4
    rel_t = G[:, 1:, :3, 3] - G[:, 1:2, :3, 3]  # Root (0) stays at the origin: the pelvis carries the motion
    rel_s = kin.positions[:, 1:] - kin.positions[:, 1:2]
    np.testing.assert_allclose(rel_t, rel_s, atol=1e-6)


# ---- mapping: ambiguity, mapping files, too few joints -------------------------------------------
def _rest_clip(skel):
    names, parents, offsets, ends = skeleton_arrays(skel)
    layouts = [("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")] + [
        ("Zrotation", "Yrotation", "Xrotation")
    ] * (len(names) - 1)
    local = np.broadcast_to(np.eye(3), (2, len(names), 3, 3))
    return make_clip(names, parents, offsets, ends, local, np.tile(offsets[0], (2, 1)), layouts)


KINECT = [  # "LeftShoulder" is the upper arm here: shoulder -> elbow -> wrist
    ("Hips", None, (0.0, 0.95, 0.0), None),
    ("Spine", "Hips", (0.0, 0.25, 0.0), None),
    ("Neck", "Spine", (0.0, 0.25, 0.0), None),
    ("Head", "Neck", (0.0, 0.12, 0.0), (0.0, 0.15, 0.0)),
    *[
        row
        for side, x in (("Left", 1.0), ("Right", -1.0))
        for row in (
            (f"{side}Shoulder", "Neck", (0.18 * x, -0.05, 0.0), None),
            (f"{side}Elbow", f"{side}Shoulder", (0.28 * x, 0.0, 0.0), None),
            (f"{side}Wrist", f"{side}Elbow", (0.25 * x, 0.0, 0.0), (0.08 * x, 0.0, 0.0)),
            (f"{side}Hip", "Hips", (0.1 * x, -0.05, 0.0), None),
            (f"{side}Knee", f"{side}Hip", (0.0, -0.42, 0.0), None),
            (f"{side}Ankle", f"{side}Knee", (0.0, -0.41, 0.0), (0.0, -0.05, 0.15)),
        )
    ],
]


def test_shoulder_means_clavicle_or_upper_arm_by_structure(model):
    """ "LeftShoulder" is the upper arm in a Kinect-like skeleton (shoulder -> elbow -> wrist) and the
    clavicle in a Mixamo-like one: the bones decide, not the name; hands not named hands (Palm, Paw)
    are found as the ends of the arms."""
    m = map_joints(_rest_clip(KINECT), model)
    to = {s: (t, how) for s, t, how in m.source}
    assert m.matched_by == "structure"
    assert (
        to["LeftShoulder"][0] == "upperarm_l"
        and to["LeftShoulder"][1] == "structure and name: left upper arm: shoulder to elbow 0.280 m"
    )
    assert to["RightElbow"][0] == "lowerarm_r" and to["LeftHip"][0] == "thigh_l" and to["Hips"][0] == "pelvis"
    assert to["Neck"][0] == "neck_01" and to["Spine"][0] == "spine_01"  # the arms hang from the neck: its name says so
    no_hand = [(n.replace("Wrist", "Palm"), p.replace("Wrist", "Palm") if p else p, o, e) for n, p, o, e in KINECT]
    to = {s: (t, how) for s, t, how in map_joints(_rest_clip(no_hand), model).source}
    assert to["LeftShoulder"][0] == "upperarm_l" and to["LeftPalm"][0] == "hand_l"
    # the Mixamo-like skeleton without hand names: 0.14 m against 0.28 m is a clavicle
    mixamo_no_hand = [(n.replace("Hand", "Paw"), p.replace("Hand", "Paw") if p else p, o, e) for n, p, o, e in SKELETON]
    to = {s: (t, how) for s, t, how in map_joints(_rest_clip(mixamo_no_hand), model).source}
    assert to["RightShoulder"] == ("clavicle_r", "structure and name: right clavicle: 0.50 of the upper arm, before it")
    assert to["RightArm"][0] == "upperarm_r" and to["RightPaw"] == (
        "hand_r",
        "structure: right hand: the end of the arm",
    )


def test_names_decide_when_the_structure_is_not_a_standing_humanoid(model):
    """A skeleton sitting in its rest pose (thighs forward) does not read as a standing humanoid: its
    names map it, with a warning that says why; "shoulder" is then decided by the hierarchy."""
    sitting = [
        (n, p, (o[0], 0.0, 0.42) if n.endswith("Leg") and not n.endswith("UpLeg") else o, e) for n, p, o, e in SKELETON
    ]
    m = map_joints(_rest_clip(sitting), model)
    assert m.matched_by == "names" and m.convention == "Mixamo"
    assert any(
        w.startswith("mapped by names alone: the skeleton's structure does not read as a humanoid (the left leg")
        for w in m.warnings
    )
    to = {s: (t, how) for s, t, how in m.source}
    assert to["LeftShoulder"] == (
        "clavicle_l",
        "name (Mixamo), hierarchy: 3 bones down to LeftHand (clavicle, upper arm, forearm)",
    )
    assert to["LeftLeg"] == ("calf_l", "name (Mixamo)")
    # unknown names on it as well: refused, with both reasons
    renamed = [
        (f"bone{i:02d}", None if p is None else f"bone{[r[0] for r in sitting].index(p):02d}", o, e)
        for i, (n, p, o, e) in enumerate(sitting)
    ]
    with pytest.raises(RetargetError) as e:
        map_joints(_rest_clip(renamed), model)
    msg = str(e.value)
    assert "cannot drive a humanoid: the left leg" in msg and "two straight bones of similar length going down" in msg
    assert "by names there is no joint for pelvis/hips" in msg and "mapping file" in msg


def test_mapping_file_drives_unknown_names(model, tmp_path):
    clip = yup_metres_clip()
    renamed = Clip(**{**{f: getattr(clip, f) for f in ("parents", "offsets", "channels", "frame_time", "frames", "end_parents", "end_offsets")},
                      "names": tuple(f"studio:bone{j:02d}" for j in range(clip.n_joints))})  # fmt: skip
    reference = retarget(clip, model)
    # names nobody knows: the structure maps them as the named clip
    by_structure = retarget(renamed, model)
    assert by_structure.report.convention == "unknown" and by_structure.report.matched_by == "structure"
    assert [t for _, t, _ in by_structure.report.mapping] == [t for _, t, _ in reference.report.mapping]
    assert all(h.startswith("structure: ") for _, t, h in by_structure.report.mapping if t)  # no name said anything
    np.testing.assert_allclose(by_structure.poses, reference.poses, atol=1e-12)
    # a mapping file laid over it: the file's word is final
    table = {f"bone{j:02d}": t for j, (s, t, _) in enumerate(reference.report.mapping)}  # prefix may be left off
    table["bone05"], table["bone04"] = "neck_01", None  # Head drives the neck, Neck nothing
    path = tmp_path / "map.json"
    path.write_text(json.dumps(table))
    mo = retarget(renamed, model, mapping=path)
    assert mo.report.convention == "mapping file"
    assert {s: (t, h) for s, t, h in mo.report.mapping}["studio:bone05"] == ("neck_01", "mapping file")
    assert "head" in mo.report.targets_at_rest
    path.write_text(json.dumps({"bone00": "pelvis_bone", "nope": "head"}))
    with pytest.raises(RetargetError, match=r"not in the clip: nope.*not in the body model: pelvis_bone"):
        retarget(renamed, model, mapping=path)
    path.write_text("[1, 2]")
    with pytest.raises(RetargetError, match="must be a JSON object"):
        retarget(renamed, model, mapping=path)
    # the file's target taken from the joint the structure gave it to: Neck drives the head, Head nothing
    rows = {s: (t, h) for s, t, h in map_joints(clip, model, mapping={"Neck": "head"}).source}
    assert (
        rows["Neck"] == ("head", "mapping file")
        and rows["Head"][0] is None
        and "head given to another joint by the mapping file" in rows["Head"][1]
    )
    # a mapping laid over a detected convention: unmap the head, it then stays at rest relative to the neck
    mo = retarget(clip, model, mapping={"Head": None})
    assert "head" in mo.report.targets_at_rest and mo.report.convention == "Mixamo + mapping file"
    assert np.abs(mo.poses[:, model.joint_index("head")]).max() == 0.0


HIPS_AND_ONE_LEG = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT LeftUpLeg
  {
    OFFSET 9 -6 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT LeftLeg
    {
      OFFSET 0 -42 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 -41 0
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.033333
0 95 0 0 0 0 0 0 0 0 0 0
0 95 1 0 0 0 10 0 0 0 0 0
"""


def test_too_few_joints_is_a_clear_error(model):
    clip = parse_bvh(HIPS_AND_ONE_LEG, source="leg.bvh")
    with pytest.raises(RetargetError) as e:
        retarget(clip, model)
    msg = str(e.value)
    assert msg.startswith("leg.bvh: cannot drive a humanoid")
    for missing in (
        "spine",
        "neck or head",
        "left upper arm",
        "right upper arm",
        "left forearm",
        "right forearm",
        "right thigh (thigh_r)",
        "right calf (calf_r)",
    ):
        assert missing in msg
    assert "left thigh" not in msg and "Hips, LeftUpLeg, LeftLeg" in msg


# ---- malformed files ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def good_text():
    return format_bvh(yup_metres_clip())


def _line_of(text, needle):
    return next(i for i, s in enumerate(text.splitlines(), 1) if needle in s)


def test_good_text_round_trips(good_text):
    clip = parse_bvh(good_text)
    ref = yup_metres_clip()
    assert clip.names == ref.names and clip.warnings == ()
    np.testing.assert_allclose(clip.frames, ref.frames, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(clip.end_offsets, ref.end_offsets)


def test_truncated_files_fail_clearly(good_text):
    cut = good_text[: good_text.index("JOINT LeftLeg") + 20]
    with pytest.raises(BVHError, match=r"line \d+: file truncated: expected '\}' to close joint 'LeftLeg'"):
        parse_bvh(cut, source="cut.bvh")
    with pytest.raises(BVHError, match="truncated: no MOTION section"):
        parse_bvh(good_text[: good_text.index("MOTION")])
    lines = good_text.rstrip("\n").splitlines()
    half = lines[-1][: len(lines[-1]) // 2]
    text = "\n".join(lines[:-1] + [half]) + "\n"
    with pytest.raises(
        BVHError, match=rf"line {len(lines)}: file truncated: the last frame \(48\) has \d+ of 69 values"
    ):
        parse_bvh(text)
    with pytest.raises(BVHError, match="no frames of motion data"):
        parse_bvh(good_text[: good_text.index("Frame Time")] + "Frame Time: 0.0333333\n")


def test_wrong_channel_count_fails_clearly(good_text):
    line = _line_of(good_text, "JOINT LeftLeg") + 3  # its CHANNELS line
    lines = good_text.splitlines()
    assert "CHANNELS 3" in lines[line - 1]
    lines[line - 1] = lines[line - 1].replace(
        "CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 2 Zrotation Xrotation"
    )
    with pytest.raises(
        BVHError, match=r"every frame has 69 values but the hierarchy declares 68 channels over 22 joints"
    ):
        parse_bvh("\n".join(lines))
    lines = good_text.splitlines()
    lines[line - 1] = lines[line - 1].replace("CHANNELS 3", "CHANNELS 6")
    with pytest.raises(BVHError, match=rf"line {line}: CHANNELS in joint 'LeftLeg' says 6 but lists 3 channel names"):
        parse_bvh("\n".join(lines))
    lines = good_text.splitlines()
    k = _line_of(good_text, "Frame Time") + 10
    lines[k - 1] = " ".join(lines[k - 1].split()[:-1])
    with pytest.raises(BVHError, match=rf"line {k}: frame 10 has 68 values; the hierarchy declares 69 channels"):
        parse_bvh("\n".join(lines))


def test_bad_values_fail_clearly(good_text):
    lines = good_text.splitlines()
    k = _line_of(good_text, "Frame Time") + 5
    vals = lines[k - 1].split()
    vals[7] = "nan"
    lines[k - 1] = " ".join(vals)
    with pytest.raises(BVHError, match=rf"line {k}: frame 5: channel 'Spine' Xrotation is nan"):
        parse_bvh("\n".join(lines))
    vals[7], vals[0] = "0", "inf"
    lines[k - 1] = " ".join(vals)
    with pytest.raises(BVHError, match=rf"line {k}: frame 5: channel 'Hips' Xposition is inf"):
        parse_bvh("\n".join(lines))
    vals[0] = "1.2.3"
    lines[k - 1] = " ".join(vals)
    with pytest.raises(BVHError, match=rf"line {k}: frame 5: '1.2.3' is not a number"):
        parse_bvh("\n".join(lines))
    with pytest.raises(BVHError, match=r"unknown channel 'Wrotation' in joint 'Spine'"):
        parse_bvh(
            good_text.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Wrotation Yrotation", 1)
        )
    with pytest.raises(BVHError, match="OFFSET in joint 'Spine1': 'x' is not a number"):
        parse_bvh(good_text.replace("OFFSET 0 0.12 0", "OFFSET 0 x 0", 1))
    for bad in ("0", "-0.01", "5e-324", "1e308"):  # zero, negative, a denormal, an infinite clip
        with pytest.raises(BVHError, match=r"Frame Time must be between 1e-05 and 3600 seconds"):
            parse_bvh(good_text.replace("Frame Time: 0.0333333333", f"Frame Time: {bad}"))
    with pytest.raises(BVHError, match=r"Frame Time: 'nan' is not finite"):
        parse_bvh(good_text.replace("Frame Time: 0.0333333333", "Frame Time: nan"))
    with pytest.raises(BVHError, match=r"x.bvh: line 1: not a BVH file"):
        parse_bvh("ply\nformat ascii 1.0\n", source="x.bvh")


def test_recoverable_mismatches_warn(good_text, tmp_path):
    clip = parse_bvh(good_text.replace("Frames: 48", "Frames: 60"))
    assert clip.n_frames == 48 and any("'Frames:' says 60 but 48 frame rows" in w for w in clip.warnings)
    clip = parse_bvh(good_text.replace("Frames: 48", "Frames: 40"))
    assert clip.n_frames == 48 and any("says 40" in w for w in clip.warnings)
    clip = parse_bvh(good_text + "\n-- exported by SomeTool v2 --\n\n")
    assert clip.n_frames == 48 and any("ignored 1 trailing non-numeric line" in w for w in clip.warnings)
    # frame rows wrapped over several lines (values add up to the declared frames)
    head, data = good_text.split("Frame Time: 0.0333333333\n")
    rows = [r.split() for r in data.strip().splitlines()]
    wrapped = "\n".join(" ".join(r[:30]) + "\n" + " ".join(r[30:]) for r in rows)
    clip = parse_bvh(head + "Frame Time: 0.0333333333\n" + wrapped + "\n")
    assert any("wrapped" in w for w in clip.warnings)
    np.testing.assert_array_equal(clip.frames, parse_bvh(good_text).frames)
    # a joint name used twice is renamed, with a warning
    clip = parse_bvh(good_text.replace("JOINT Spine1", "JOINT Spine"))
    assert clip.names[1:3] == ("Spine", "Spine#2") and any("duplicate joint name 'Spine'" in w for w in clip.warnings)
    # braces on the keyword's line, CRLF line ends, a BOM: still the same clip
    odd = "\ufeff" + good_text.replace("\n\t{", " {").replace("\n", "\r\n")
    np.testing.assert_array_equal(parse_bvh(odd).frames, parse_bvh(good_text).frames)
    (tmp_path / "bin.bvh").write_bytes(b"\x00\x01\x02HIERARCHY")
    with pytest.raises(BVHError, match="not a text file"):
        read_bvh(tmp_path / "bin.bvh")
    with pytest.raises(BVHError, match="cannot read"):
        read_bvh(tmp_path / "missing.bvh")


# ---- the command --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cli():
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command(name="mocap")(mocap)
    app.command(name="noop")(lambda: None)  # two commands, so "mocap" is named as in station
    return app


def test_mocap_command_reports_the_clip(cli):
    r = CliRunner().invoke(cli, ["mocap", str(CMU)])
    assert r.exit_code == 0, r.output
    out = r.stdout
    for needed in ("31 joints, 2752 frames at 120 fps", "rotation orders: ZYX", "units: unit-less, 0.0554", "up +Y, front +Z",
                   "convention: CMU (31 of 31", "matched by structure: 22 joints drive the body: 22 by structure and name",
                   "structure and name: left clavicle: 0.72 of the upper arm", "structure: at the chest joint (Spine1)'s position", "root motion scaled by"):  # fmt: skip
        assert needed in out, needed
    r = CliRunner().invoke(cli, ["mocap", str(MIXAMO), "--json"])
    assert r.exit_code == 0
    doc = json.loads(r.stdout.strip().splitlines()[-1])
    assert (
        doc["ok"]
        and doc["convention"] == "Mixamo"
        and doc["unit_factor"] == 0.01
        and doc["frames"] == 250
        and doc["up"] == "+Y"
    )
    assert {
        "source": "mixamorig:LeftArm",
        "target": "upperarm_l",
        "how": "structure and name: left upper arm: shoulder to elbow 0.242 m",
    } in doc["mapping"]
    assert doc["matched_by"] == "structure"
    assert doc["summary"]["channels_per_joint"] == {"3": 64, "6": 1}


def test_mocap_command_fails_on_clips_that_cannot_drive_a_humanoid(cli, tmp_path):
    leg = tmp_path / "leg.bvh"
    leg.write_text(HIPS_AND_ONE_LEG)
    r = CliRunner().invoke(cli, ["mocap", str(leg)])
    assert r.exit_code == 1 and "cannot drive a humanoid" in r.stderr and "left upper arm" in r.stderr
    r = CliRunner().invoke(cli, ["mocap", str(leg), "--json"])
    assert r.exit_code == 1 and json.loads(r.stdout.strip().splitlines()[-1])["ok"] is False
    bad = tmp_path / "nan.bvh"
    bad.write_text(HIPS_AND_ONE_LEG.replace("0 95 1 0", "0 nan 1 0"))
    r = CliRunner().invoke(cli, ["mocap", str(bad)])
    assert r.exit_code == 1 and "line 25: frame 2: channel 'Hips' Yposition is nan" in r.stderr
