"""Retarget a BVH clip onto the body model's skeleton: joint mapping, rest-pose alignment, root motion.

Mapping.  By the skeleton's structure (:mod:`pipeline.mocap.structure`): the pelvis is where both
legs and the chain to the head meet, the chest where the arms split off it; legs, arms, spine, neck
and fingers are read from the rest pose's bones (straight bones of human proportion, which way is
down, which side is left), whatever the joints are called and whatever extra roots, twist, roll or
IK joints the tool adds.  Names are evidence: source joint names (any ``prefix:`` such as
``mixamorig:`` stripped, then lower-cased without separators) are looked up in one table per
convention (CMU (cgspeed conversion), Mixamo, GAMES-105, game engine / Unreal (the body model's own
``game_engine`` names), Biovision-like (Biovision, MotionBuilder, Daz/Poser)), else read word by
word (``LeftUpperLeg``, ``Bip01 L Thigh``, ``DEF-thigh.L``); they decide where the shape leaves a
choice (one joint above the arms: neck, or head if so named) and are reported beside each joint
("structure and name", "structure", "structure (the name says ...)").  The convention whose table
knows the most names is reported.  When the structure does not read as a standing humanoid, the
tables decide alone, as they did before the structure was read (a "shoulder" joint with three
bones to the hand is the clavicle, with two the upper arm; without a hand, its bone shorter than
0.8 of the next makes it a clavicle), with a warning saying why.  A user mapping file (JSON
``{source_name: target_name_or_null}``) is laid over either.  A clip must provide the humanoid
set (pelvis, a spine joint, neck or head, both upper arms, forearms, thighs and calves), otherwise
:class:`RetargetError` says why the structure is not a humanoid's and what the names lack.

Motion transfer (per frame f, all in world terms, metres, +Y up, +Z front; the rest poses of both
skeletons have every world rotation equal to the identity, so a joint's world rotation is its
rotation away from rest):

- Each mapped target joint j aims at the next mapped joint k down its main chain (a spine joint at
  the next spine joint or the neck, the hand at the middle finger, the thigh at the calf...); the
  source bone is s = src(j) -> t = src(k).  With d_t = J_k - J_j the target rest bone, d_s0 the
  source rest bone and d_s(f) the posed source bone,
      C = swing(d_t -> d_s0)                  constant rest-pose alignment (T-pose or A-pose sources
                                              onto the body's A-pose rest),
      Q_j(f) = Delta(f) S_a(f) C,             Delta(f) = swing(S_a(f) d_s0 -> d_s(f)),
  where S_a(f) is the world rotation of the source joint that carries t (s itself, or the last
  non-coincident joint between s and t) and swing(u -> v) the smallest rotation taking direction u
  to v.  The posed target bone Q_j d_t points exactly along the source bone; Delta is the identity
  unless the source bone spans several source joints.
- Twist: the twist about the bone comes from the source joint's full world rotation S_a (how the
  capture turned the bone about its own axis is kept), relative to a rest alignment C that has no
  twist of its own (a swing), i.e. the two rests are assumed to agree about the bone's roll, as a
  palms-down T-pose and the body's palms-down A-pose do.  Only Delta is swing-only.
- Leaf joints (no mapped joint further down: head, toes, hands without fingers) aim at their
  source's first non-coincident child or End Site and the target's next joint (or the bone's
  local Y axis); with nothing to aim at, the source rotation is taken as it is (C = I).
- The pelvis takes the source hips' full rotation with C fitted to two directions, pelvis -> spine
  and right -> left thigh, so its heading and tilt match.
- Unmapped target joints keep their rest pose relative to their parent.
- Local pose: R_j = Q_parent(j)^T Q_j and theta_j = log(O_j^T R_j O_j), the body model's Eq. 3.
- Root motion: the pelvis follows the source hips scaled by leg_target / leg_source (hip-to-ankle,
  rest poses), horizontal and vertical, then lifted or lowered once so that in frame 0 the lowest
  foot vertex of the skinned body touches y = 0.  ``Motion.root_translation`` is added to the posed
  body (``BodyModel.posed`` leaves ``Root`` at the origin).
- A reference first frame: exporters often write the skeleton's bind pose (a T-pose) as frame 0
  ahead of the capture (the CMU clip here: a joint turns 136 degrees from its frame 0 to frame 1,
  then at most 5 degrees a frame).  Played, it is a jump in one frame that no cloth follows, so
  a first frame from which some joint turns more than ``REFERENCE_TURN_DEG`` to the next, and
  more than ``REFERENCE_RATIO`` times the largest turn between any two frames of the following
  second, is left out with a warning (``RetargetReport.first_frame`` = 1).
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.body.model import BodyModel, skin_vertices
from pipeline.geometry import rodrigues
from pipeline.mocap.bvh import Clip, ClipFrame, detect_frame, forward_kinematics
from pipeline.mocap.structure import NotHumanoid, match_structure, part_of

REFERENCE_TURN_DEG = 45.0  # degrees a joint turns from a reference first frame to the next, at least
REFERENCE_RATIO = 4.0  # ... and this many times the largest turn a frame over the following second

SIDES = (("l", "left"), ("r", "right"))
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
SHOULDER = "?shoulder_{s}"  # a "shoulder" name: resolved to clavicle_{s} or upperarm_{s} by the hierarchy

# The humanoid set a clip must provide: (description, acceptable targets).
REQUIRED = (
    ("pelvis/hips", ("pelvis",)),
    ("spine", ("spine_01", "spine_02", "spine_03")),
    ("neck or head", ("neck_01", "head")),
    ("left upper arm", ("upperarm_l",)),
    ("right upper arm", ("upperarm_r",)),
    ("left forearm", ("lowerarm_l",)),
    ("right forearm", ("lowerarm_r",)),
    ("left thigh", ("thigh_l",)),
    ("right thigh", ("thigh_r",)),
    ("left calf", ("calf_l",)),
    ("right calf", ("calf_r",)),
)
# Main-chain child of target joints with several children (others: their only child).
_PRIMARY_CHILD = {
    "Root": "pelvis",
    "pelvis": "spine_01",
    "spine_03": "neck_01",
    "hand_l": "middle_01_l",
    "hand_r": "middle_01_r",
}


class RetargetError(ValueError):
    """A clip that cannot drive the body model (too few humanoid joints, a bad mapping file)."""


def normalise(name: str) -> str:
    """Joint name key: any ``prefix:`` (or ``path|``) dropped, lower case, letters and digits only."""
    return re.sub(r"[^0-9a-z]", "", name.rsplit(":", 1)[-1].rsplit("|", 1)[-1].lower())


def _sided(entries: dict[str, str | None]) -> dict[str, str | None]:
    """Expand ``{S}`` (Left/Right), ``{s}`` (l/r) in keys and ``{s}`` in targets."""
    out: dict[str, str | None] = {}
    for key, target in entries.items():
        if "{" not in key:
            out[normalise(key)] = target
            continue
        for s, side in SIDES:
            k = key.replace("{S}", side).replace("{s}", s)
            t = None if target is None else target.replace("{s}", s)
            out[normalise(k)] = t
    return out


def _fingers(pattern: str, first: int, last_unused: int | None) -> dict[str, str | None]:
    """Finger names: ``pattern`` with {F} (Thumb, Index...) and {n}, numbered from ``first``."""
    out: dict[str, str | None] = {}
    for f in FINGERS:
        for n in range(3):
            out[pattern.replace("{F}", f.capitalize()).replace("{n}", str(first + n))] = f"{f}_0{n + 1}_{{s}}"
        if last_unused is not None:
            out[pattern.replace("{F}", f.capitalize()).replace("{n}", str(first + 3))] = None
    return out


# None = a known name of the convention that drives nothing (helper joints, end bones).
TABLES: dict[str, dict[str, str | None]] = {
    "Mixamo": _sided(
        {
            "Hips": "pelvis",
            "Spine": "spine_01",
            "Spine1": "spine_02",
            "Spine2": "spine_03",
            "Neck": "neck_01",
            "Head": "head",
            "HeadTop_End": None,
            "{S}Shoulder": SHOULDER,
            "{S}Arm": "upperarm_{s}",
            "{S}ForeArm": "lowerarm_{s}",
            "{S}Hand": "hand_{s}",
            "{S}UpLeg": "thigh_{s}",
            "{S}Leg": "calf_{s}",
            "{S}Foot": "foot_{s}",
            "{S}ToeBase": "ball_{s}",
            "{S}Toe_End": None,
            **_fingers("{S}Hand{F}{n}", 1, 4),
        }
    ),  # fmt: skip
    "CMU": _sided(
        {
            "Hips": "pelvis",
            "LowerBack": "spine_01",
            "Spine": "spine_02",
            "Spine1": "spine_03",
            "Neck": None,
            "Neck1": "neck_01",
            "Head": "head",
            "{S}Shoulder": SHOULDER,
            "{S}Arm": "upperarm_{s}",
            "{S}ForeArm": "lowerarm_{s}",
            "{S}Hand": "hand_{s}",
            "{S}FingerBase": None,
            "{s}Fingers": None,
            "{s}Thumb": None,
            "{S}HandIndex1": None,
            "{s}HipJoint": None,
            "{S}UpLeg": "thigh_{s}",
            "{S}Leg": "calf_{s}",
            "{S}Foot": "foot_{s}",
            "{S}ToeBase": "ball_{s}",
        }
    ),  # fmt: skip
    "GAMES-105": _sided(
        {
            "RootJoint": "pelvis",
            "pelvis_lowerback": "spine_01",
            "lowerback_torso": "spine_03",
            "torso_head": "neck_01",
            "{s}Torso_Clavicle": "clavicle_{s}",
            "{s}Shoulder": SHOULDER,
            "{s}Elbow": "lowerarm_{s}",
            "{s}Wrist": "hand_{s}",
            "{s}Hip": "thigh_{s}",
            "{s}Knee": "calf_{s}",
            "{s}Ankle": "foot_{s}",
            "{s}ToeJoint": "ball_{s}",
        }
    ),  # fmt: skip
    "game engine (Unreal)": _sided(
        {
            "root": None,
            "pelvis": "pelvis",
            "spine_01": "spine_01",
            "spine_02": "spine_02",
            "spine_03": "spine_03",
            "spine_04": None,
            "spine_05": None,
            "neck_01": "neck_01",
            "neck_02": None,
            "head": "head",
            "clavicle_{s}": "clavicle_{s}",
            "upperarm_{s}": "upperarm_{s}",
            "lowerarm_{s}": "lowerarm_{s}",
            "hand_{s}": "hand_{s}",
            "thigh_{s}": "thigh_{s}",
            "calf_{s}": "calf_{s}",
            "foot_{s}": "foot_{s}",
            "ball_{s}": "ball_{s}",
            "upperarm_twist_01_{s}": None,
            "lowerarm_twist_01_{s}": None,
            "thigh_twist_01_{s}": None,
            "calf_twist_01_{s}": None,
            "ik_foot_root": None,
            "ik_hand_root": None,
            "ik_foot_{s}": None,
            "ik_hand_{s}": None,
            **{f"{f}_0{n}_{{s}}": f"{f}_0{n}_{{s}}" for f in FINGERS for n in (1, 2, 3)},
            **{f"{f}_metacarpal_{{s}}": None for f in FINGERS},
        }
    ),  # fmt: skip
    "Biovision": _sided(
        {
            "Hips": "pelvis",
            "Hip": "pelvis",
            "Pelvis": "pelvis",
            "Abdomen": "spine_01",
            "Waist": "spine_01",
            "Spine": "spine_01",
            "Chest": "spine_02",
            "Chest2": "spine_03",
            "Chest3": None,
            "Chest4": None,
            "Neck": "neck_01",
            "Head": "head",
            "HeadEnd": None,
            "{S}Collar": "clavicle_{s}",
            "{s}Collar": "clavicle_{s}",
            "{S}Clavicle": "clavicle_{s}",
            "{S}Shoulder": SHOULDER,
            "{S}UpArm": "upperarm_{s}",
            "{S}UpperArm": "upperarm_{s}",
            "{s}Shldr": "upperarm_{s}",
            "{S}LowArm": "lowerarm_{s}",
            "{S}LowerArm": "lowerarm_{s}",
            "{S}ForeArm": "lowerarm_{s}",
            "{s}ForeArm": "lowerarm_{s}",
            "{S}Elbow": "lowerarm_{s}",
            "{S}Hand": "hand_{s}",
            "{s}Hand": "hand_{s}",
            "{S}Wrist": "hand_{s}",
            "{S}UpLeg": "thigh_{s}",
            "{S}UpperLeg": "thigh_{s}",
            "{S}Thigh": "thigh_{s}",
            "{s}Thigh": "thigh_{s}",
            "{S}Hip": "thigh_{s}",
            "{S}LowLeg": "calf_{s}",
            "{S}LowerLeg": "calf_{s}",
            "{S}Shin": "calf_{s}",
            "{s}Shin": "calf_{s}",
            "{S}Knee": "calf_{s}",
            "{S}Leg": "calf_{s}",
            "{S}Foot": "foot_{s}",
            "{s}Foot": "foot_{s}",
            "{S}Ankle": "foot_{s}",
            "{S}Toe": "ball_{s}",
            "{S}Toes": "ball_{s}",
            "{S}ToeBase": "ball_{s}",
        }
    ),  # fmt: skip
}


@dataclasses.dataclass(frozen=True)
class JointMapping:
    """Which source joint drives which body-model joint.

    Attributes:
        convention: the naming convention recognised (``"CMU"``, ``"Mixamo"``, ...), with
            ``" + mapping file"`` when one was laid over it.
        names_known: how many source joint names the convention's table knows.
        source: per source joint (clip order): (source name, target name or None, how it was decided).
        target_to_source: target joint name -> source joint index.
        warnings: doubts (conflicting names, decisions by the hierarchy that were close).
        matched_by: ``"structure"`` (the skeleton's shape decided, names as evidence), ``"names"``
            (the structure did not read as a humanoid; the naming tables decided) or ``"mapping
            file"`` (the shape is not a humanoid's, only a mapping file can make it drive one).
    """

    convention: str
    names_known: int
    source: tuple[tuple[str, str | None, str], ...]
    target_to_source: dict[str, int]
    warnings: tuple[str, ...] = ()
    matched_by: str = "structure"


def load_mapping_file(path: str | Path) -> dict[str, str | None]:
    """A user mapping file: JSON object ``{source_joint_name: target_joint_name or null}``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as e:
        raise RetargetError(f"mapping file {path}: cannot read: {e.strerror or e}") from None
    except json.JSONDecodeError as e:
        raise RetargetError(f"mapping file {path}: not JSON: {e}") from None
    if not isinstance(doc, dict) or not all(
        isinstance(k, str) and (v is None or isinstance(v, str)) for k, v in doc.items()
    ):
        raise RetargetError(f'mapping file {path}: must be a JSON object {{"source_name": "target_name" or null}}')
    return doc


def _coincident(clip: Clip, j: int, tol: float) -> bool:
    return bool(np.linalg.norm(clip.offsets[j]) <= tol)


def _span(clip: Clip) -> float:
    P = np.vstack([clip.rest_positions, clip.rest_end_positions])
    return max(float(np.ptp(P, axis=0).max()), 1e-9)


def _path(clip: Clip, ancestor: int, j: int) -> list[int] | None:
    """Joints from ancestor to j inclusive, or None if j is not below ancestor."""
    out = [j]
    while out[-1] != ancestor:
        p = int(clip.parents[out[-1]])
        if p < 0:
            return None
        out.append(p)
    return out[::-1]


def _end_point(clip: Clip, s: int, tol: float) -> tuple[str, int, int] | None:
    """Where source joint s's own bone ends: ('joint', index, carrier) for its first non-coincident
    descendant down its biggest child subtree, or ('end', end-site index, carrier) for an End Site.
    The carrier is the joint whose rotation moves that point (coincident joints skipped up to s)."""
    j = s
    while True:
        kids = clip.children[j]
        ends = np.flatnonzero(clip.end_parents == j)
        if kids:
            sizes = [len(clip.subtree(k)) for k in kids]
            k = kids[int(np.argmax(sizes))]
            if not _coincident(clip, k, tol):
                return "joint", k, _carrier(clip, s, j, tol)
            j = k
            continue
        for e in ends:
            if np.linalg.norm(clip.end_offsets[e]) > tol:
                return "end", int(e), _carrier(clip, s, j, tol)
        return None


def _carrier(clip: Clip, s: int, a: int, tol: float) -> int:
    """Climb from a towards s over joints coincident with their parent: their rotation and their
    parent's act on the same point, and the outermost one (nearest s) is the bone's own joint."""
    while a != s and _coincident(clip, a, tol):
        a = int(clip.parents[a])
    return a


def _resolve_shoulder(clip: Clip, j: int, side: str, table: dict[str, str | None], tol: float) -> tuple[str, str]:
    """Clavicle or upper arm for an ambiguous 'shoulder' joint: count the bones to the hand."""
    hand = None
    for k in clip.subtree(j):
        if table.get(normalise(clip.names[k])) == f"hand_{side}":
            hand = k
            break
    if hand is not None:
        path = _path(clip, j, hand) or []
        bones = sum(1 for k in path[1:] if not _coincident(clip, k, tol))
        if bones >= 3:
            return (
                f"clavicle_{side}",
                f"hierarchy: {bones} bones down to {clip.names[hand]} (clavicle, upper arm, forearm)",
            )
        if bones == 2:
            return f"upperarm_{side}", f"hierarchy: 2 bones down to {clip.names[hand]} (upper arm, forearm)"
    # bone lengths: a clavicle is much shorter than the upper arm after it
    first = _end_point(clip, j, tol)
    if first is not None and first[0] == "joint":
        k = first[1]
        nxt = _end_point(clip, k, tol)
        l0 = np.linalg.norm(clip.rest_positions[k] - clip.rest_positions[j])
        if nxt is not None:
            p = clip.rest_positions[nxt[1]] if nxt[0] == "joint" else clip.rest_end_positions[nxt[1]]
            l1 = np.linalg.norm(p - clip.rest_positions[k])
            if l0 < 0.8 * l1:
                return f"clavicle_{side}", f"bone lengths: {l0:.3g} against {l1:.3g} for the next bone (a clavicle)"
            return f"upperarm_{side}", f"bone lengths: {l0:.3g} against {l1:.3g} for the next bone (an upper arm)"
    return f"upperarm_{side}", "no hand and no next bone below it: taken as the upper arm"


def _named(clip: Clip, convention: str, known: int) -> list[set[str] | None]:
    """Per source joint, the parts the naming tables say (the recognised convention's first, then
    any table's), ``{"none"}`` for names that drive nothing, None where no table knows the name."""
    out: list[set[str] | None] = []
    for name in clip.names:
        key = normalise(name)
        tabs = [TABLES[convention]] if known and key in TABLES[convention] else [t for t in TABLES.values() if key in t]
        if not tabs:
            out.append(None)
            continue
        parts: set[str] = set()
        for tab in tabs:
            t = tab[key]
            parts |= {"clavicle", "upperarm"} if t is not None and t.startswith("?shoulder_") else {part_of(t)}
        out.append(parts)
    return out


def _map_by_names(
    clip: Clip, convention: str, table: dict[str, str | None], tol: float
) -> dict[int, tuple[str | None, str]]:
    """The naming table's mapping ("shoulder" decided by the hierarchy): source index -> (target, how)."""
    assigned: dict[int, tuple[str | None, str]] = {}
    for j, name in enumerate(clip.names):
        key = normalise(name)
        if key not in table:
            continue
        t = table[key]
        if t is not None and t.startswith("?shoulder_"):
            t, how = _resolve_shoulder(clip, j, t[-1], table, tol)
            assigned[j] = (t, f"name ({convention}), {how}")
        else:
            assigned[j] = (t, f"name ({convention})" if t else f"name ({convention}): drives nothing")
    return assigned


def _by_target(clip: Clip, assigned: dict[int, tuple[str | None, str]], warnings: list[str]) -> dict[str, int]:
    """target -> source index; a target named twice goes to the joint nearer the root (warned, and
    the other joint's row says so)."""
    target_to_source: dict[str, int] = {}
    for j in sorted(assigned):
        t, how = assigned[j]
        if t is None:
            continue
        if t in target_to_source:
            other = target_to_source[t]
            warnings.append(
                f"{clip.names[j]} and {clip.names[other]} both name {t}: {clip.names[other]} (nearer the root) drives it"
            )
            assigned[j] = (None, how + f"; {t} already driven by {clip.names[other]}")
            continue
        target_to_source[t] = j
    return target_to_source


def _missing(target_to_source: dict[str, int]) -> list[str]:
    """The humanoid parts (REQUIRED) no joint drives, described with their target names."""
    return [desc + f" ({'/'.join(ts)})" for desc, ts in REQUIRED if not any(t in target_to_source for t in ts)]


def map_joints(
    clip: Clip,
    model: BodyModel | None = None,
    mapping: dict[str, str | None] | str | Path | None = None,
    frame: ClipFrame | None = None,
) -> JointMapping:
    """Map a clip's joints onto the body model's joints.

    The skeleton's structure decides (:func:`pipeline.mocap.structure.match_structure`), with the
    names as evidence; when the structure does not read as a humanoid, the naming tables decide
    alone (with a warning saying why the structure could not).  A mapping file is laid over either.

    Args:
        clip: the parsed clip.
        model: the body model (its joint names validate a mapping file); None: the names in the tables.
        mapping: a user mapping ``{source_name: target_name or None}`` or the path of a JSON file
            holding one; laid over the structure's (or the names') mapping.
        frame: units and axes of the clip (default :func:`pipeline.mocap.bvh.detect_frame`).
    Returns:
        the :class:`JointMapping`.
    Raises:
        RetargetError: the clip lacks the humanoid set (the message says why its structure is not a
            humanoid's, names what is missing and lists the clip's joints), or the mapping names
            joints that do not exist.
    """
    target_names = (
        set(model.joint_names)
        if model is not None
        else {t for tab in TABLES.values() for t in tab.values() if t and not t.startswith("?")}
    )
    tol = 1e-6 * _span(clip)
    keys = [normalise(n) for n in clip.names]
    scores = {name: sum(1 for k in keys if k in tab) for name, tab in TABLES.items()}
    convention = max(scores, key=lambda n: scores[n])  # first table wins ties
    known = scores[convention]
    table = TABLES[convention] if known else {}
    warnings: list[str] = []
    convention_label = convention if known else "unknown"

    frame = detect_frame(clip) if frame is None else frame
    structure_reason, definite = None, False
    try:
        sm = match_structure(clip, frame, _named(clip, convention, known))
        assigned: dict[int, tuple[str | None, str]] = {j: (sm.targets.get(j), sm.how[j]) for j in range(clip.n_joints)}
        matched_by = "structure"
        warnings += sm.warnings
    except NotHumanoid as e:
        structure_reason, definite = str(e), e.definite
        assigned = (
            {} if e.definite else _map_by_names(clip, convention, table, tol)
        )  # a dog named like Mixamo is still a dog
        matched_by = "mapping file" if e.definite else "names"

    if mapping is not None:
        user = load_mapping_file(mapping) if isinstance(mapping, (str, Path)) else dict(mapping)
        bad_targets = sorted({t for t in user.values() if t is not None and t not in target_names})
        by_name = {n: j for j, n in enumerate(clip.names)}
        by_stripped = {n.rsplit(":", 1)[-1]: j for j, n in enumerate(clip.names)}
        bad_sources = [s for s in user if s not in by_name and s not in by_stripped]
        if bad_targets or bad_sources:
            parts = []
            if bad_sources:
                parts.append(
                    f"source joints not in the clip: {', '.join(bad_sources)} (the clip has {', '.join(clip.names)})"
                )
            if bad_targets:
                parts.append(
                    f"target joints not in the body model: {', '.join(bad_targets)} (it has {', '.join(sorted(target_names))})"
                )
            raise RetargetError(
                f"{'mapping file ' + str(mapping) if isinstance(mapping, (str, Path)) else 'mapping'}: "
                + "; ".join(parts)
            )
        overridden = {by_name.get(s, by_stripped.get(s)) for s in user}
        for j, (t, _) in list(assigned.items()):  # a target the file gives to another joint is that joint's
            if j not in overridden and t is not None and t in user.values():
                assigned[j] = (None, f"{assigned[j][1]}; {t} given to another joint by the mapping file")
        for s, t in user.items():
            j = by_name.get(s, by_stripped.get(s))
            assigned[j] = (t, "mapping file")
        convention_label = "mapping file" if not known else f"{convention} + mapping file"

    target_to_source = _by_target(clip, assigned, warnings)
    missing = _missing(target_to_source)
    if missing:
        if structure_reason is None:
            why = f"with the mapping file there is no joint for {'; '.join(missing)}"
        elif not definite:
            why = f"{structure_reason}; and by names there is no joint for {'; '.join(missing)}"
        else:
            by_names = _missing(_by_target(clip, _map_by_names(clip, convention, table, tol), []))
            why = structure_reason + (
                f"; by names there is no joint for {'; '.join(by_names)} either"
                if by_names
                else ", whatever its joints are named"
            )
            why += f"; with the mapping file there is no joint for {'; '.join(missing)}" if mapping is not None else ""
        found = (
            ", ".join(f"{clip.names[j]}->{t}" for t, j in sorted(target_to_source.items(), key=lambda kv: kv[1]))
            or "none"
        )
        raise RetargetError(
            f"{clip.source}: cannot drive a humanoid: {why}. "
            f"Convention guessed: {convention_label} ({known} of {clip.n_joints} names known); mapped: {found}; "
            f"the clip's joints: {', '.join(clip.names)}. "
            'Give a mapping file (JSON {"source_name": "target_name"}) to name them.'
        )
    if structure_reason is not None:
        warnings.append(
            f"mapped by names alone: the skeleton's structure does not read as a humanoid ({structure_reason})"
        )
    rows = tuple((n, *assigned.get(j, (None, "unknown name"))) for j, n in enumerate(clip.names))
    return JointMapping(convention=convention_label, names_known=known, source=rows, target_to_source=target_to_source,
                        warnings=tuple(warnings), matched_by=matched_by)  # fmt: skip


# ---- the transfer ------------------------------------------------------------------------------
def swing(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction u to direction v.  (..., 3), (..., 3) -> (..., 3, 3).

    For opposite directions, a half turn about an axis perpendicular to u.
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u, v = np.broadcast_arrays(u, v)
    un = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-300)
    vn = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)
    axis = np.cross(un, vn)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.sum(un * vn, axis=-1, keepdims=True)
    angle = np.arctan2(s, c)
    unit = axis / np.where(s < 1e-12, 1.0, s)
    flip = (s[..., 0] < 1e-12) & (c[..., 0] < 0)
    if np.any(flip):
        alt = np.cross(un[flip], np.array([1.0, 0.0, 0.0]))
        bad = np.linalg.norm(alt, axis=-1) < 1e-6
        alt[bad] = np.cross(un[flip][bad], np.array([0.0, 1.0, 0.0]))
        unit[flip] = alt / np.linalg.norm(alt, axis=-1, keepdims=True)
    return rodrigues(unit * angle)


def _triad(x: np.ndarray, y: np.ndarray) -> np.ndarray | None:
    """(3, 3) orthonormal frame with first axis along x and second in the x-y plane (columns);
    None when x is zero or y is parallel to it."""
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        return None
    e1 = x / nx
    e2 = y - (y @ e1) * e1
    n2 = np.linalg.norm(e2)
    if n2 < 1e-6 * max(np.linalg.norm(y), 1e-12):
        return None
    e2 /= n2
    return np.column_stack([e1, e2, np.cross(e1, e2)])


@dataclasses.dataclass(frozen=True)
class RetargetReport:
    """What the importer found and decided, for people and for JSON (:meth:`to_dict`)."""

    source: str
    convention: str
    names_known: int
    source_joints: int
    mapping: tuple[tuple[str, str | None, str], ...]
    targets_driven: tuple[str, ...]
    targets_at_rest: tuple[str, ...]
    frames: int
    fps: float
    unit_name: str
    unit_factor: float
    up: str
    front: str
    frame_basis: tuple[str, ...]
    leg_source_m: float
    leg_target_m: float
    scale: float
    warnings: tuple[str, ...]
    first_frame: int = 0
    matched_by: str = "structure"

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["mapping"] = [{"source": s, "target": t, "how": h} for s, t, h in self.mapping]
        d["duration_s"] = self.frames / self.fps
        return d


@dataclasses.dataclass(frozen=True, eq=False)
class Motion:
    """A clip retargeted onto the body model.

    Attributes:
        poses: (F, J, 3) float64 axis-angle per body-model joint, in its rest bone frame (the
            model's ``pose`` argument); unmapped joints zero.
        root_translation: (F, 3) float64 metres, added to the posed body: world = posed + this.
        fps: frames per second.
        joint_names: the body model's J joint names.
        report: what was found and decided (:class:`RetargetReport`).
    """

    poses: np.ndarray
    root_translation: np.ndarray
    fps: float
    joint_names: tuple[str, ...]
    report: RetargetReport

    @property
    def n_frames(self) -> int:
        return self.poses.shape[0]

    def world_joints(
        self, model: BodyModel, betas: np.ndarray | None = None, frames: slice | np.ndarray | None = None
    ) -> np.ndarray:
        """(F', J, 3) world joint positions of the posed body (metres) for the chosen frames."""
        sel = slice(None) if frames is None else frames
        J = model.joints(betas)
        G = model.joint_transforms(self.poses[sel], J)
        return G[..., :3, 3] + self.root_translation[sel][..., None, :]

    def world_vertices(
        self,
        model: BodyModel,
        frames: int | np.ndarray,
        betas: np.ndarray | None = None,
        vertices: np.ndarray | None = None,
    ) -> np.ndarray:
        """Skinned body vertices in the world (metres).

        Args:
            frames: one frame index, or (F',) indices.
            vertices: optional (V,) bool mask or (V',) indices: skin only these (e.g. the feet).
        Returns:
            (V', 3) for one frame, (F', V', 3) for several.
        """
        one = np.ndim(frames) == 0
        sel = np.atleast_1d(frames)
        J = model.joints(betas)
        A = model.skinning_matrices(model.joint_transforms(self.poses[sel], J), J)
        vi = slice(None) if vertices is None else vertices
        v = skin_vertices(model.shape(betas)[vi], model.skin_indices[vi], model.skin_weights[vi], A)
        v += self.root_translation[sel][:, None, :]
        return v[0] if one else v


def retarget(
    clip: Clip,
    model: BodyModel,
    betas: np.ndarray | None = None,
    mapping: dict[str, str | None] | str | Path | None = None,
    frame: ClipFrame | None = None,
) -> Motion:
    """Retarget a BVH clip onto the body model (see the module docstring for the maths).

    Args:
        clip: the parsed clip (:func:`pipeline.mocap.bvh.read_bvh`).
        model: the body model.
        betas: (K,) shape of the body to drive (None: the mean body); it sets the bone directions
            and the leg length the root motion is scaled by.
        mapping: a user mapping (dict or JSON file) laid over the detected convention.
        frame: units and axes (default :func:`pipeline.mocap.bvh.detect_frame`).
    Returns:
        the :class:`Motion`.
    Raises:
        RetargetError: the clip cannot drive a humanoid (what is missing is named).
    """
    frame = detect_frame(clip) if frame is None else frame
    jm = map_joints(clip, model, mapping, frame)
    kin = forward_kinematics(clip, frame)
    tol = 1e-6 * _span(clip)
    names = model.joint_names
    idx = {n: i for i, n in enumerate(names)}
    Jt = model.joints(betas)
    O = model.rest_rotations
    F, NJ = clip.n_frames, model.n_joints
    src = jm.target_to_source
    P, R = kin.positions, kin.rotations
    P0, E0, EP = kin.rest_positions, kin.rest_end_positions, kin.end_positions
    span_m = float(np.ptp(P0, axis=0).max())
    kids: list[list[int]] = [[] for _ in names]
    for j in range(1, NJ):
        kids[model.parents[j]].append(j)

    def primary(j: int) -> int | None:
        if not kids[j]:
            return None
        pref = _PRIMARY_CHILD.get(names[j])
        return idx[pref] if pref in idx and idx[pref] in kids[j] else kids[j][0]

    def aim(j: int) -> int | None:
        """The next mapped target joint down j's main chain whose source joint is not where j's is."""
        k = primary(j)
        while k is not None and (
            names[k] not in src or np.linalg.norm(P0[src[names[k]]] - P0[src[names[j]]]) <= 1e-6 * span_m
        ):
            k = primary(k)
        return k

    warnings = list(clip.warnings) + list(frame.warnings) + list(jm.warnings)
    Q = np.empty((F, NJ, 3, 3))
    for j in range(NJ):
        p = model.parents[j]
        parent_Q = Q[:, p] if p >= 0 else np.broadcast_to(np.eye(3), (F, 3, 3))
        name = names[j]
        if name not in src:
            Q[:, j] = parent_Q
            continue
        s = src[name]
        if name == "pelvis":
            k = aim(j)
            ts = src[names[k]] if k is not None else None
            up_t = (Jt[k] - Jt[j]) if k is not None else np.array([0.0, 1.0, 0.0])
            up_s = (P0[ts] - P0[s]) if ts is not None else np.array([0.0, 1.0, 0.0])
            lat_t = Jt[idx["thigh_l"]] - Jt[idx["thigh_r"]]
            lat_s = P0[src["thigh_l"]] - P0[src["thigh_r"]]
            Fs, Ft = _triad(lat_s, up_s), _triad(lat_t, up_t)
            C = Fs @ Ft.T if Fs is not None and Ft is not None else swing(up_t, up_s)
            Q[:, j] = R[:, s] @ C
            continue
        k = aim(j)
        t_pos = t_rest = None
        a = s
        if k is not None:
            t = src[names[k]]
            if _path(clip, s, t) is None:
                warnings.append(
                    f"{clip.names[t]} (-> {names[k]}) is not below {clip.names[s]} (-> {name}) in the clip: {name} aims at its own bone end instead"
                )
                k = None
            else:
                a = _carrier(clip, s, int(clip.parents[t]), tol)
                t_rest, t_pos = P0[t], P[:, t]
                d_t = Jt[k] - Jt[j]
        if k is None:
            end = _end_point(clip, s, tol)
            nxt = primary(j)
            d_t = (Jt[nxt] - Jt[j]) if nxt is not None else O[j][:, 1]
            if end is not None:
                kind, e, a = end
                t_rest, t_pos = (P0[e], P[:, e]) if kind == "joint" else (E0[e], EP[:, e])
        if t_rest is None:  # nothing to aim at: the source rotation as it is
            Q[:, j] = R[:, s]
            continue
        d_s0 = t_rest - P0[s]
        d_s = t_pos - P[:, s]
        C = swing(d_t, d_s0)
        Q0 = R[:, a] @ C
        delta = swing(np.einsum("fab,b->fa", Q0, d_t), d_s)
        Q[:, j] = delta @ Q0

    # local rotations in the rest bone frames (Eq. 3): R_j = Q_p^T Q_j, theta = log(O^T R O)
    Qp = np.concatenate([np.broadcast_to(np.eye(3), (F, 1, 3, 3)), Q[:, model.parents[1:]]], axis=1)
    Rloc = np.swapaxes(Qp, -1, -2) @ Q
    M = np.swapaxes(O, -1, -2)[None] @ Rloc @ O[None]
    try:  # products of rotations: skip the orthonormalising SVD (scipy >= 1.16), 2x faster
        rot = Rotation.from_matrix(M.reshape(-1, 3, 3), assume_valid=True)
    except TypeError:
        rot = Rotation.from_matrix(M.reshape(-1, 3, 3))
    poses = rot.as_rotvec().reshape(F, NJ, 3)
    poses[:, [j for j in range(NJ) if names[j] not in src]] = 0.0  # exactly the rest pose, not round-off
    first = 0
    jump, after = reference_jump(poses, clip.fps)
    if jump > REFERENCE_TURN_DEG and jump > REFERENCE_RATIO * after:
        first = 1
        poses, P = poses[1:], P[1:]
        F -= 1
        warnings.append(f"frame 1 of the clip is a reference pose, not motion (a joint turns {jump:.0f} deg from it to frame 2, "
                        f"at most {after:.0f} deg a frame over the next second): left out")  # fmt: skip

    # root motion: the pelvis follows the hips, scaled by the leg-length ratio
    leg_s = _leg_length_source(clip, kin, src, tol)
    leg_t = float(
        np.mean(
            [
                np.linalg.norm(Jt[idx[f"thigh_{s}"]] - Jt[idx[f"calf_{s}"]])
                + np.linalg.norm(Jt[idx[f"calf_{s}"]] - Jt[idx[f"foot_{s}"]])
                for s in "lr"
            ]
        )
    )
    scale = leg_t / leg_s
    root = scale * P[:, src["pelvis"]] - Jt[idx["pelvis"]]
    feet = model.part_mask("foot_l", "foot_r")
    v0, _ = model.posed(betas, poses[0])
    root[:, 1] -= (v0[feet, 1] + root[0, 1]).min()

    driven = tuple(n for n in names if n in src)
    report = RetargetReport(
        source=clip.source,
        convention=jm.convention,
        names_known=jm.names_known,
        source_joints=clip.n_joints,
        mapping=jm.source,
        targets_driven=driven,
        targets_at_rest=tuple(n for n in names if n not in src),
        frames=F,
        fps=clip.fps,
        unit_name=frame.unit_name,
        unit_factor=frame.unit_factor,
        up=frame.up,
        front=frame.front,
        frame_basis=frame.basis,
        leg_source_m=leg_s,
        leg_target_m=leg_t,
        scale=scale,
        warnings=tuple(warnings),
        first_frame=first,
        matched_by=jm.matched_by,
    )
    return Motion(poses=poses, root_translation=root, fps=clip.fps, joint_names=names, report=report)


def reference_jump(poses: np.ndarray, fps: float) -> tuple[float, float]:
    """How far the first frame of retargeted poses (F, J, 3) is from the next: the largest turn of
    any joint from frame 0 to frame 1, and the largest turn of any joint between two consecutive
    frames over the second after frame 1, both in degrees ((0, 0) for fewer than 3 frames)."""
    n = min(len(poses), 2 + max(1, int(round(fps))))
    if n < 3:
        return 0.0, 0.0
    R = Rotation.from_rotvec(poses[:n].reshape(-1, 3))
    J = poses.shape[1]
    a, b = R[: (n - 1) * J], R[J:]
    turn = np.degrees((b * a.inv()).magnitude()).reshape(n - 1, J).max(axis=1)
    return float(turn[0]), float(turn[1:].max())


def _leg_length_source(clip: Clip, kin, src: dict[str, int], tol: float) -> float:
    """Hip-to-ankle leg length of the source rest pose (metres), mean of both legs."""
    P0 = kin.rest_positions
    out = []
    for s in "lr":
        hip, knee = src[f"thigh_{s}"], src[f"calf_{s}"]
        if f"foot_{s}" in src:
            ankle = P0[src[f"foot_{s}"]]
        else:
            end = _end_point(clip, knee, tol)
            if end is None:
                continue
            ankle = P0[end[1]] if end[0] == "joint" else kin.rest_end_positions[end[1]]
        out.append(np.linalg.norm(P0[knee] - P0[hip]) + np.linalg.norm(ankle - P0[knee]))
    if not out or min(out) <= 0:
        raise RetargetError(f"{clip.source}: the legs have no length in the rest pose")
    return float(np.mean(out))
