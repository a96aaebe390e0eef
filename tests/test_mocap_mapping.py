"""Joint mapping by structure (issue 19, point 5): the real clips' skeletons rewritten in other tools'
conventions (Unity Humanoid names under an extra root with six channels on every joint, 3ds Max
Biped names, Daz-like twist joints inside the limbs) map as the originals do and retarget to the
same motion; non-humanoids are refused with the reason."""

import re
from pathlib import Path

import numpy as np
import pytest
import typer
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from pipeline.body.model import BodyModel
from pipeline.mocap import Clip, RetargetError, format_bvh, map_joints, parse_bvh, read_bvh, retarget
from pipeline.mocap.bvh import local_rotations, local_translations
from pipeline.mocap.retarget import TABLES, _map_by_names, normalise
from pipeline.mocap.structure import name_parts, name_side
from station.cli.mocap import mocap

MOCAP = Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap"
CMU, WALK, MIXAMO = (MOCAP / n for n in ("cmu_01_01.bvh", "games105_walk60.bvh", "games105_mixamo_motion.bvh"))
POS = ("Xposition", "Yposition", "Zposition")
# The conversion is exact in arithmetic (renamed joints, an identity root at the origin, position
# channels holding the offsets, twists split off so that every bone keeps its world rotation), so
# what separates the two retargeted motions is the text round trip: 9 significant digits on angles
# of up to 180 degrees (3e-9 rad) through Euler conversions near gimbal lock.  1e-6 rad and 1e-6 m
# leave room for that and are a thousand times below a visible difference (1 mm on a 1 m limb).
POSE_ATOL, ROOT_ATOL = 1e-6, 1e-6


@pytest.fixture(scope="module")
def model():
    return BodyModel.load()


@pytest.fixture(scope="module")
def originals():
    cmu = read_bvh(CMU)
    cmu = Clip(
        **{**_fields(cmu), "frames": cmu.frames[:120]}
    )  # two seconds is enough, and the reference frame 0 is kept
    return {"cmu": cmu, "walk": read_bvh(WALK), "mixamo": read_bvh(MIXAMO)}


@pytest.fixture(scope="module")
def motions(model, originals):
    """The originals retargeted, computed once for every conversion of them."""
    return {k: retarget(c, model) for k, c in originals.items()}


def _fields(clip):
    return {
        f: getattr(clip, f)
        for f in (
            "names",
            "parents",
            "offsets",
            "channels",
            "frame_time",
            "frames",
            "end_parents",
            "end_offsets",
            "source",
        )
    }


def _twist(R: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(F, 3, 3) twist part of rotations R about a unit axis (swing-twist decomposition, R = S T)."""
    q = Rotation.from_matrix(R).as_quat()  # x y z w
    v = (q[:, :3] @ axis)[:, None] * axis
    t = np.column_stack([v, q[:, 3]])
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return Rotation.from_quat(t).as_matrix()


def convert(
    clip: Clip,
    names: dict[str, str],
    root: str | None = None,
    six: bool = False,
    twists: dict[str, str] | None = None,
    leaves: dict[str, str] | None = None,
    ik: list[tuple[str, str, str]] | None = None,
) -> Clip:
    """The same motion with other joint names, an extra root above the old one, six channels on
    every joint, and helper joints: ``twists[joint] = name`` splits the bone from ``joint`` to its
    only child at its middle, the new joint taking the twist of ``joint``'s rotation about the bone;
    ``leaves[joint] = name`` hangs a still joint at the middle of that bone (Unreal's twist bones);
    ``ik`` = [(name, parent, joint at whose rest position it sits, or "")] adds still joints under the root."""
    twists, leaves, ends = twists or {}, leaves or {}, []
    R, T = local_rotations(clip), local_translations(clip)
    F = clip.n_frames
    rows = []  # (name, parent row, offset, channels, (F,3,3) rotation, (F,3) translation)

    def rot_order(chans):
        return tuple(c for c in chans if c.endswith("rotation")) or ("Zrotation", "Xrotation", "Yrotation")

    if root is not None:
        rows.append(
            (
                root,
                -1,
                np.zeros(3),
                POS + ("Zrotation", "Xrotation", "Yrotation"),
                np.broadcast_to(np.eye(3), (F, 3, 3)),
                np.zeros((F, 3)),
            )
        )
    new_index: dict[int, int] = {}

    def emit(j: int, parent_row: int, R_j: np.ndarray, T_j: np.ndarray, offset: np.ndarray) -> None:
        name = clip.names[j]
        chans = clip.channels[j]
        if six or (j == 0):
            chans = (POS if six or any(c.endswith("position") for c in chans) else ()) + rot_order(chans)
        kids = clip.children[j]
        key = name.rsplit(":", 1)[-1]
        if key in twists:
            assert len(kids) == 1, name
            c = kids[0]
            axis = clip.offsets[c] / np.linalg.norm(clip.offsets[c])
            Tw = _twist(R_j, axis)
            S = R_j @ np.swapaxes(Tw, 1, 2)
            rows.append((rename(names, name), parent_row, offset, chans, S, T_j))
            new_index[j] = me = len(rows) - 1
            half = clip.offsets[c] / 2
            rows.append(
                (twists[key], me, half, (POS if six else ()) + rot_order(chans), Tw, np.broadcast_to(half, (F, 3)))
            )
            emit(
                c,
                len(rows) - 1,
                R[:, c],
                np.broadcast_to(half, (F, 3))
                if not any(x.endswith("position") for x in clip.channels[c])
                else T[:, c] - half,
                half,
            )
            return
        rows.append((rename(names, name), parent_row, offset, chans, R_j, T_j))
        new_index[j] = me = len(rows) - 1
        for c in kids:
            emit(c, me, R[:, c], T[:, c], clip.offsets[c])
        if key in leaves:
            half = clip.offsets[kids[0]] / 2
            rows.append(
                (
                    leaves[key],
                    me,
                    half,
                    (POS if six else ()) + ("Zrotation", "Xrotation", "Yrotation"),
                    np.broadcast_to(np.eye(3), (F, 3, 3)),
                    np.broadcast_to(half, (F, 3)),
                )
            )
            ends.append((len(rows) - 1, 0.1 * half))

    emit(0, 0 if root is not None else -1, R[:, 0], T[:, 0], clip.offsets[0])
    at = {rows[0][0]: np.zeros(3)}
    for name, parent, joint in ik or []:
        pos = (
            clip.rest_positions[next(j for j, n in enumerate(clip.names) if n.rsplit(":", 1)[-1] == joint)]
            if joint
            else at[parent]
        )
        at[name] = pos
        rows.append((name, next(i for i, r in enumerate(rows) if r[0] == parent), pos - at[parent], ("Zrotation", "Xrotation", "Yrotation"),
                     np.broadcast_to(np.eye(3), (F, 3, 3)), np.broadcast_to(pos - at[parent], (F, 3))))  # fmt: skip
        if joint:
            ends.append((len(rows) - 1, np.array([0.0, 0.0, 1.0])))
    cols = []
    for name, _, _, chans, Rj, Tj in rows:
        rot = "".join(c[0] for c in chans if c.endswith("rotation"))
        eul = Rotation.from_matrix(Rj).as_euler(rot, degrees=True)
        for c in chans:
            cols.append(Tj[:, "XYZ".index(c[0])] if c.endswith("position") else eul[:, rot.index(c[0])])
    new = Clip(names=tuple(r[0] for r in rows), parents=np.array([r[1] for r in rows]), offsets=np.array([r[2] for r in rows]),
               channels=tuple(r[3] for r in rows), frame_time=clip.frame_time, frames=np.column_stack(cols),
               end_parents=np.array([new_index[int(p)] for p in clip.end_parents] + [j for j, _ in ends], dtype=np.int64),
               end_offsets=np.vstack([clip.end_offsets] + [o for _, o in ends]))  # fmt: skip
    return new


def rename(names: dict[str, str], name: str) -> str:
    """A joint's name in the other convention (any ``prefix:`` dropped first); unlisted names kept."""
    return names.get(name.rsplit(":", 1)[-1], name)


def write_read(clip: Clip, path: Path) -> Clip:
    path.write_text(format_bvh(clip))
    return read_bvh(path)


def targets(mapping) -> dict[str, str | None]:
    return {s: t for s, t, _ in mapping.source}


def _by_names(clip, model):
    """The naming tables' mapping (the mapper before structure), duplicates resolved as map_joints does."""
    keys = [normalise(n) for n in clip.names]
    conv = max(TABLES, key=lambda n: sum(k in TABLES[n] for k in keys))
    assigned = _map_by_names(
        clip,
        conv,
        TABLES[conv],
        1e-6 * float(np.ptp(np.vstack([clip.rest_positions, clip.rest_end_positions]), axis=0).max()),
    )
    out, seen = {}, set()
    for j, n in enumerate(clip.names):
        t = assigned.get(j, (None, ""))[0]
        out[n] = None if t in seen else t
        seen.add(t)
    return out


# ---- names as evidence --------------------------------------------------------------------------
def test_name_words_across_conventions():
    cases = {
        "LeftUpperLeg": ("l", {"thigh"}), "mixamorig:RightUpLeg": ("r", {"thigh"}), "Bip01 L Thigh": ("l", {"thigh"}),
        "lThighBend": ("l", {"thigh"}), "DEF-thigh.L": ("l", {"thigh"}), "thigh_r": ("r", {"thigh"}), "Lft_Shin": ("l", {"calf"}),
        "RightLowerArm": ("r", {"lowerarm"}), "Bip01 R Forearm": ("r", {"lowerarm"}), "LeftForeArm": ("l", {"lowerarm"}),
        "LeftShoulder": ("l", {"clavicle", "upperarm"}), "lShldrTwist": ("l", {"upperarm"}), "UpperChest": (None, {"spine"}),
        "Hips": (None, {"pelvis"}), "lHip": ("l", {"thigh"}), "LowerBack": (None, {"spine"}), "LeftToes": ("l", {"toe"}),
        "LeftIndexProximal": ("l", {"index"}), "Hand.R": ("r", {"hand"}), "Bip01": (None, set()),
    }  # fmt: skip
    for name, (side, parts) in cases.items():
        assert (name_side(name), name_parts(name)) == (side, parts), name


# ---- the real clips: the same mapping as the naming tables gave ----------------------------------
def test_real_clips_map_as_before(model, originals):
    for key, clip in originals.items():
        m = map_joints(clip, model)
        assert m.matched_by == "structure" and m.warnings == ()
        assert targets(m) == _by_names(clip, model), key
        assert all(h.startswith("structure and name") for _, t, h in m.source if t), (
            key
        )  # every driving joint: both agree


# ---- other conventions ----------------------------------------------------------------------------
UNITY = {"Hips": "Hips", "Spine": "Spine", "Spine1": "Chest", "Spine2": "UpperChest", "Neck": "Neck", "Head": "Head", "HeadTop_End": "HeadTop_End",
         **{f"{S}{a}": f"{S}{b}" for S in ("Left", "Right") for a, b in (("Shoulder", "Shoulder"), ("Arm", "UpperArm"), ("ForeArm", "LowerArm"),
            ("Hand", "Hand"), ("UpLeg", "UpperLeg"), ("Leg", "LowerLeg"), ("Foot", "Foot"), ("ToeBase", "Toes"), ("Toe_End", "Toes_End"))},
         **{f"{S}Hand{f}{n}": f"{S}{f}{p}" for S in ("Left", "Right") for f in ("Thumb", "Index", "Middle", "Ring", "Pinky")
            for n, p in ((1, "Proximal"), (2, "Intermediate"), (3, "Distal"), (4, "Distal_End"))}}  # fmt: skip
WALK_UNITY = {"RootJoint": "Hips", "pelvis_lowerback": "Spine", "lowerback_torso": "Chest", "torso_head": "Neck",
              **{f"{s}{a}": f"{S}{b}" for s, S in (("l", "Left"), ("r", "Right")) for a, b in (("Torso_Clavicle", "Shoulder"), ("Shoulder", "UpperArm"),
                 ("Elbow", "LowerArm"), ("Wrist", "Hand"), ("Hip", "UpperLeg"), ("Knee", "LowerLeg"), ("Ankle", "Foot"), ("ToeJoint", "Toes"))}}  # fmt: skip
BIPED = {"Hips": "Bip01 Pelvis", "LowerBack": "Bip01 Spine", "Spine": "Bip01 Spine1", "Spine1": "Bip01 Spine2", "Neck": "Bip01 Neck", "Neck1": "Bip01 Neck1",
         "Head": "Bip01 Head",
         **{f"{S}{a}": f"Bip01 {S[0]} {b}" for S in ("Left", "Right") for a, b in (("Shoulder", "Clavicle"), ("Arm", "UpperArm"), ("ForeArm", "Forearm"),
            ("Hand", "Hand"), ("UpLeg", "Thigh"), ("Leg", "Calf"), ("Foot", "Foot"), ("ToeBase", "Toe0"), ("FingerBase", "Finger1"))},
         **{f"{s}{a}": f"Bip01 {s} {b}" for s in ("L", "R") for a, b in (("HipJoint", "HipHelper"), ("Fingers", "Finger11"), ("Thumb", "Finger0"))}}  # fmt: skip
UNREAL = {"Hips": "pelvis", "Spine": "spine_01", "Spine1": "spine_02", "Spine2": "spine_03", "Neck": "neck_01", "Head": "head", "HeadTop_End": "head_end",
          **{f"{S}{a}": f"{b}_{S[0].lower()}" for S in ("Left", "Right") for a, b in (("Shoulder", "clavicle"), ("Arm", "upperarm"), ("ForeArm", "lowerarm"),
             ("Hand", "hand"), ("UpLeg", "thigh"), ("Leg", "calf"), ("Foot", "foot"), ("ToeBase", "ball"), ("Toe_End", "ball_end"))},
          **{f"{S}Hand{f}{n}": f"{f.lower()}_{'0' + str(n) if n < 4 else 'end'}_{S[0].lower()}" for S in ("Left", "Right")
             for f in ("Thumb", "Index", "Middle", "Ring", "Pinky") for n in (1, 2, 3, 4)}}  # fmt: skip
UNREAL_LEAVES = {
    f"{S}{a}": f"{b}_twist_01_{S[0].lower()}"
    for S in ("Left", "Right")
    for a, b in (("Arm", "upperarm"), ("ForeArm", "lowerarm"), ("UpLeg", "thigh"), ("Leg", "calf"))
}
UNREAL_IK = [("ik_foot_root", "root", ""), ("ik_foot_l", "ik_foot_root", "LeftFoot"), ("ik_foot_r", "ik_foot_root", "RightFoot"), ("ik_hand_root", "root", ""),
             ("ik_hand_gun", "ik_hand_root", "RightHand"), ("ik_hand_l", "ik_hand_gun", "LeftHand"), ("ik_hand_r", "ik_hand_gun", "RightHand")]  # fmt: skip
DAZ = {"RootJoint": "hip", "pelvis_lowerback": "abdomenLower", "lowerback_torso": "chestUpper", "torso_head": "neckLower",
       **{f"{s}{a}": f"{s}{b}" for s in "lr" for a, b in (("Torso_Clavicle", "Collar"), ("Shoulder", "ShldrBend"), ("Elbow", "ForearmBend"),
          ("Wrist", "Hand"), ("Hip", "ThighBend"), ("Knee", "Shin"), ("Ankle", "Foot"), ("ToeJoint", "Toe"))}}  # fmt: skip
RIGIFY = {"Hips": "DEF-spine", "Spine": "DEF-spine.001", "Spine1": "DEF-spine.002", "Spine2": "DEF-spine.003", "Neck": "DEF-spine.004",
          "Head": "DEF-spine.006", "HeadTop_End": "DEF-spine.006_end",
          **{f"{S}{a}": f"DEF-{b}.{S[0]}" for S in ("Left", "Right") for a, b in (("Shoulder", "shoulder"), ("Arm", "upper_arm"), ("ForeArm", "forearm"),
             ("Hand", "hand"), ("UpLeg", "thigh"), ("Leg", "shin"), ("Foot", "foot"), ("ToeBase", "toe"), ("Toe_End", "toe_end"))},
          **{f"{S}Hand{f}{n}": f"DEF-{'thumb' if f == 'Thumb' else 'f_' + f.lower()}.0{n}.{S[0]}" for S in ("Left", "Right")
             for f in ("Thumb", "Index", "Middle", "Ring", "Pinky") for n in (1, 2, 3, 4)}}  # fmt: skip
RIGIFY_TWISTS = {
    f"{S}{a}": f"DEF-{b}.{S[0]}.001"
    for S in ("Left", "Right")
    for a, b in (("Arm", "upper_arm"), ("ForeArm", "forearm"), ("UpLeg", "thigh"), ("Leg", "shin"))
}
DAZ_TWISTS = {
    f"{s}{a}": f"{s}{b}"
    for s in "lr"
    for a, b in (("Shoulder", "ShldrTwist"), ("Elbow", "ForearmTwist"), ("Hip", "ThighTwist"), ("Knee", "ShinTwist"))
}


@pytest.mark.parametrize(
    "key, names, root, six, twists, leaves, ik",
    [("mixamo", UNITY, "Root", True, None, None, None), ("cmu", BIPED, "Bip01", False, None, None, None), ("walk", DAZ, None, False, DAZ_TWISTS, None, None),
     ("mixamo", RIGIFY, None, False, RIGIFY_TWISTS, None, None), ("mixamo", UNREAL, "root", False, None, UNREAL_LEAVES, UNREAL_IK)],
    ids=["unity-humanoid", "3ds-max-biped", "daz-twist-joints", "rigify-twist-segments", "unreal-twist-and-ik-bones"],
)  # fmt: skip
def test_other_conventions_map_and_move_as_the_original(
    model, originals, motions, tmp_path, key, names, root, six, twists, leaves, ik
):
    orig = originals[key]
    conv = write_read(convert(orig, names, root, six, twists, leaves, ik), tmp_path / f"{key}.bvh")
    if six:
        assert all(len(c) == 6 for c in conv.channels)
    m = map_joints(conv, model)
    assert m.matched_by == "structure"
    want = {rename(names, s): t for s, t, _ in motions[key].report.mapping}
    assert all(rename(names, s) != s for s in orig.names)  # every joint renamed
    got = targets(m)
    extra = {n for n in conv.names if n not in want}
    assert extra == ({root} if root else set()) | set((twists or {}).values()) | set((leaves or {}).values()) | {
        n for n, _, _ in ik or []
    }
    assert {n: got[n] for n in want} == want
    assert all(got[n] is None for n in extra)
    # said how: the structure, and the names agree with it where they name a part
    how = {s: h for s, _, h in m.source}
    assert all(how[n].startswith("structure") for n in conv.names)
    assert "drives nothing" in how[conv.names[0]] if root else True
    for n in (twists or {}).values():
        assert "inside the" in how[n] and "twist" in how[n]
    a, b = motions[key], retarget(conv, model)
    assert a.report.first_frame == b.report.first_frame
    pose_err = float(np.abs(b.poses - a.poses).max())
    root_err = float(np.abs(b.root_translation - a.root_translation).max())
    assert pose_err < POSE_ATOL and root_err < ROOT_ATOL, (pose_err, root_err)
    assert np.abs(a.poses).max() > 0.3  # and it is motion, not the rest pose


@pytest.mark.parametrize(
    "key, names, root, twists, lost",
    [("mixamo", UNITY, "Root", None, {"spine_03", "index_01_l", "thumb_03_r"}), ("cmu", BIPED, "Bip01", None, {"pelvis", "thigh_l", "upperarm_r"}),
     ("walk", DAZ, None, DAZ_TWISTS, {"spine_01", "neck_01", "upperarm_l"})],
    ids=["unity-humanoid", "3ds-max-biped", "daz-twist-joints"],
)  # fmt: skip
def test_the_names_alone_could_not(model, originals, key, names, root, twists, lost):
    """What issue 19 met: read through the naming tables alone, these skeletons lose joints (Unity's
    UpperChest and fingers) or the humanoid set (Biped's and Daz's names are in no table)."""
    conv = convert(originals[key], names, root, key == "mixamo", twists)
    by_names = {t for t in _by_names(conv, model).values() if t}
    assert lost <= set(map_joints(conv, model).target_to_source) - by_names


def test_names_decide_only_where_the_shape_leaves_a_choice(model, originals):
    """The one joint above the arms is the neck (the walk's torso_head drives neck_01); named a head,
    it drives the head: the shape cannot tell, the name can."""
    walk = originals["walk"]
    assert targets(map_joints(walk, model))["torso_head"] == "neck_01"
    renamed = Clip(**{**_fields(walk), "names": tuple("Head" if n == "torso_head" else n for n in walk.names)})
    assert targets(map_joints(renamed, model))["Head"] == "head"
    # names that contradict the shape do not move a joint: the legs' and arms' names swapped
    swap = {"lHip": "lElbow", "lElbow": "lHip", "rKnee": "rWrist", "rWrist": "rKnee"}
    crossed = Clip(**{**_fields(walk), "names": tuple(swap.get(n, n) for n in walk.names)})
    m = map_joints(crossed, model)
    got = targets(m)
    assert (got["lElbow"], got["lHip"], got["rWrist"], got["rKnee"]) == ("thigh_l", "lowerarm_l", "calf_r", "hand_r")
    assert "the name says" in {s: h for s, _, h in m.source}["lElbow"]
    # names for the wrong side: where the joints lie decides, with a warning
    mirrored = Clip(
        **{
            **_fields(walk),
            "names": tuple(re.sub(r"^([lr])(?=[A-Z])", lambda g: "r" if g[1] == "l" else "l", n) for n in walk.names),
        }
    )
    m = map_joints(mirrored, model)
    assert targets(m)["rHip"] == "thigh_l" and targets(m)["lWrist"] == "hand_r"
    assert any("rHip is named for the other side" in w for w in m.warnings)


# ---- not humanoids ---------------------------------------------------------------------------------
def _bvh(rows, frames=2):
    """BVH text for a rest skeleton: rows (name, parent, offset, end offset or None), metres."""
    names = [r[0] for r in rows]
    parents = [-1 if r[1] is None else names.index(r[1]) for r in rows]
    ends = [j for j, r in enumerate(rows) if r[3] is not None]
    chans = tuple((POS if j == 0 else ()) + ("Zrotation", "Xrotation", "Yrotation") for j in range(len(rows)))
    C = sum(len(c) for c in chans)
    fr = np.zeros((frames, C))
    fr[:, :3] = rows[0][2]
    fr[1, 5] = 10.0
    clip = Clip(names=tuple(names), parents=np.array(parents), offsets=np.array([r[2] for r in rows]), channels=chans, frame_time=1 / 30,
                frames=fr, end_parents=np.array(ends, dtype=np.int64), end_offsets=np.array([rows[j][3] for j in ends]).reshape(-1, 3))  # fmt: skip
    return format_bvh(clip)


def _limb(prefix, parent, offsets, end):
    rows, p = [], parent
    for i, o in enumerate(offsets):
        rows.append((f"{prefix}{i}", p, o, end if i == len(offsets) - 1 else None))
        p = f"{prefix}{i}"
    return rows


DOG = [("Hips", None, (0.0, 0.55, 0.0), None), ("Spine", "Hips", (0.0, 0.02, 0.2), None), ("Spine1", "Spine", (0.0, 0.0, 0.2), None),
       ("Chest", "Spine1", (0.0, 0.0, 0.15), None), ("Neck", "Chest", (0.0, 0.12, 0.08), None), ("Head", "Neck", (0.0, 0.06, 0.08), (0.0, 0.0, 0.15)),
       *_limb("LeftFrontLeg", "Chest", [(0.08, -0.05, 0.0), (0.0, -0.2, 0.0), (0.0, -0.2, 0.0), (0.0, -0.08, 0.02)], (0.0, 0.0, 0.04)),
       *_limb("RightFrontLeg", "Chest", [(-0.08, -0.05, 0.0), (0.0, -0.2, 0.0), (0.0, -0.2, 0.0), (0.0, -0.08, 0.02)], (0.0, 0.0, 0.04)),
       *_limb("LeftHindLeg", "Hips", [(0.08, -0.05, 0.0), (0.0, -0.2, 0.02), (0.0, -0.2, -0.04), (0.0, -0.08, 0.02)], (0.0, 0.0, 0.04)),
       *_limb("RightHindLeg", "Hips", [(-0.08, -0.05, 0.0), (0.0, -0.2, 0.02), (0.0, -0.2, -0.04), (0.0, -0.08, 0.02)], (0.0, 0.0, 0.04)),
       *_limb("Tail", "Hips", [(0.0, 0.02, -0.1), (0.0, 0.0, -0.12), (0.0, -0.02, -0.12)], (0.0, -0.02, -0.1))]  # fmt: skip
HAND = [("LeftHand", None, (0.0, 1.0, 0.0), None),
        *[r for f, z in zip(("Thumb", "Index", "Middle", "Ring", "Pinky"), (0.03, 0.02, 0.0, -0.02, -0.04))
          for r in _limb(f"Left{f}", "LeftHand", [(0.03 if f == "Thumb" else 0.09, -0.01, z), (0.04, 0.0, 0.0), (0.03, 0.0, 0.0)], (0.02, 0.0, 0.0))]]  # fmt: skip
SNAKE = _limb("Spine", None, [(0.0, 0.1, 0.0)] + [(0.0, 0.0, 0.2)] * 7, (0.0, 0.0, 0.1))


def _chain(names, parent, offsets, end):
    rows = []
    for n, o in zip(names, offsets):
        rows.append((n, parent, o, None))
        parent = n
    rows[-1] = (*rows[-1][:3], end)
    return rows


BIP01 = [("Bip01", None, (0.0, 0.95, 0.0), None), ("Bip01 Pelvis", "Bip01", (0.0, 0.0, 0.0), None), ("Bip01 Spine", "Bip01 Pelvis", (0.0, 0.08, 0.0), None),
         *[r for S, x in (("L", 1.0), ("R", -1.0)) for r in _chain([f"Bip01 {S} {n}" for n in ("Thigh", "Calf", "Foot", "Toe0")], "Bip01 Spine",
                                                                   [(0.09 * x, -0.14, 0.0), (0.0, -0.42, 0.0), (0.0, -0.41, 0.0), (0.0, -0.05, 0.12)], (0.0, 0.0, 0.05))],
         ("Bip01 Spine1", "Bip01 Spine", (0.0, 0.12, 0.0), None), ("Bip01 Spine2", "Bip01 Spine1", (0.0, 0.12, 0.0), None),
         ("Bip01 Neck", "Bip01 Spine2", (0.0, 0.14, 0.0), None), ("Bip01 Head", "Bip01 Neck", (0.0, 0.1, 0.02), None), ("Bip01 HeadNub", "Bip01 Head", (0.0, 0.18, 0.0), (0.0, 0.01, 0.0)),
         *[r for S, x in (("L", 1.0), ("R", -1.0)) for r in _chain([f"Bip01 {S} {n}" for n in ("Clavicle", "UpperArm", "Forearm", "Hand")], "Bip01 Neck",
                                                                   [(0.02 * x, -0.02, 0.0), (0.15 * x, 0.0, 0.0), (0.28 * x, 0.0, 0.0), (0.25 * x, 0.0, 0.0)], (0.15 * x, 0.0, 0.0))],
         *[(f"Bip01 {S} UpArmTwist", f"Bip01 {S} UpperArm", (0.14 * x, 0.0, 0.0), (0.02 * x, 0.0, 0.0)) for S, x in (("L", 1.0), ("R", -1.0))]]  # fmt: skip
BIP01_PARTS = {"Thigh": "thigh", "Calf": "calf", "Foot": "foot", "Toe0": "ball", "Clavicle": "clavicle", "UpperArm": "upperarm", "Forearm": "lowerarm", "Hand": "hand",
               "UpArmTwist": None}  # fmt: skip


def test_biped_hierarchy_with_the_legs_under_the_spine(model):
    """3ds Max Biped hangs the thighs from ``Bip01 Spine`` (under ``Bip01 Pelvis``) and the clavicles
    from ``Bip01 Neck``: where the legs meet the spine is a joint named spine, just above the one
    named pelvis; the names settle it.  A twist bone beside the upper arm drives nothing."""
    clip = parse_bvh(_bvh(_dfs(BIP01)), source="biped.bvh")
    got = targets(map_joints(clip, model))
    assert {n: got[n] for n in ("Bip01", "Bip01 Pelvis", "Bip01 Spine", "Bip01 Spine1", "Bip01 Spine2", "Bip01 Neck", "Bip01 Head", "Bip01 HeadNub")} == {
        "Bip01": None, "Bip01 Pelvis": "pelvis", "Bip01 Spine": "spine_01", "Bip01 Spine1": "spine_02", "Bip01 Spine2": "spine_03",
        "Bip01 Neck": "neck_01", "Bip01 Head": "head", "Bip01 HeadNub": None}  # fmt: skip
    for S in "LR":
        for n, part in BIP01_PARTS.items():
            assert got[f"Bip01 {S} {n}"] == (part and f"{part}_{S.lower()}"), n
    assert retarget(clip, model).poses.shape == (2, model.n_joints, 3)


def _dfs(rows):
    """Rows ordered depth-first (each joint's subtree right after it), as a BVH lists them."""
    kids: dict = {}
    for r in rows:
        kids.setdefault(r[1], []).append(r)
    out: list = []

    def walk(parent):
        for r in kids.get(parent, []):
            out.append(r)
            walk(r[0])

    walk(None)
    return out


@pytest.mark.parametrize(
    "rows, reason",
    [
        (DOG, "quadruped"),
        (
            HAND,
            "branches at one joint only (LeftHand, into 5 chains), where a humanoid branches at its pelvis and again at its chest: a hand rig",
        ),
        (SNAKE, "a single chain of 8 joints"),
    ],
    ids=["quadruped", "hand-rig", "single-chain"],
)
def test_non_humanoids_are_refused_with_the_reason(model, rows, reason):
    clip = parse_bvh(_bvh(rows), source="x.bvh")
    with pytest.raises(RetargetError) as e:
        retarget(clip, model)
    msg = str(e.value)
    assert msg.startswith("x.bvh: cannot drive a humanoid") and reason in msg, msg


def test_a_quadruped_named_like_a_humanoid_is_still_refused(model):
    """The dog with Mixamo's names on its legs: the names alone would give the whole humanoid set;
    the shape says quadruped and no naming overrules that (a mapping file still could)."""
    names = {
        f"{S}FrontLeg{i}": f"{S}{n}"
        for S in ("Left", "Right")
        for i, n in enumerate(("Shoulder", "Arm", "ForeArm", "Hand"))
    }
    names |= {
        f"{S}HindLeg{i}": f"{S}{n}"
        for S in ("Left", "Right")
        for i, n in enumerate(("UpLeg", "Leg", "Foot", "ToeBase"))
    }
    dog = [(names.get(n, n), names.get(p, p), o, e) for n, p, o, e in DOG]
    clip = parse_bvh(_bvh(dog), source="dog.bvh")
    named = {t for t in _by_names(clip, model).values() if t}
    assert {
        "pelvis",
        "spine_01",
        "head",
        *(f"{p}_{s}" for p in ("upperarm", "lowerarm", "thigh", "calf") for s in "lr"),
    } <= named
    with pytest.raises(
        RetargetError, match=r"dog.bvh: cannot drive a humanoid: .*a quadruped.*, whatever its joints are named"
    ):
        map_joints(clip, model)
    forced = map_joints(clip, model, mapping=dict(_by_names(clip, model)))
    assert forced.matched_by == "mapping file" and forced.target_to_source["thigh_l"] == clip.index("LeftUpLeg")


# ---- the command -------------------------------------------------------------------------------------
def test_mocap_command_says_how_each_joint_was_matched(model, originals, tmp_path):
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command(name="mocap")(mocap)
    app.command(name="noop")(lambda: None)
    path = tmp_path / "unity.bvh"
    path.write_text(format_bvh(convert(originals["walk"], WALK_UNITY, "Root", True)))
    r = CliRunner().invoke(app, ["mocap", str(path)])
    assert r.exit_code == 0, r.output
    out = r.stdout
    assert "matched by structure:" in out
    line = next(s for s in out.splitlines() if s.strip().startswith("LeftUpperLeg "))
    assert "thigh_l" in line and "structure and name" in line and "hip to knee" in line
    line = next(s for s in out.splitlines() if s.strip().startswith("Root "))
    assert "above the pelvis" in line
    dog = tmp_path / "dog.bvh"
    dog.write_text(_bvh(DOG))
    r = CliRunner().invoke(app, ["mocap", str(dog)])
    assert r.exit_code == 1 and "quadruped" in r.stderr
