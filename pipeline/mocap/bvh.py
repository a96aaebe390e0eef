"""BVH motion capture files: a parser that copes with what real tools write, and forward kinematics.

A BVH file is a joint hierarchy (``HIERARCHY``: ``ROOT``/``JOINT`` blocks with an ``OFFSET`` from the
parent, a ``CHANNELS`` list, child joints and ``End Site`` leaves) followed by ``MOTION``: a frame
count, a frame time in seconds and one row of channel values per frame, in the order the channels
appear in the hierarchy.

Conventions, where the data crosses the format boundary:

- Rotation channels are degrees.  A joint's local rotation is the product of its rotation channels
  in the order listed (intrinsic order, column vectors): ``Zrotation Yrotation Xrotation`` gives
  ``R = Rz(a1) Ry(a2) Rx(a3)``; each joint may have its own order, and any subset of the three axes.
- A joint's local translation is its ``OFFSET``; position channels, where present, replace the
  matching component (the root's ``Xposition Yposition Zposition`` are its absolute position; joints
  written with six channels carry their offset in them).  This is how MotionBuilder, Blender and
  Mixamo read the format: Mixamo's Hips offset is (0, 102.6, -0.5) cm and its position channels
  start at y = 99.3 cm, which only makes sense as a replacement.
- World transforms compose down the chain: ``R_w(j) = R_w(p) R_l(j)``,
  ``x_w(j) = x_w(p) + R_w(p) t_l(j)``.
- The rest pose is the zero-channel pose: every rotation the identity, every translation the offset.
  For CMU and Mixamo files it is a T-pose.
- Everything in a :class:`Clip` is in file units and file axes.  :func:`detect_frame` finds the unit
  (metres, centimetres, millimetres, inches, or unit-less with an assumed leg length) from the length
  of the legs and the up and front axes from the rest skeleton; :func:`forward_kinematics` returns
  positions in metres, +Y up, +Z front (the subject faces +Z, the body's left on +X), as everywhere in
  Layerscan.

Errors are :class:`BVHError` (a ``ValueError``) naming the line; problems that can be recovered
(frame count in the header not matching the rows present, trailing junk, duplicate joint names) are
returned in ``Clip.warnings`` and never printed.
"""

from __future__ import annotations

import dataclasses
import io
import re
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

_CHANNELS = {n.lower(): n for n in ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")}

# Human hip-to-ankle leg (thigh + shin) used to recognise units and to scale unit-less files.
REFERENCE_LEG_M = 0.82
# (name, metres per file unit, accepted hip-to-ankle leg lengths in file units)
_UNIT_BANDS = (
    ("metres", 1.0, (0.4, 1.3)),
    ("centimetres", 0.01, (40.0, 130.0)),
    ("millimetres", 0.001, (400.0, 1300.0)),
    ("inches", 0.0254, (24.0, 40.0)),
)
_AXES = {"+X": (1, 0, 0), "-X": (-1, 0, 0), "+Y": (0, 1, 0), "-Y": (0, -1, 0), "+Z": (0, 0, 1), "-Z": (0, 0, -1)}


class BVHError(ValueError):
    """A BVH file that cannot be read; the message names the file and line."""

    def __init__(self, message: str, line: int | None = None, source: str | None = None):
        where = (f"{source}: " if source else "") + (f"line {line}: " if line else "")
        super().__init__(where + message)
        self.line = line
        self.source = source


@dataclasses.dataclass(frozen=True, eq=False)
class Clip:
    """A parsed BVH clip, in file units and file axes.

    Attributes:
        names: J joint names, in file order (parents before children, depth first).
        parents: (J,) int64 parent index, -1 for the root.
        offsets: (J, 3) float64 offset of each joint from its parent, file units.
        channels: per joint, its channel names in file order (``"Zrotation"``, ``"Xposition"``, ...).
        frame_time: seconds per frame.
        frames: (F, C) float64 channel values per frame (C = total channels), degrees and file units.
        end_parents: (E,) int64 joint each ``End Site`` hangs from.
        end_offsets: (E, 3) float64 End Site offsets, file units.
        warnings: recoverable problems met while reading.
        source: where it came from (a path, or ``"<string>"``).
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    frame_time: float
    frames: np.ndarray
    end_parents: np.ndarray
    end_offsets: np.ndarray
    warnings: tuple[str, ...] = ()
    source: str = "<string>"

    def __post_init__(self) -> None:
        J = len(self.names)
        object.__setattr__(self, "parents", np.asarray(self.parents, dtype=np.int64).reshape(J))
        object.__setattr__(self, "offsets", np.asarray(self.offsets, dtype=np.float64).reshape(J, 3))
        object.__setattr__(self, "frames", np.asarray(self.frames, dtype=np.float64))
        object.__setattr__(self, "end_parents", np.asarray(self.end_parents, dtype=np.int64).reshape(-1))
        object.__setattr__(self, "end_offsets", np.asarray(self.end_offsets, dtype=np.float64).reshape(-1, 3))
        object.__setattr__(self, "channels", tuple(tuple(c) for c in self.channels))
        object.__setattr__(self, "warnings", tuple(self.warnings))
        if J == 0:
            raise ValueError("a clip needs at least one joint")
        if self.parents[0] != -1 or any(not (0 <= self.parents[j] < j) for j in range(1, J)):
            raise ValueError("parents must list -1 for joint 0 and an earlier joint for every other joint")
        if len(self.channels) != J:
            raise ValueError(f"{len(self.channels)} channel lists for {J} joints")
        for name, chans in zip(self.names, self.channels):
            for c in chans:
                if c not in _CHANNELS.values():
                    raise ValueError(f"joint {name!r}: unknown channel {c!r}")
        C = sum(len(c) for c in self.channels)
        if self.frames.ndim != 2 or self.frames.shape[1] != C:
            raise ValueError(f"frames must be (F, {C}), got {self.frames.shape}")
        if len(self.end_parents) != len(self.end_offsets):
            raise ValueError("end_parents and end_offsets differ in length")
        if not (np.isfinite(self.frame_time) and self.frame_time > 0):
            raise ValueError(f"frame_time must be > 0 seconds, got {self.frame_time}")

    # ---- sizes ---------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def n_frames(self) -> int:
        return self.frames.shape[0]

    @property
    def n_channels(self) -> int:
        return self.frames.shape[1]

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @cached_property
    def channel_start(self) -> np.ndarray:
        """(J,) int: column of each joint's first channel in ``frames``."""
        return np.concatenate([[0], np.cumsum([len(c) for c in self.channels])[:-1]]).astype(np.int64)

    @cached_property
    def children(self) -> tuple[tuple[int, ...], ...]:
        kids: list[list[int]] = [[] for _ in self.names]
        for j in range(1, self.n_joints):
            kids[self.parents[j]].append(j)
        return tuple(tuple(k) for k in kids)

    def subtree(self, j: int) -> list[int]:
        """Joint j and every joint below it."""
        out, stack = [], [j]
        while stack:
            k = stack.pop()
            out.append(k)
            stack.extend(self.children[k])
        return out

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint {name!r} in {self.source}") from None

    def channel_column(self, joint: int, channel: str) -> int | None:
        """Column of one channel of a joint in ``frames`` (None if the joint lacks it)."""
        chans = self.channels[joint]
        return int(self.channel_start[joint] + chans.index(channel)) if channel in chans else None

    def describe_channel(self, column: int) -> str:
        """``"Hips Zrotation"`` for a column of ``frames``."""
        j = int(np.searchsorted(self.channel_start, column, side="right") - 1)
        while len(self.channels[j]) == 0 or column - self.channel_start[j] >= len(self.channels[j]):
            j -= 1
        return f"{self.names[j]} {self.channels[j][column - self.channel_start[j]]}"

    @cached_property
    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions in the zero-channel pose (root at its offset), file units and axes."""
        P = np.zeros((self.n_joints, 3))
        P[0] = self.offsets[0]
        for j in range(1, self.n_joints):
            P[j] = P[self.parents[j]] + self.offsets[j]
        return P

    @cached_property
    def rest_end_positions(self) -> np.ndarray:
        """(E, 3) End Site positions in the zero-channel pose, file units and axes."""
        return self.rest_positions[self.end_parents] + self.end_offsets


# ---- parsing ---------------------------------------------------------------------------------
def read_bvh(path: str | Path) -> Clip:
    """Read a BVH file.  Raises :class:`BVHError` (file and line named) when it cannot be read."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise BVHError(f"cannot read: {e.strerror or e}", source=str(path)) from None
    if b"\x00" in raw[:4096].rstrip(b"\x00"):
        raise BVHError("not a text file (binary data)", source=str(path))
    return parse_bvh(raw.decode("utf-8", errors="replace"), source=str(path))


class _Tokens:
    """Hierarchy tokens with their line numbers; braces always stand alone."""

    def __init__(self, lines: list[str], first_line: int, source: str):
        self.items: list[tuple[str, int]] = []
        for k, line in enumerate(lines):
            for tok in line.replace("{", " { ").replace("}", " } ").split():
                self.items.append((tok, first_line + k))
        self.pos = 0
        self.source = source
        self.last_line = first_line + max(len(lines) - 1, 0)

    def peek(self) -> tuple[str, int] | None:
        return self.items[self.pos] if self.pos < len(self.items) else None

    def next(self, what: str, context: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise BVHError(f"file truncated: expected {what} {context}", self.last_line, self.source)
        self.pos += 1
        return self.items[self.pos - 1]

    def rest_of_line(self, line: int) -> str:
        words = []
        while self.pos < len(self.items) and self.items[self.pos][1] == line and self.items[self.pos][0] not in "{}":
            words.append(self.items[self.pos][0])
            self.pos += 1
        return " ".join(words)


def _number(tok: str, line: int, what: str, source: str) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise BVHError(f"{what}: {tok!r} is not a number", line, source) from None
    if not np.isfinite(v):
        raise BVHError(f"{what}: {tok!r} is not finite", line, source)
    return v


# Input bounds: deeper nesting would exhaust the parser's (and the skeleton walks') recursion; a
# frame time outside these makes the frame rate or the duration overflow to infinity.
MAX_DEPTH = 256
MIN_FRAME_TIME = 1e-5  # 100,000 frames a second
MAX_FRAME_TIME = 3600.0  # one frame an hour

_FRAMES_RE = re.compile(r"^\s*frames\s*:?\s*(\S*)\s*$", re.I)
_FRAME_TIME_RE = re.compile(r"^\s*frame\s*time\s*:?\s*(\S*)\s*$", re.I)


def parse_bvh(text: str, source: str = "<string>") -> Clip:
    """Parse BVH text into a :class:`Clip` (file units and axes).

    Fails with :class:`BVHError` naming the line for: a file that is not BVH, a truncated hierarchy
    or data section, unknown channel names, a CHANNELS count that does not match its names, frame
    rows whose value count does not match the channels the hierarchy declares, non-numeric, NaN or
    infinite values, a missing or non-positive frame time, no frames at all.  Recoverable problems go
    to ``Clip.warnings``: a ``Frames:`` count that differs from the rows present (the rows win),
    frame rows wrapped over several lines (when the values add up to the declared frames), trailing
    non-numeric lines after the last frame, duplicate joint names (renamed ``name#2``).
    """
    text = text.lstrip("\ufeff")
    lines = text.splitlines()
    warnings: list[str] = []
    if not lines or not any(s.strip() for s in lines):
        raise BVHError("empty file", source=source)

    motion_at = next((i for i, s in enumerate(lines) if s.strip().upper().startswith("MOTION")), None)
    hier = _Tokens(lines[: motion_at if motion_at is not None else len(lines)], 1, source)
    first = hier.peek()
    if first is None or first[0].upper() != "HIERARCHY":
        tok, line = first if first else ("end of file", len(lines))
        raise BVHError(f"not a BVH file: expected HIERARCHY, found {tok[:40]!r}", line, source)
    hier.next("HIERARCHY", "")

    names: list[str] = []
    parents: list[int] = []
    offsets: list[tuple[float, float, float]] = []
    channels: list[tuple[str, ...]] = []
    end_parents: list[int] = []
    end_offsets: list[tuple[float, float, float]] = []
    seen: dict[str, int] = {}

    def read_offset(context: str) -> tuple[float, float, float]:
        vals = []
        for _ in range(3):
            tok, line = hier.next("three OFFSET values", context)
            vals.append(_number(tok, line, f"OFFSET {context}", source))
        return (vals[0], vals[1], vals[2])

    def parse_joint(parent: int, keyword_line: int, depth: int = 1) -> None:
        if depth > MAX_DEPTH:
            raise BVHError(
                f"joints nested more than {MAX_DEPTH} deep (a skeleton's chains are a few dozen at most)",
                keyword_line,
                source,
            )
        name = hier.rest_of_line(keyword_line)
        if not name:
            raise BVHError("joint without a name", keyword_line, source)
        if name in seen:
            seen[name] += 1
            new = f"{name}#{seen[name]}"
            warnings.append(f"line {keyword_line}: duplicate joint name {name!r} renamed {new!r}")
            name = new
        else:
            seen[name] = 1
        context = f"in joint {name!r}"
        tok, line = hier.next("'{'", context)
        if tok != "{":
            raise BVHError(f"expected '{{' after joint {name!r}, found {tok!r}", line, source)
        j = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append((np.nan, np.nan, np.nan))
        channels.append(())
        has_offset = False
        while True:
            tok, line = hier.next("'}'", f"to close joint {name!r}")
            key = tok.upper()
            if key == "OFFSET":
                offsets[j] = read_offset(context)
                has_offset = True
            elif key == "CHANNELS":
                ntok, nline = hier.next("a channel count", context)
                try:
                    n = int(ntok)
                except ValueError:
                    raise BVHError(f"CHANNELS {context}: {ntok!r} is not a channel count", nline, source) from None
                if n < 0 or n > 6:
                    raise BVHError(f"CHANNELS {context}: {n} channels (a joint has 0 to 6)", nline, source)
                chans = []
                for _ in range(n):
                    nxt = hier.peek()
                    if nxt is None or nxt[0].lower() not in _CHANNELS:
                        if nxt is not None and nxt[0].upper() in (
                            "JOINT",
                            "END",
                            "}",
                            "{",
                            "OFFSET",
                            "CHANNELS",
                            "ROOT",
                        ):
                            raise BVHError(
                                f"CHANNELS {context} says {n} but lists {len(chans)} channel names", nline, source
                            )
                        if nxt is None:
                            raise BVHError(
                                f"file truncated: CHANNELS {context} says {n} but lists {len(chans)}", nline, source
                            )
                        known = ", ".join(_CHANNELS.values())
                        raise BVHError(f"unknown channel {nxt[0]!r} {context} (known: {known})", nxt[1], source)
                    chans.append(_CHANNELS[hier.next("", "")[0].lower()])
                if len(set(chans)) != len(chans):
                    raise BVHError(f"CHANNELS {context} lists a channel twice: {' '.join(chans)}", nline, source)
                channels[j] = tuple(chans)
            elif key == "JOINT":
                if not has_offset:
                    raise BVHError(f"joint {name!r} has no OFFSET before its children", line, source)
                parse_joint(j, line, depth + 1)
            elif key == "END":
                site, sline = hier.next("'Site'", context)
                if site.upper() != "SITE":
                    raise BVHError(f"expected 'End Site' {context}, found 'End {site}'", sline, source)
                b, bline = hier.next("'{'", f"after End Site {context}")
                if b != "{":
                    raise BVHError(f"expected '{{' after End Site {context}, found {b!r}", bline, source)
                k, kline = hier.next("OFFSET", f"in the End Site {context}")
                if k.upper() != "OFFSET":
                    raise BVHError(f"expected OFFSET in the End Site {context}, found {k!r}", kline, source)
                end_offsets.append(read_offset(f"in the End Site {context}"))
                end_parents.append(j)
                c, cline = hier.next("'}'", f"to close the End Site {context}")
                if c != "}":
                    raise BVHError(f"expected '}}' to close the End Site {context}, found {c!r}", cline, source)
            elif key == "}":
                break
            elif key == "ROOT":
                raise BVHError(f"ROOT inside joint {name!r} (missing '}}' before it?)", line, source)
            else:
                raise BVHError(
                    f"unexpected {tok[:40]!r} {context} (expected OFFSET, CHANNELS, JOINT, End Site or '}}')",
                    line,
                    source,
                )
        if not has_offset:
            raise BVHError(f"joint {name!r} has no OFFSET", keyword_line, source)

    tok, line = hier.next("ROOT", "after HIERARCHY")
    if tok.upper() != "ROOT":
        raise BVHError(f"expected ROOT, found {tok[:40]!r}", line, source)
    parse_joint(-1, line)
    extra = hier.peek()
    if extra is not None:
        if extra[0].upper() == "ROOT":
            raise BVHError("a second ROOT: only one skeleton per file is supported", extra[1], source)
        raise BVHError(f"unexpected {extra[0][:40]!r} after the skeleton (expected MOTION)", extra[1], source)
    if motion_at is None:
        raise BVHError(
            f"file truncated: no MOTION section after the hierarchy (file ends at line {len(lines)})", source=source
        )

    # ---- MOTION header ----
    k = motion_at + 1
    declared: int | None = None
    frame_time: float | None = None
    while k < len(lines):
        s = lines[k]
        if not s.strip():
            k += 1
            continue
        m = _FRAMES_RE.match(s)
        if m and not _FRAME_TIME_RE.match(s):
            try:
                declared = int(m.group(1))
            except ValueError:
                warnings.append(f"line {k + 1}: 'Frames:' value {m.group(1)!r} is not a count; using the rows present")
            k += 1
            continue
        m = _FRAME_TIME_RE.match(s)
        if m:
            frame_time = _number(m.group(1), k + 1, "Frame Time", source)
            if not MIN_FRAME_TIME <= frame_time <= MAX_FRAME_TIME:
                raise BVHError(
                    f"Frame Time must be between {MIN_FRAME_TIME:g} and {MAX_FRAME_TIME:g} seconds, got {frame_time:g}",
                    k + 1,
                    source,
                )
            k += 1
            continue
        break
    if frame_time is None:
        raise BVHError(
            "no 'Frame Time:' line after MOTION" + (" (file truncated)" if k >= len(lines) else ""),
            k + 1 if k < len(lines) else len(lines),
            source,
        )
    if declared is None:
        warnings.append("no 'Frames:' line after MOTION; using the rows present")

    # ---- frame rows ----
    C = sum(len(c) for c in channels)
    rows = [(i + 1, s) for i, s in enumerate(lines[k:], start=k) if s.strip()]

    def numeric(s: str) -> bool:
        try:
            float(s.split(None, 1)[0])
            return True
        except ValueError:
            return False

    last_numeric = max((n for n, (_, s) in enumerate(rows) if numeric(s)), default=-1)
    junk = rows[last_numeric + 1 :]
    rows = rows[: last_numeric + 1]
    if junk:
        warnings.append(
            f"ignored {len(junk)} trailing non-numeric line(s) from line {junk[0][0]} ({junk[0][1].strip()[:30]!r})"
        )
    if not rows:
        raise BVHError(
            "no frames of motion data after the MOTION header (file truncated?)",
            k + 1 if k < len(lines) else len(lines),
            source,
        )
    split = [s.split() for _, s in rows]
    counts = np.array([len(t) for t in split])
    names_t = tuple(names)
    if C == 0:
        raise BVHError("the hierarchy declares no channels at all", source=source)
    token_line = np.repeat([ln for ln, _ in rows], counts)  # file line of every value
    n_frames = len(rows)
    bad = np.flatnonzero(counts != C)
    if len(bad):
        total = int(counts.sum())
        if declared and total == declared * C and declared < len(rows):
            n_frames = declared
            warnings.append(
                f"frame rows are wrapped: {len(rows)} lines hold the {declared} frames of {C} values the header declares"
            )
        elif np.all(counts == counts[0]):
            raise BVHError(
                f"every frame has {counts[0]} values but the hierarchy declares {C} channels over {len(names)} joints "
                f"(wrong channel count in the header or the data)",
                rows[0][0],
                source,
            )
        else:
            b = int(bad[0])
            if b == len(rows) - 1 and counts[b] < C:
                raise BVHError(
                    f"file truncated: the last frame ({b + 1}) has {counts[b]} of {C} values", rows[b][0], source
                )
            raise BVHError(
                f"frame {b + 1} has {counts[b]} values; the hierarchy declares {C} channels", rows[b][0], source
            )
    flat = [t for ts in split for t in ts]
    try:
        frames = np.array(flat, dtype=np.float64).reshape(n_frames, C)
    except ValueError:
        for i, t in enumerate(flat):
            try:
                float(t)
            except ValueError:
                where = _channel_name(channels, names_t, i % C)
                raise BVHError(
                    f"frame {i // C + 1}: {t[:30]!r} is not a number (channel {where})", int(token_line[i]), source
                ) from None
        raise
    finite = np.isfinite(frames)
    if not finite.all():
        r, c = np.argwhere(~finite)[0]
        n_bad = int((~finite).sum())
        raise BVHError(
            f"frame {r + 1}: channel {_channel_name(channels, names_t, int(c))} is {float(frames[r, c])!r}"
            + (f" ({n_bad} non-finite values in all)" if n_bad > 1 else ""),
            int(token_line[r * C + c]),
            source,
        )
    if declared is not None and declared != n_frames:
        warnings.append(f"'Frames:' says {declared} but {n_frames} frame rows are present; using {n_frames}")
    for j, (n, c) in enumerate(zip(names, channels)):
        if j == 0 and not any(ch.endswith("position") for ch in c):
            warnings.append(f"root {n!r} has no position channels: the clip has no root motion")
    return Clip(
        names=names_t,
        parents=np.array(parents),
        offsets=np.array(offsets),
        channels=tuple(channels),
        frame_time=float(frame_time),
        frames=frames,
        end_parents=np.array(end_parents, dtype=np.int64),
        end_offsets=np.array(end_offsets).reshape(-1, 3),
        warnings=tuple(warnings),
        source=source,
    )


def _channel_name(channels: list[tuple[str, ...]], names: tuple[str, ...], column: int) -> str:
    start = 0
    for n, c in zip(names, channels):
        if column < start + len(c):
            return f"{n!r} {c[column - start]}"
        start += len(c)
    return f"#{column}"


def format_bvh(clip: Clip, precision: int = 9) -> str:
    """Write a clip back to BVH text (tabs, one frame per line, ``precision`` significant digits).

    The joints must be in depth-first order (as :func:`parse_bvh` returns them), so that the
    channel columns of ``clip.frames`` are in the order the hierarchy lists them.
    """
    order: list[int] = []
    stack = [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(clip.children[j]))
    if order != list(range(clip.n_joints)):
        raise ValueError(
            "format_bvh needs the joints in depth-first order (children listed right after their parent's subtree starts)"
        )
    ends: dict[int, list[np.ndarray]] = {}
    for p, o in zip(clip.end_parents, clip.end_offsets):
        ends.setdefault(int(p), []).append(o)
    out = io.StringIO()
    g = f"{{:.{precision}g}}"

    def off(v: np.ndarray) -> str:
        return " ".join(g.format(float(x)) for x in v)

    out.write("HIERARCHY\n")

    def write(j: int, depth: int) -> None:
        pad = "\t" * depth
        out.write(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {clip.names[j]}\n{pad}{{\n")
        out.write(f"{pad}\tOFFSET {off(clip.offsets[j])}\n")
        out.write(f"{pad}\tCHANNELS {len(clip.channels[j])}{''.join(' ' + c for c in clip.channels[j])}\n")
        for c in clip.children[j]:
            write(c, depth + 1)
        for o in ends.get(j, []):
            out.write(f"{pad}\tEnd Site\n{pad}\t{{\n{pad}\t\tOFFSET {off(o)}\n{pad}\t}}\n")
        out.write(f"{pad}}}\n")

    write(0, 0)
    out.write(f"MOTION\nFrames: {clip.n_frames}\nFrame Time: {g.format(clip.frame_time)}\n")
    np.savetxt(out, clip.frames, fmt=f"%.{precision}g", delimiter=" ")
    return out.getvalue()


# ---- units and axes ----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ClipFrame:
    """How a clip's file units and axes map to Layerscan's (metres, +Y up, +Z front, left on +X).

    Attributes:
        unit_factor: metres per file unit.
        unit_name: ``metres``, ``centimetres``, ``millimetres``, ``inches`` or ``unit-less``.
        up: the file axis that points up, e.g. ``"+Y"`` or ``"+Z"``.
        front: the file axis the subject faces in the rest pose, e.g. ``"+Z"`` or ``"-Y"``.
        matrix: (3, 3) rotation taking file axes to Layerscan axes (rows: left, up, front in file axes).
        leg_length: hip-to-ankle leg length (thigh + shin) in file units, NaN when no legs were found.
        basis: one line per decision, saying what it was decided from.
        warnings: doubts about the decisions.
    """

    unit_factor: float
    unit_name: str
    up: str
    front: str
    matrix: np.ndarray
    leg_length: float
    basis: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) file-unit points -> metres in Layerscan axes."""
        return self.unit_factor * np.einsum("ab,...b->...a", self.matrix, points)


def _is_side(name: str, side: str) -> bool:
    """Whether a joint name says left (side ``"l"``) or right (``"r"``): Left*, lHip, LThumb, hand_l, Hand.L, Lft_Arm."""
    n = name.rsplit(":", 1)[-1].rsplit("|", 1)[-1]
    word = "left" if side == "l" else "right"
    s = side
    return bool(
        re.search(word, n, re.I)
        or re.search(r"(^|[^a-z])" + ("lft" if side == "l" else "rgt"), n, re.I)
        or re.match(rf"^[{s}{s.upper()}][A-Z_.\s]", n)
        or re.search(rf"[_.\s][{s}{s.upper()}]$", n)
        or re.search(rf"[_.\s][{s}{s.upper()}][_.\s]", n)
    )


_HELPER_WORDS = {"ik", "pole", "target", "helper", "prop", "weapon", "gun", "socket", "attach", "ctrl"}


def _helper_name(name: str) -> bool:
    """Whether a joint's name says it is a rig helper (Unreal's ``ik_foot_l``, a prop or weapon socket)."""
    words = re.findall(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+", name.rsplit(":", 1)[-1])
    return bool({w.lower() for w in words} & _HELPER_WORDS)


def _leg_chains(clip: Clip) -> tuple[int | None, list[list[np.ndarray]], list[int]]:
    """The rest skeleton's branch joint (pelvis), leg chains (rest points from the branch joint along
    the longest path to a leaf or End Site, file units) and the upper-body subtree's joints.
    The upper body is the branch's biggest subtree; every other subtree is a leg.  Subtrees whose
    joints are all named as helpers (Unreal's ``ik_foot_root`` beside the pelvis) are passed over."""

    def kids_of(j: int) -> list[int]:
        return [k for k in clip.children[j] if not all(_helper_name(clip.names[i]) for i in clip.subtree(k))]

    b = 0
    while len(kids_of(b)) == 1:
        b = kids_of(b)[0]
    kids = kids_of(b)
    if len(kids) < 2:
        return None, [], []
    P, E = clip.rest_positions, clip.rest_end_positions
    ends_of: dict[int, list[int]] = {}
    for e, p in enumerate(clip.end_parents):
        ends_of.setdefault(int(p), []).append(e)
    sizes = [len(clip.subtree(c)) for c in kids]
    upper = kids[int(np.argmax(sizes))]
    chains = []
    for c in kids:
        if c == upper:
            continue
        # every root-to-leaf path of this subtree, as point lists starting at the branch joint
        paths: list[list[np.ndarray]] = []

        def walk(j: int, pts: list[np.ndarray]) -> None:
            pts = pts + [P[j]]
            if not clip.children[j] and j not in ends_of:
                paths.append(pts)
            for e in ends_of.get(j, []):
                paths.append(pts + [E[e]])
            for k in clip.children[j]:
                walk(k, pts)

        walk(c, [P[b]])
        chains.append(max(paths, key=lambda pts: sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
    return b, chains, clip.subtree(upper)


def _thigh_shin(chain: list[np.ndarray], span: float) -> tuple[float, int] | None:
    """Thigh + shin: the consecutive pair of non-zero segments with the largest total length.
    Returns (length, index in ``chain`` of the ankle point)."""
    seg = np.linalg.norm(np.diff(chain, axis=0), axis=1)
    idx = [i for i, s in enumerate(seg) if s > 1e-4 * span]
    if len(idx) < 2:
        return None
    pairs = [(seg[idx[i]] + seg[idx[i + 1]], idx[i + 1] + 1) for i in range(len(idx) - 1)]
    return max(pairs, key=lambda t: t[0])


def _parse_axis(s: str) -> np.ndarray:
    key = s.strip().upper()
    key = key if key[0] in "+-" else "+" + key
    if key not in _AXES:
        raise ValueError(f"axis must be one of {', '.join(_AXES)}, got {s!r}")
    return np.array(_AXES[key], dtype=np.float64)


def _axis_name(v: np.ndarray) -> str:
    return next(k for k, a in _AXES.items() if np.allclose(a, v))


def detect_frame(clip: Clip, units: str | float = "auto", up: str = "auto", front: str = "auto") -> ClipFrame:
    """Find the clip's unit and its up and front axes from the rest (zero-channel) skeleton.

    - Up: from the rest skeleton's pelvis (the first joint with several children), the centroid of
      its biggest subtree (spine, arms, head) minus the centroid of the others (legs), snapped to the
      nearest file axis.
    - Unit: the hip-to-ankle length of the legs (the longest consecutive pair of non-zero leg
      segments: thigh + shin), compared with a human's (0.82 m): 0.4-1.3 file units is metres,
      40-130 centimetres, 400-1300 millimetres, 24-40 inches; anything else is unit-less and scaled
      so that the leg is 0.82 m.  Without two legs, the rest skeleton's extent along up is used the
      same way (a 1.7 m reference).
    - Front: where the toes point (leg chain end minus ankle, across up); else from names saying
      left and right (left = up x front); else the usual convention (+Z for Y-up, -Y for Z-up).

    Args:
        units: ``"auto"``, a unit name (``"metres"``, ``"cm"``, ...) or metres per file unit.
        up, front: ``"auto"`` or a file axis such as ``"+Z"`` to override the detection.
    Returns:
        the :class:`ClipFrame` (its ``basis`` says what each decision came from).
    """
    basis: list[str] = []
    warns: list[str] = []
    P = np.vstack([clip.rest_positions, clip.rest_end_positions])
    span = float(np.ptp(P, axis=0).max()) if len(P) > 1 else 0.0
    if span <= 0:
        span = 1.0
    branch, chains, upper = _leg_chains(clip)

    # up
    if up != "auto":
        up_v = _parse_axis(up)
        basis.append(f"up {_axis_name(up_v)}: given")
    elif branch is not None:
        leg_pts = np.vstack([np.asarray(c[1:]) for c in chains])
        up_pts = np.vstack([clip.rest_positions[upper], clip.rest_end_positions[np.isin(clip.end_parents, upper)]])
        v = up_pts.mean(0) - leg_pts.mean(0)
        up_v, ang = _snap(v, list(_AXES.values()))
        basis.append(
            f"up {_axis_name(up_v)}: the rest skeleton's upper body ({clip.names[upper[0]]}...) lies that way from its legs"
        )
        if ang > 30:
            warns.append(f"up axis unclear: the upper body lies {ang:.0f} degrees from {_axis_name(up_v)}")
    else:
        up_v = np.array([0.0, 1.0, 0.0])
        warns.append("no pelvis with legs and an upper body found in the rest skeleton: assuming +Y up")
        basis.append("up +Y: assumed")

    # unit
    legs = [r for r in (_thigh_shin(c, span) for c in chains) if r is not None]
    leg = float(np.mean([r[0] for r in legs])) if legs else float("nan")
    if isinstance(units, (int, float)) and not isinstance(units, bool):
        factor, uname = float(units), "given"
        if not (np.isfinite(factor) and factor > 0):
            raise ValueError(f"units must be > 0 metres per file unit, got {units}")
        basis.append(f"units: given, {factor:g} m per file unit")
    elif units != "auto":
        aliases = {"m": "metres", "meters": "metres", "metres": "metres", "cm": "centimetres", "centimetres": "centimetres",
                   "centimeters": "centimetres", "mm": "millimetres", "millimetres": "millimetres", "millimeters": "millimetres",
                   "in": "inches", "inch": "inches", "inches": "inches"}  # fmt: skip
        if str(units).lower() not in aliases:
            raise ValueError(f"units must be auto, m, cm, mm, inches or a number of metres per unit, got {units!r}")
        uname = aliases[str(units).lower()]
        factor = next(f for n, f, _ in _UNIT_BANDS if n == uname)
        basis.append(f"units: given, {uname} ({factor:g} m per file unit)")
    else:
        if legs:
            measure, ref, what = leg, REFERENCE_LEG_M, f"hip-to-ankle leg (thigh + shin) {leg:.4g} file units"
            bands = _UNIT_BANDS
        else:
            ext = float(np.ptp(P @ up_v))
            measure, ref, what = ext, 1.7, f"rest skeleton {ext:.4g} file units tall (no legs found)"
            bands = tuple((n, f, (1.0 / f, 2.5 / f)) for n, f, _ in _UNIT_BANDS if n != "inches")
        hit = next(((n, f) for n, f, (lo, hi) in bands if lo <= measure <= hi), None)
        if hit is not None:
            uname, factor = hit
            basis.append(f"units: {uname} ({factor:g} m per file unit) from the {what}")
        elif measure > 0:
            uname, factor = "unit-less", ref / measure
            basis.append(f"units: unit-less; {what}, scaled to a {ref} m human: {factor:.5g} m per file unit")
        else:
            uname, factor = "unit-less", 1.0
            warns.append("units unknown: the rest skeleton has no extent; assuming metres")
            basis.append("units: assumed metres")

    # front
    perp = [np.array(a, float) for a in _AXES.values() if abs(np.dot(a, up_v)) < 0.5]
    front_v = None
    if front != "auto":
        front_v = _parse_axis(front)
        if abs(front_v @ up_v) > 0.5:
            raise ValueError(f"front {front} must be perpendicular to up {_axis_name(up_v)}")
        basis.append(f"front {_axis_name(front_v)}: given")
    else:
        toes = np.zeros(3)
        n_toes = 0
        for c, r in zip(chains, [_thigh_shin(c, span) for c in chains]):
            if r is not None and r[1] < len(c) - 1:
                d = c[-1] - c[r[1]]
                toes += d - (d @ up_v) * up_v
                n_toes += 1
        names_left = [j for j, n in enumerate(clip.names) if _is_side(n, "l") and not _is_side(n, "r")]
        names_right = [j for j, n in enumerate(clip.names) if _is_side(n, "r") and not _is_side(n, "l")]
        lateral = None
        if names_left and names_right:
            lat = clip.rest_positions[names_left].mean(0) - clip.rest_positions[names_right].mean(0)
            lat -= (lat @ up_v) * up_v
            if np.linalg.norm(lat) > 1e-3 * span:
                lateral = lat
        if n_toes and np.linalg.norm(toes) / n_toes > 0.03 * (leg if legs else span):
            front_v, _ = _snap(toes, perp)
            basis.append(f"front {_axis_name(front_v)}: the toes point that way in the rest pose")
            if lateral is not None and np.dot(np.cross(up_v, front_v), lateral) < 0:
                warns.append(
                    "the joints named left lie on the subject's right as seen from the toes: the skeleton may be mirrored"
                )
        elif lateral is not None:
            left_v, _ = _snap(lateral, perp)
            front_v = np.cross(left_v, up_v)
            basis.append(f"front {_axis_name(front_v)}: from the joints named left and right")
        else:
            front_v = np.array([0.0, 0.0, 1.0]) if abs(up_v[1]) > 0.5 else np.array([0.0, -1.0, 0.0])
            if abs(up_v[0]) > 0.5:
                front_v = np.array([0.0, 0.0, 1.0])
            warns.append(f"front unknown (no toes, no left/right names): assuming {_axis_name(front_v)}")
            basis.append(f"front {_axis_name(front_v)}: assumed")
    left_v = np.cross(up_v, front_v)
    matrix = np.vstack([left_v, up_v, front_v])
    return ClipFrame(
        unit_factor=float(factor),
        unit_name=uname,
        up=_axis_name(up_v),
        front=_axis_name(front_v),
        matrix=matrix,
        leg_length=leg,
        basis=tuple(basis),
        warnings=tuple(warns),
    )


def _snap(v: np.ndarray, axes: list) -> tuple[np.ndarray, float]:
    """The axis nearest in direction to v, and the angle to it in degrees."""
    A = np.asarray(axes, dtype=np.float64)
    n = np.linalg.norm(v)
    if n == 0:
        return A[0], 90.0
    cos = A @ (v / n)
    k = int(np.argmax(cos))
    return A[k], float(np.degrees(np.arccos(np.clip(cos[k], -1, 1))))


# ---- forward kinematics ------------------------------------------------------------------------
def local_rotations(clip: Clip) -> np.ndarray:
    """(F, J, 3, 3) local rotation of every joint in every frame, file axes (identity without
    rotation channels).  Joints sharing a channel order are converted together."""
    F, J = clip.n_frames, clip.n_joints
    R = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
    groups: dict[str, tuple[list[int], list[list[int]]]] = {}
    for j, chans in enumerate(clip.channels):
        rot = [(c[0], int(clip.channel_start[j] + i)) for i, c in enumerate(chans) if c.endswith("rotation")]
        if rot:
            seq = "".join(a for a, _ in rot)
            js, cols = groups.setdefault(seq, ([], []))
            js.append(j)
            cols.append([c for _, c in rot])
    for seq, (js, cols) in groups.items():
        angles = clip.frames[:, np.array(cols)]  # (F, n, k)
        mats = Rotation.from_euler(seq.upper(), angles.reshape(-1, len(seq)), degrees=True).as_matrix()
        R[:, js] = mats.reshape(F, len(js), 3, 3)
    return R


def local_translations(clip: Clip) -> np.ndarray:
    """(F, J, 3) local translation of every joint: its offset, position channels replacing components."""
    T = np.broadcast_to(clip.offsets, (clip.n_frames, clip.n_joints, 3)).copy()
    for j, chans in enumerate(clip.channels):
        for i, c in enumerate(chans):
            if c.endswith("position"):
                T[:, j, "XYZ".index(c[0])] = clip.frames[:, clip.channel_start[j] + i]
    return T


@dataclasses.dataclass(frozen=True, eq=False)
class ClipKinematics:
    """World joint transforms of a clip, in metres, +Y up, +Z front.

    Attributes:
        positions: (F, J, 3) float64 joint positions per frame.
        rotations: (F, J, 3, 3) float64 world rotation of every joint relative to the rest pose
            (the rest pose's world rotations are all the identity).
        end_positions: (F, E, 3) End Site positions.
        rest_positions: (J, 3) joint positions in the zero-channel rest pose (root at its offset).
        rest_end_positions: (E, 3) End Site positions at rest.
        frame: the :class:`ClipFrame` used (unit factor, axes).
    """

    positions: np.ndarray
    rotations: np.ndarray
    end_positions: np.ndarray
    rest_positions: np.ndarray
    rest_end_positions: np.ndarray
    frame: ClipFrame


def forward_kinematics(clip: Clip, frame: ClipFrame | None = None) -> ClipKinematics:
    """World positions and rotations of every joint in every frame, converted to metres, +Y up, +Z front.

    With M the frame's axis matrix and s its unit factor, a file-space world position x becomes
    ``s M x`` and a world rotation R becomes ``M R M^T``.  Vectorised over frames; one pass over the joints.

    Args:
        clip: the parsed clip.
        frame: units and axes (default: :func:`detect_frame`).
    """
    frame = detect_frame(clip) if frame is None else frame
    Rl = local_rotations(clip)
    Tl = local_translations(clip)
    F, J = clip.n_frames, clip.n_joints
    Rw = np.empty_like(Rl)
    Pw = np.empty((F, J, 3))
    Rw[:, 0] = Rl[:, 0]
    Pw[:, 0] = Tl[:, 0]
    for j in range(1, J):
        p = clip.parents[j]
        Rw[:, j] = Rw[:, p] @ Rl[:, j]
        Pw[:, j] = Pw[:, p] + (Rw[:, p] @ Tl[:, j, :, None])[..., 0]
    Ew = Pw[:, clip.end_parents] + np.einsum("feab,eb->fea", Rw[:, clip.end_parents], clip.end_offsets)
    M = frame.matrix
    return ClipKinematics(
        positions=frame.to_world(Pw),
        rotations=M @ Rw @ M.T,
        end_positions=frame.to_world(Ew),
        rest_positions=frame.to_world(clip.rest_positions),
        rest_end_positions=frame.to_world(clip.rest_end_positions),
        frame=frame,
    )
