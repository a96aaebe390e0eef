"""Which source joint plays which humanoid part, read from the skeleton's structure and rest pose.

Names differ between tools (``LeftUpLeg``, ``LeftUpperLeg``, ``lThighBend``, ``Bip01 L Thigh``,
``DEF-thigh.L``); the shape of a humanoid does not.  :func:`match_structure` finds the parts from
the rest (zero-channel) skeleton in Layerscan axes (metres, +Y up, +Z front, the subject's left on
+X, from :func:`pipeline.mocap.bvh.detect_frame`), and uses the joints' names only as evidence where
the shape leaves a choice open:

1. Extremities.  Leaves are End Sites and childless joints.  A foot is the leaf, on each side of the
   body's midline, that lies within 0.2 H of the lowest point (H the skeleton's height) and has
   the longest path from the root (so IK helpers parked at the floor lose to the real leg); the head
   is the highest leaf near the midline; a hand is the leaf farthest out on each side above 0.3 H.
2. Pelvis and chest.  The pelvis is the lowest common ancestor of both feet and the head (extra
   roots above it, Unity's or 3ds Max's ``Bip01``, drive nothing); the chest is the common ancestor
   of both hands and must lie on the way from the pelvis to the head.  When that joint is named a
   spine joint and one just above it is named the pelvis (3ds Max Biped hangs the thighs from
   ``Bip01 Spine``), the named one is the pelvis and the other leads the spine.
3. Spine and neck.  The joints from the pelvis to the chest are the spine (1: spine_01; 2: spine_01
   and spine_03; 3: all three; more: first, middle, last); those from the chest to the head are the
   neck (1: neck_01, or head if its name says so; more: first neck_01, last head).  Joints at the
   chest's position are skipped (CMU's zero-length ``Neck``), as are named end joints (``HeadTop_End``).
4. Limbs.  A leg is the longest pair of straight consecutive bones of similar length (thigh/shin in
   0.6-1.7) from the pelvis towards the foot: thigh, knee, ankle; the ball is the next joint.  An
   arm ends at its hand: the last joint where short branches (fingers) split, else the last joint;
   upper arm and forearm are two straight bones with a ratio in 0.8-1.8 nearest 1.2, and a clavicle
   the joint before them whose bone is 0.2-0.85 of the upper arm.  Joints inside a straight bone
   (twist and roll joints) drive nothing; names that contradict a choice, or say twist, cost it.
5. Fingers, when a hand has five chains of three or more joints: the thumb's knuckle is nearest the
   wrist, the others are index, middle, ring, pinky from front to back; in a four-joint chain the
   first is a metacarpal when its bone is shorter than half the chain's longest.

What does not read as a humanoid is refused with :class:`NotHumanoid` and the reason: a single
chain, a skeleton that branches at one joint only (a hand rig), legs that do not run opposite the
upper body (a quadruped's), limbs missing or out of human proportion.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

from pipeline.mocap.bvh import Clip, ClipFrame, _leg_chains

FINGERS = ("thumb", "index", "middle", "ring", "pinky")
STRAIGHT = 0.04  # a joint lies inside a bone when within this fraction of the bone's length of its line


class NotHumanoid(ValueError):
    """The skeleton's structure does not read as a humanoid; the message says why.

    ``definite`` is True when the shape is positively something else (a single chain, a hand rig,
    a quadruped), so that no naming should make it drive a humanoid; False when the reading merely
    failed (a rest pose sitting down, limbs out of proportion), where names may still map it.
    """

    def __init__(self, message: str, definite: bool = False):
        super().__init__(message)
        self.definite = definite


@dataclasses.dataclass(frozen=True)
class StructureMatch:
    """Source joint -> body-model joint, as the structure decided.

    Attributes:
        targets: source joint index -> target joint name (mapped joints only).
        how: source joint index -> how it was decided (every joint).
        warnings: doubts (names that contradict the structure, a mirrored skeleton).
    """

    targets: dict[int, str]
    how: dict[int, str]
    warnings: tuple[str, ...] = ()


# ---- names as evidence -------------------------------------------------------------------------
_TOKEN = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+")
_SIDE_WORDS = {"left": "l", "lft": "l", "l": "l", "right": "r", "rgt": "r", "rt": "r", "r": "r"}
_PAIRS = {("up", "leg"): "thigh", ("upper", "leg"): "thigh", ("low", "leg"): "calf", ("lower", "leg"): "calf",
          ("up", "arm"): "upperarm", ("upper", "arm"): "upperarm", ("fore", "arm"): "lowerarm", ("low", "arm"): "lowerarm",
          ("lower", "arm"): "lowerarm", ("lower", "back"): "spine", ("upper", "chest"): "spine", ("toe", "base"): "toe"}  # fmt: skip
_WORDS = {
    "pelvis": "pelvis", "hips": "pelvis", "spine": "spine", "back": "spine", "abdomen": "spine", "waist": "spine", "chest": "spine",
    "torso": "spine", "neck": "neck", "head": "head", "skull": "head", "clavicle": "clavicle", "collar": "clavicle", "clav": "clavicle",
    "shldr": "upperarm", "humerus": "upperarm", "uparm": "upperarm", "upperarm": "upperarm", "arm": "upperarm",
    "forearm": "lowerarm", "elbow": "lowerarm", "lowerarm": "lowerarm", "lowarm": "lowerarm",
    "hand": "hand", "wrist": "hand", "palm": "hand", "thigh": "thigh", "upleg": "thigh", "upperleg": "thigh", "femur": "thigh",
    "calf": "calf", "shin": "calf", "knee": "calf", "leg": "calf", "lowerleg": "calf", "foot": "foot", "ankle": "foot",
    "toe": "toe", "toes": "toe", "toebase": "toe", "ball": "toe",
    "thumb": "thumb", "index": "index", "middle": "middle", "ring": "ring", "pinky": "pinky", "pinkie": "pinky", "little": "pinky",
}  # fmt: skip
_END_WORDS = {"end", "nub", "tip", "top", "site"}
_TWIST_WORDS = {"twist", "roll"}


def tokens(name: str) -> list[str]:
    """Lower-case words of a joint name, any ``prefix:`` dropped: ``Bip01 L UpperArm`` -> bip 01 l upper arm."""
    return [t.lower() for t in _TOKEN.findall(name.rsplit(":", 1)[-1].rsplit("|", 1)[-1])]


def name_side(name: str) -> str | None:
    """``"l"``, ``"r"`` or None: what the name says (Left, lHip, L_, _L, .L, Lft, ``Bip01 L Thigh``...)."""
    sides = {_SIDE_WORDS[t] for t in tokens(name) if t in _SIDE_WORDS}
    return sides.pop() if len(sides) == 1 else None


def name_parts(name: str) -> set[str]:
    """The humanoid parts a name's words suggest (``"thigh"``, ``"upperarm"``, ``"shoulder"`` gives
    clavicle and upper arm); empty when it says none."""
    ts = tokens(name)
    out: set[str] = set()
    skip = set()
    for i in range(len(ts) - 1):
        if (ts[i], ts[i + 1]) in _PAIRS:
            out.add(_PAIRS[ts[i], ts[i + 1]])
            skip |= {i, i + 1}
    for i, t in enumerate(ts):
        if i in skip:
            continue
        if t == "shoulder":
            out |= {"clavicle", "upperarm"}
        elif t == "hip":
            out.add("thigh" if name_side(name) else "pelvis")
        elif t in _WORDS:
            out.add(_WORDS[t])
    return out


def part_of(target: str | None) -> str:
    """The part a body-model joint name is (``thigh_l`` -> thigh, ``index_02_r`` -> index); ``none`` for None."""
    if target is None:
        return "none"
    base = target.rsplit("_", 1)[0] if target[-2:] in ("_l", "_r") else target
    base = re.sub(r"_0\d$", "", base)
    return {"ball": "toe", "neck": "neck", "spine": "spine"}.get(base, base)


# ---- the tree ----------------------------------------------------------------------------------
class _Tree:
    """The rest skeleton in metres and Layerscan axes, with the queries the matching needs."""

    def __init__(self, clip: Clip, frame: ClipFrame):
        self.clip = clip
        self.P = frame.to_world(clip.rest_positions)
        E = frame.to_world(clip.rest_end_positions)
        span = np.vstack([self.P, E]) if len(E) else self.P
        self.height = max(float(np.ptp(span[:, 1])), 1e-9)
        self.floor = float(span[:, 1].min())
        self.tol = 1e-6 * max(float(np.ptp(span, axis=0).max()), 1e-9)
        self.kids = clip.children
        self.depth = np.zeros(clip.n_joints, dtype=np.int64)
        self.arc = np.zeros(clip.n_joints)
        for j in range(1, clip.n_joints):
            p = clip.parents[j]
            self.depth[j] = self.depth[p] + 1
            self.arc[j] = self.arc[p] + np.linalg.norm(self.P[j] - self.P[p])
        # leaves: (joint, point, path length from the root)
        self.leaves: list[tuple[int, np.ndarray, float]] = []
        for e, j in enumerate(clip.end_parents):
            self.leaves.append((int(j), E[e], self.arc[j] + float(np.linalg.norm(E[e] - self.P[j]))))
        for j in range(clip.n_joints):
            if not self.kids[j] and j not in clip.end_parents:
                self.leaves.append((j, self.P[j], self.arc[j]))
        self.midline = float(np.mean(self.P[:, 0]))

    def coincident(self, j: int) -> bool:
        return j > 0 and np.linalg.norm(self.P[j] - self.P[self.clip.parents[j]]) <= self.tol

    def lca(self, *js: int) -> int:
        a = js[0]
        for b in js[1:]:
            while a != b:
                if self.depth[a] >= self.depth[b]:
                    a = int(self.clip.parents[a])
                else:
                    b = int(self.clip.parents[b])
        return a

    def path(self, top: int, j: int) -> list[int]:
        """Joints below ``top`` down to ``j`` inclusive (``top`` excluded); j must be below top."""
        out = []
        while j != top:
            out.append(j)
            j = int(self.clip.parents[j])
        return out[::-1]

    def reach(self, j: int) -> float:
        """Farthest distance from joint j to a point of its subtree (joints and End Sites)."""
        sub = self.clip.subtree(j)
        pts = [self.P[sub]] + [np.array([pt]) for k, pt, _ in self.leaves if k in sub]
        return float(np.linalg.norm(np.vstack(pts) - self.P[j], axis=1).max())

    def straight(self, chain: list[int], a: int, b: int) -> bool:
        """Whether the joints strictly between chain[a] and chain[b] lie on the segment between them."""
        p, q = self.P[chain[a]], self.P[chain[b]]
        d = q - p
        L = float(np.linalg.norm(d))
        if L <= self.tol:
            return False
        for k in chain[a + 1 : b]:
            v = self.P[k] - p
            t = float(v @ d) / L
            if t < -STRAIGHT * L or t > L * (1 + STRAIGHT) or np.linalg.norm(v - t * d / L) > STRAIGHT * L:
                return False
        return True


# ---- non-humanoids -----------------------------------------------------------------------------
def _refuse_non_humanoids(clip: Clip, tree: _Tree) -> None:
    """A single chain, a star (hand rig), or legs that do not run opposite the upper body (quadruped)."""
    real = [
        [k for k in tree.kids[j] if len(clip.subtree(k)) > 1 or not tree.coincident(k) or k in clip.end_parents]
        for j in range(clip.n_joints)
    ]
    branches = [j for j in range(clip.n_joints) if len(real[j]) >= 2]
    if not branches:
        raise NotHumanoid(
            f"the skeleton is a single chain of {clip.n_joints} joints (no branches), not a humanoid", definite=True
        )
    if len(branches) == 1:
        b = branches[0]
        raise NotHumanoid(
            f"the skeleton branches at one joint only ({clip.names[b]}, into {len(real[b])} chains), where a humanoid branches at its "
            "pelvis and again at its chest: a hand rig or a part of a body, not a humanoid",
            definite=True,
        )
    b, chains, upper = _leg_chains(clip)
    if b is None:
        return
    P = tree.clip.rest_positions
    # which way the body lies from b: along the chain up to its next branch (a humanoid's chest), not
    # the upper body's centroid, which its arms and fingers drag sideways and forwards in an A-pose
    j = upper[0]
    while len(clip.children[j]) == 1:
        j = clip.children[j][0]
    up = P[j] - P[b]
    if np.linalg.norm(tree.P[j] - tree.P[b]) <= tree.tol:
        up = P[upper].mean(axis=0) - P[b]

    def length(c: list[np.ndarray]) -> float:
        return float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)))

    reach = float(np.linalg.norm(P[upper] - P[b], axis=1).max())
    legs = [
        c for c in sorted(chains, key=lambda c: -length(c))[:2] if length(c) > 0.25 * reach
    ]  # not IK or prop helpers
    for c in legs:
        d = c[-1] - P[b]
        if np.linalg.norm(up) > 0 and np.linalg.norm(d) > 0:
            ang = float(np.degrees(np.arccos(np.clip(up @ d / np.linalg.norm(up) / np.linalg.norm(d), -1, 1))))
            if ang < 120.0:
                raise NotHumanoid(
                    f"the limbs below {clip.names[b]} leave it {ang:.0f} degrees from the way the rest of the body lies "
                    "(a humanoid's legs run opposite its spine, about 180): a quadruped or a lying skeleton, not a standing humanoid",
                    definite=True,
                )


# ---- the parts ---------------------------------------------------------------------------------
def _extremities(tree: _Tree) -> tuple[dict[str, int], dict[str, int], int]:
    """Feet and hands per side ("l"/"r": leaf joint) and the head's leaf joint."""
    H, y0, xc = tree.height, tree.floor, tree.midline

    def side(pt: np.ndarray) -> str:
        return "l" if pt[0] > xc else "r"  # the subject's left is +X in Layerscan axes

    feet: dict[str, tuple[float, int]] = {}
    hands: dict[str, tuple[float, int]] = {}
    head: tuple[float, int] | None = None
    for j, pt, arc in tree.leaves:
        if pt[1] < y0 + 0.2 * H:
            s = side(pt)
            if s not in feet or arc > feet[s][0]:
                feet[s] = (arc, j)
            continue
        lateral = abs(pt[0] - xc)
        if pt[1] > y0 + 0.3 * H and lateral > 0.08 * H:
            s = side(pt)
            if s not in hands or lateral > hands[s][0]:
                hands[s] = (lateral, j)
        if lateral < 0.15 * H and (head is None or pt[1] > head[0]):
            head = (float(pt[1]), j)
    for what, found in (("leg reaches the floor", feet), ("arm reaches out", hands)):
        for s in "lr":
            if s not in found:
                raise NotHumanoid(f"no {what} on the subject's {'left' if s == 'l' else 'right'}")
    if head is None:
        raise NotHumanoid("no chain ends above the body near its middle (no head)")
    return {s: feet[s][1] for s in "lr"}, {s: hands[s][1] for s in "lr"}, head[1]


class _Matcher:
    def __init__(self, clip: Clip, frame: ClipFrame, named: list[set[str] | None]):
        self.clip, self.tree, self.named = clip, _Tree(clip, frame), named
        self.targets: dict[int, str] = {}
        self.how: dict[int, str] = {}
        self.warnings: list[str] = []

    def evidence(self, j: int) -> set[str]:
        """Parts the name of joint j says: from the naming tables when they know it, else its words."""
        return self.named[j] if self.named[j] is not None else name_parts(self.clip.names[j])

    def twisty(self, j: int) -> bool:
        return bool(set(tokens(self.clip.names[j])) & _TWIST_WORDS)

    def is_end(self, j: int) -> bool:
        """A childless joint whose name says it ends a chain (End, Nub, Tip, Top) or that the tables drive nothing."""
        if self.tree.kids[j]:
            return False
        return bool(set(tokens(self.clip.names[j])) & _END_WORDS) or self.named[j] == {"none"}

    def cost(self, j: int, part: str) -> float:
        """What the name says against taking joint j as ``part``: 0 when it agrees or says nothing."""
        ev = self.evidence(j) - {"none"}
        return (0.0 if not ev or part in ev else 0.2) + (0.5 if self.twisty(j) else 0.0)

    def put(self, j: int, target: str, what: str) -> None:
        self.targets[j] = target
        self.how[j] = what

    def skip(self, joints, why: str) -> None:
        for j in joints:
            self.how.setdefault(j, why)

    def m(self, a: int, b: int) -> float:
        return float(np.linalg.norm(self.tree.P[a] - self.tree.P[b]))

    # -- column: pelvis, spine, neck, head
    def column(self, pelvis: int, chest: int, head_leaf: int) -> None:
        tree, names = self.tree, self.clip.names
        col = tree.path(pelvis, head_leaf)
        while col and self.is_end(col[-1]) and col[-1] != chest:
            self.skip([col[-1]], "structure: the end of the head's chain; drives nothing")
            col.pop()
        k = col.index(chest)
        spine, neck = col[: k + 1], col[k + 1 :]
        lead = [j for j in neck if tree.coincident(j) and self.m(j, chest) <= tree.tol]
        self.skip(
            lead, f"structure: at the chest joint ({names[chest]})'s position, a zero-length bone; drives nothing"
        )
        neck = neck[len(lead) :]
        ev = self.evidence(chest)
        if len(spine) >= 2 and "neck" in ev and "spine" not in ev:  # the arms hang from the neck (Kinect-like)
            spine, neck = spine[:-1], [chest] + neck
        m = len(spine)
        labels = {1: ["spine_01"], 2: ["spine_01", "spine_03"], 3: ["spine_01", "spine_02", "spine_03"]}.get(m)
        picks = (
            list(zip(spine, labels))
            if labels
            else [(spine[0], "spine_01"), (spine[m // 2], "spine_02"), (spine[-1], "spine_03")]
        )
        for n, (j, t) in enumerate(picks):
            self.put(
                j,
                t,
                f"spine {n + 1} of {len(picks)} between the pelvis and the arms"
                + (" (the arms hang from it)" if j == chest else ""),
            )
        self.skip(spine, "structure: a further spine joint; drives nothing")
        if not neck:
            raise NotHumanoid(
                f"nothing between the arms' joint ({names[chest]}) and the top of the head: no neck or head"
            )
        if len(neck) == 1:
            ev = self.evidence(neck[0])
            t = "head" if "head" in ev and "neck" not in ev else "neck_01"
            self.put(neck[0], t, "the one joint above the arms (neck and head as one bone)")
        else:
            self.put(neck[0], "neck_01", "the first joint above the arms")
            self.put(neck[-1], "head", "the last joint up to the top of the head")
            self.skip(neck[1:-1], "structure: between the neck and the head; drives nothing")

    # -- legs
    def leg(self, s: str, pelvis: int, foot_leaf: int) -> None:
        tree, names = self.tree, self.clip.names
        side = "left" if s == "l" else "right"
        chain = [
            j for j in tree.path(pelvis, foot_leaf) if j not in self.targets
        ]  # a spine joint the legs hang from is no leg joint
        best = None
        cands = []
        for t in range(len(chain)):
            for k in range(t + 1, len(chain)):
                for a in range(k + 1, len(chain)):
                    L1, L2 = self.m(chain[t], chain[k]), self.m(chain[k], chain[a])
                    if min(L1, L2) < 0.02 * tree.height or not 0.6 <= L1 / L2 <= 1.7:
                        continue
                    if not (tree.straight(chain, t, k) and tree.straight(chain, k, a)):
                        continue
                    if tree.P[chain[t], 1] - tree.P[chain[a], 1] < 0.6 * (L1 + L2):
                        continue
                    cands.append((L1 + L2, t, k, a, L1, L2))
        if not cands:
            raise NotHumanoid(
                f"the {side} leg ({', '.join(names[j] for j in chain)}) has no thigh and shin (two straight bones of similar length going down)"
            )
        top = max(c[0] for c in cands)

        def score(c):
            _, t, k, a, L1, L2 = c
            return (
                abs(np.log(L1 / L2))
                + self.cost(chain[t], "thigh")
                + self.cost(chain[k], "calf")
                + self.cost(chain[a], "foot")
            )

        best = min((c for c in cands if c[0] >= 0.97 * top), key=score)
        _, t, k, a, L1, L2 = best
        self.skip(chain[:t], f"structure: between the pelvis and the {side} thigh; drives nothing")
        self.put(chain[t], f"thigh_{s}", f"{side} thigh: hip to knee {L1:.3f} m")
        self.skip(
            chain[t + 1 : k], f"structure: inside the {side} thigh bone (a twist or helper joint); drives nothing"
        )
        self.put(chain[k], f"calf_{s}", f"{side} calf: knee to ankle {L2:.3f} m")
        self.skip(chain[k + 1 : a], f"structure: inside the {side} shin bone (a twist or helper joint); drives nothing")
        self.put(chain[a], f"foot_{s}", f"{side} foot: where the leg turns forward")
        rest = [j for j in chain[a + 1 :] if self.m(j, chain[a]) > tree.tol]
        if rest and not self.is_end(rest[0]):
            self.put(rest[0], f"ball_{s}", f"{side} toes: the joint after the ankle")
        self.skip(chain[a + 1 :], f"structure: beyond the {side} toes' joint; drives nothing")

    # -- arms
    def inside(self, c: int, j: int, d: int) -> bool:
        """Whether joint c lies inside the bone from j to d (a twist joint beside the joint it helps)."""
        P = self.tree.P
        v, w = P[c] - P[j], P[d] - P[j]
        L2 = float(w @ w)
        if L2 <= self.tree.tol**2:
            return False
        t = float(v @ w) / L2
        return 0.05 < t < 0.95 and float(np.linalg.norm(v - t * w)) < STRAIGHT * np.sqrt(L2)

    def hand_of(self, chain: list[int]) -> int:
        """The wrist: the last joint of the chain where two or more short branches (fingers) split
        (shorter than the straight bone that leads to it; a twist joint inside a bone is no branch),
        else the last joint that does not end the chain by name."""
        tree = self.tree
        for i in range(len(chain) - 1, 0, -1):
            j = chain[i]
            kids = [c for c in tree.kids[j] if not any(self.inside(c, j, d) for d in tree.kids[j] if d != c)]
            if len(kids) >= 2:
                b = i - 1
                while b > 0 and tree.straight(chain, b - 1, i):
                    b -= 1
                incoming = self.m(chain[b], j)
                if max(tree.reach(c) + self.m(c, j) for c in kids) < incoming:
                    return j
        for j in reversed(chain):
            if not self.is_end(j):
                return j
        return chain[-1]

    def arm(self, s: str, chest: int, hand_leaf: int) -> int:
        tree, names = self.tree, self.clip.names
        side = "left" if s == "l" else "right"
        chain = tree.path(chest, hand_leaf)
        hand = self.hand_of(chain)
        h = chain.index(hand)
        cands = []
        for u in range(h):
            for e in range(u + 1, h):
                up, fore = self.m(chain[u], chain[e]), self.m(chain[e], hand)
                if min(up, fore) < 0.02 * tree.height or not 0.8 <= up / fore <= 1.8:
                    continue
                if not (tree.straight(chain, u, e) and tree.straight(chain, e, h)):
                    continue
                clav = None
                for c in range(u):
                    r = self.m(chain[c], chain[u]) / up
                    if 0.2 <= r <= 0.85:
                        clav = c
                        break
                sc = (
                    abs(np.log(up / fore / 1.2))
                    + self.cost(chain[u], "upperarm")
                    + self.cost(chain[e], "lowerarm")
                    + self.cost(hand, "hand")
                )
                sc += self.cost(chain[clav], "clavicle") - 0.1 if clav is not None else 0.0
                cands.append((sc, u, e, clav, up, fore))
        if not cands:
            raise NotHumanoid(
                f"the {side} arm ({', '.join(names[j] for j in chain[: h + 1])}) has no upper arm and forearm (two straight bones, the first 0.8-1.8 times the second)"
            )
        _, u, e, c, up, fore = min(cands, key=lambda t: t[0])
        if c is not None:
            self.skip(chain[:c], f"structure: between the chest and the {side} clavicle; drives nothing")
            self.put(
                chain[c],
                f"clavicle_{s}",
                f"{side} clavicle: {self.m(chain[c], chain[u]) / up:.2f} of the upper arm, before it",
            )
        self.skip(chain[:u], f"structure: between the chest and the {side} upper arm; drives nothing")
        self.put(chain[u], f"upperarm_{s}", f"{side} upper arm: shoulder to elbow {up:.3f} m")
        self.skip(
            chain[u + 1 : e], f"structure: inside the {side} upper arm bone (a twist or helper joint); drives nothing"
        )
        self.put(chain[e], f"lowerarm_{s}", f"{side} forearm: elbow to wrist {fore:.3f} m")
        self.skip(
            chain[e + 1 : h], f"structure: inside the {side} forearm bone (a twist or helper joint); drives nothing"
        )
        self.put(
            hand,
            f"hand_{s}",
            f"{side} hand: " + ("where the fingers split" if hand != chain[-1] else "the end of the arm"),
        )
        return hand

    def fingers(self, s: str, hand: int) -> None:
        tree = self.tree
        side = "left" if s == "l" else "right"
        chains = []
        for c in tree.kids[hand]:
            ch = [c]
            while tree.kids[ch[-1]]:
                ch.append(max(tree.kids[ch[-1]], key=lambda k: len(self.clip.subtree(k))))
            chains.append(ch)
        long = [ch for ch in chains if len(ch) >= 3 and not any(tree.coincident(j) for j in ch)]
        if len(long) != 5:
            for ch in chains:
                self.skip(
                    self.clip.subtree(ch[0]),
                    f"structure: a {side} hand joint; the hand has {len(long)} fingers of three joints, not five to tell apart; drives nothing",
                )
            return
        for ch in chains:
            if ch not in long:
                self.skip(
                    self.clip.subtree(ch[0]), f"structure: a {side} hand joint off the five fingers; drives nothing"
                )
        picked = []
        for ch in long:
            bones = [self.m(j, int(self.clip.parents[j])) for j in ch]
            first = 1 if len(ch) >= 4 and bones[0] < 0.5 * max(bones) else 0
            picked.append(ch[first : first + 3])
        thumb = min(range(5), key=lambda i: self.m(picked[i][0], hand))
        others = sorted((i for i in range(5) if i != thumb), key=lambda i: -tree.P[picked[i][0], 2])
        for f, i in zip(FINGERS, [thumb] + others):
            for n, j in enumerate(picked[i]):
                why = "nearest the wrist" if f == "thumb" else f"{FINGERS.index(f)} from the front"
                self.how.pop(j, None)
                self.put(j, f"{f}_0{n + 1}_{s}", f"{side} {f} {n + 1} ({why})")
        for ch in long:
            for j in ch:
                if j not in self.targets:
                    self.how[j] = f"structure: a {side} metacarpal or fingertip joint; drives nothing"

    def named_pelvis(self, pelvis: int) -> tuple[int, str]:
        """The pelvis, and how it was found: where the legs and the spine meet, unless that joint's
        name says spine and a joint just above it (within 0.15 of the height) says pelvis, as in
        3ds Max Biped, whose thighs hang from ``Bip01 Spine`` under ``Bip01 Pelvis``: then the
        named one, and the legs' joint leads the spine."""
        tree = self.tree
        if "spine" in self.evidence(pelvis) and "pelvis" not in self.evidence(pelvis):
            j = int(self.clip.parents[pelvis])
            while j >= 0 and self.m(j, pelvis) <= 0.15 * tree.height:
                if "pelvis" in self.evidence(j):
                    return (
                        j,
                        f"just below {self.clip.names[pelvis]}, where the legs and the spine meet; named the pelvis",
                    )
                j = int(self.clip.parents[j])
        return pelvis, "where the legs and the spine meet"

    def run(self) -> StructureMatch:
        clip, tree, names = self.clip, self.tree, self.clip.names
        _refuse_non_humanoids(clip, tree)
        feet, hands, head = _extremities(tree)
        pelvis = tree.lca(feet["l"], feet["r"], head)
        chest = tree.lca(hands["l"], hands["r"])
        col = tree.path(pelvis, head)
        if chest not in col:
            raise NotHumanoid(
                f"the arms do not branch from the spine above the pelvis ({names[pelvis]}): their common joint is {names[chest]}"
            )
        for s in "lr":
            if tree.lca(feet[s], head) != pelvis and tree.lca(feet[s], chest) != pelvis:
                raise NotHumanoid(
                    f"the {'left' if s == 'l' else 'right'} leg does not hang from the pelvis ({names[pelvis]})"
                )
        leg = tree.P[pelvis, 1] - tree.floor
        if not 0.3 * tree.height <= leg <= 0.75 * tree.height:
            raise NotHumanoid(
                f"the pelvis ({names[pelvis]}) is {leg / tree.height:.2f} of the skeleton's height above its lowest point (a standing humanoid's: 0.45-0.6)"
            )
        pelvis, how = self.named_pelvis(pelvis)
        self.put(pelvis, "pelvis", how)
        self.skip(
            tree.path(0, pelvis)[:-1] + ([0] if pelvis != 0 else []),
            "structure: above the pelvis (an extra root); drives nothing, its motion reaches the pelvis",
        )
        self.column(pelvis, chest, head)
        for s in "lr":
            self.leg(s, pelvis, feet[s])
        for s in "lr":
            self.fingers(s, self.arm(s, chest, hands[s]))
        self.skip(
            range(clip.n_joints), "structure: off the humanoid's chains (helper, twist or prop joint); drives nothing"
        )
        for j, t in self.targets.items():
            self.weigh_name(j, t)
        return StructureMatch(targets=dict(self.targets), how=dict(self.how), warnings=tuple(self.warnings))

    def weigh_name(self, j: int, t: str) -> None:
        """Say beside a mapped joint whether its name agrees with the structure, says nothing, or differs."""
        name = self.clip.names[j]
        ev = self.evidence(j) - {"none"}
        ns = name_side(name)
        if t[-2:] in ("_l", "_r") and ns is not None and ns != t[-1]:
            self.warnings.append(
                f"{name} is named for the other side than where it lies in the rest pose; it drives {t} (the rest pose decides)"
            )
            self.how[j] = f"structure (the name says the other side): {self.how[j]}"
        elif ev and part_of(t) not in ev:
            self.how[j] = f"structure (the name says {'/'.join(sorted(ev))}): {self.how[j]}"
        elif ev:
            self.how[j] = f"structure and name: {self.how[j]}"
        else:
            self.how[j] = f"structure: {self.how[j]}"


def match_structure(clip: Clip, frame: ClipFrame, named: list[set[str] | None] | None = None) -> StructureMatch:
    """Map a clip's joints onto the body model's by the skeleton's structure (see the module docstring).

    Args:
        clip: the parsed clip.
        frame: its units and axes (:func:`pipeline.mocap.bvh.detect_frame`).
        named: per source joint, the parts the naming tables say (``{"none"}`` for a known name that
            drives nothing), or None where no table knows the name (its words are read instead).
    Returns:
        the :class:`StructureMatch`.
    Raises:
        NotHumanoid: the structure does not read as a humanoid (the message says why).
    """
    named = [None] * clip.n_joints if named is None else list(named)
    return _Matcher(clip, frame, named).run()
