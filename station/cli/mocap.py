"""``station mocap CLIP.bvh``: what a motion capture clip holds and how it drives the body model
(registered in ``root.py``)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer
from station.cli.errors import ExitCode, fail, warn


def _fmt_rate(fps: float) -> str:
    return f"{round(fps)}" if abs(fps - round(fps)) < 1e-3 * fps else f"{fps:.3f}"


def clip_summary(clip, motion, model) -> dict:
    """Figures about a clip and its retargeted motion, JSON-ready: channel layout, path, heights."""
    layout = Counter(len(c) for c in clip.channels)
    orders = Counter("".join(ch[0] for ch in c if ch.endswith("rotation")) or "none" for c in clip.channels)
    J = model.joints()
    pelvis = model.joint_index("pelvis")
    hips = motion.root_translation[:, 1] + J[pelvis, 1]
    step = np.diff(motion.root_translation[:, [0, 2]], axis=0)
    return {
        "joints": clip.n_joints,
        "end_sites": len(clip.end_parents),
        "channels": clip.n_channels,
        "channels_per_joint": {str(k): v for k, v in sorted(layout.items())},
        "rotation_orders": dict(orders.most_common()),
        "frames": clip.n_frames,
        "fps": clip.fps,
        "duration_s": clip.n_frames * clip.frame_time,
        "root_path_m": float(np.linalg.norm(step, axis=1).sum()),
        "root_displacement_m": float(
            np.linalg.norm(motion.root_translation[-1, [0, 2]] - motion.root_translation[0, [0, 2]])
        ),
        "hip_height_m": {
            "min": float(hips.min()),
            "median": float(np.median(hips)),
            "max": float(hips.max()),
            "rest": float(J[pelvis, 1]),
        },
    }


def matched_summary(mapping) -> str:
    """How the driving joints were matched, counted: ``"20 by structure and name, 2 by structure alone"``."""
    kinds = Counter()
    for _, t, how in mapping:
        if t is None:
            continue
        if how.startswith("structure and name"):
            kinds["by structure and name"] += 1
        elif how.startswith("structure (the name says"):
            kinds["by structure against the name"] += 1
        elif how.startswith("structure"):
            kinds["by structure alone"] += 1
        elif how.startswith("mapping file"):
            kinds["by the mapping file"] += 1
        else:
            kinds["by name alone"] += 1
    driving = sum(kinds.values())
    return f"{driving} joints drive the body: " + ", ".join(f"{k} {what}" for what, k in kinds.most_common())


def mocap(
    clip_path: Annotated[
        Path, typer.Argument(metavar="CLIP.bvh", exists=True, dir_okay=False, help="A BVH motion capture file.")
    ],
    mapping: Annotated[
        Optional[Path],
        typer.Option(
            exists=True,
            dir_okay=False,
            help='JSON {"source_joint": "body_joint" or null}, laid over the mapping found from the skeleton\'s structure and names.',
        ),
    ] = None,
    json_output: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of text.")] = False,
) -> None:
    """Read a BVH clip, say what it holds (joints and how each was matched: by the skeleton's structure, its name, or both; frames, rate, units, up axis) and retarget it onto the body model; exit 1 when it cannot drive a humanoid (the reason said)."""
    from pipeline.body.model import BodyModel
    from pipeline.mocap import BVHError, RetargetError, read_bvh, retarget

    try:
        clip = read_bvh(clip_path)
        model = BodyModel.load()
        motion = retarget(clip, model, mapping=mapping)
    except (BVHError, RetargetError) as e:
        if json_output:
            typer.echo(json.dumps({"ok": False, "clip": str(clip_path), "error": str(e)}))
        fail(str(e), ExitCode.FAILED)
    rep = motion.report
    summary = clip_summary(clip, motion, model)
    if json_output:
        typer.echo(json.dumps({"ok": True, "clip": str(clip_path), **rep.to_dict(), "summary": summary}))
        return

    per_joint = ", ".join(
        f"{n} on {k} joint{'s' if k > 1 else ''}" for n, k in reversed(summary["channels_per_joint"].items())
    )
    orders = ", ".join(f"{o} ({k})" for o, k in summary["rotation_orders"].items())
    typer.echo(
        f"{clip_path}: {clip.n_joints} joints, {clip.n_frames} frames at {_fmt_rate(clip.fps)} fps ({summary['duration_s']:.2f} s)"
    )
    typer.echo(f"  channels: {clip.n_channels} ({per_joint}); rotation orders: {orders}")
    typer.echo(f"  units: {rep.unit_name}, {rep.unit_factor:.5g} m per file unit")
    typer.echo(f"  axes: up {rep.up}, front {rep.front} (converted to +Y up, +Z front)")
    for b in rep.frame_basis:
        typer.echo(f"    {b}")
    typer.echo(f"  convention: {rep.convention} ({rep.names_known} of {rep.source_joints} joint names known)")
    typer.echo(f"  matched by {rep.matched_by}: {matched_summary(rep.mapping)}")
    typer.echo("  joints:")
    width = max(len(s) for s, _, _ in rep.mapping)
    for s, t, how in rep.mapping:
        typer.echo(f"    {s:<{width}}  -> {t or '-':<12}  {how}")
    typer.echo(
        f"  body joints driven: {len(rep.targets_driven)}; kept at rest: {len(rep.targets_at_rest)} ({', '.join(rep.targets_at_rest)})"
    )
    hh = summary["hip_height_m"]
    typer.echo(
        f"  retargeted: leg {rep.leg_target_m:.3f} m on the body, {rep.leg_source_m:.3f} m in the clip (root motion scaled by {rep.scale:.3f}); "
        f"root path {summary['root_path_m']:.2f} m; hip height {hh['min']:.2f}-{hh['max']:.2f} m (rest {hh['rest']:.2f} m)"
    )
    warn(list(rep.warnings))
