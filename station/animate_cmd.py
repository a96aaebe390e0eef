"""``station animate``, ``station export`` and ``station character``: a dressed character driven by a
motion capture clip, its export to glTF / USD, and a character folder from a virtual subject.

Registered in ``station/cli.py`` as::

    from station.animate_cmd import animate, character, export  # noqa: E402
    app.command(name="animate")(animate)
    app.command(name="export")(export)
    app.command(name="character")(character)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer


def _cloth_overrides(items: list[str], layer_types: list[str]) -> dict[int, dict]:
    """``TYPE_OR_INDEX.param=value`` items -> {layer index (0-based): {param: value}}."""
    out: dict[int, dict] = {}
    for item in items:
        key, sep, value = item.partition("=")
        target, dot, param = key.partition(".")
        if not sep or not dot or not param:
            raise ValueError(f"--cloth {item!r}: expected LAYER.param=value, e.g. coat.friction=0.3 or 2.damping=1.5")
        try:
            val = float(value)
        except ValueError:
            raise ValueError(f"--cloth {item!r}: {value!r} is not a number") from None
        if target.isdigit():
            ks = [int(target) - 1]
            if not 0 <= ks[0] < len(layer_types):
                raise ValueError(f"--cloth {item!r}: the character has layers 1..{len(layer_types)}")
        else:
            ks = [k for k, t in enumerate(layer_types) if t == target]
            if not ks:
                raise ValueError(f"--cloth {item!r}: no {target!r} layer; the character has {', '.join(layer_types) or 'no layers'}")
        for k in ks:
            out.setdefault(k, {})[param] = val
    return out


def animate(
    character_dir: Annotated[Path, typer.Argument(metavar="CHARACTER_DIR", help="A character folder (character.json + body.npz + layers; see pipeline/animation/character.py).")],
    motion: Annotated[Path, typer.Option("--motion", metavar="CLIP.bvh", help="The motion capture clip (BVH).")],
    out: Annotated[Path, typer.Option("--out", metavar="ANIM_DIR", help="Folder to write the Animation to (created; replaced if it holds an animation).")],
    mode: Annotated[str, typer.Option(help="blend (Eq. 8: simulation blended with skinning), lbs (skinning only) or physics (simulation only).")] = "blend",
    weights: Annotated[str, typer.Option(help="Physics weights for blend: smooth (per vertex, by distance from the body) or paper (Eq. 9, per garment part).")] = "smooth",
    seconds: Annotated[float | None, typer.Option(help="Only the first SECONDS of the clip.")] = None,
    fps: Annotated[float, typer.Option(help="Animation (and simulation) frame rate.")] = 30.0,
    substeps: Annotated[int, typer.Option(help="Simulation substeps per frame.")] = 10,
    iterations: Annotated[int, typer.Option(help="Constraint sweeps per substep.")] = 2,
    cloth: Annotated[list[str] | None, typer.Option(help="Override a cloth parameter: LAYER.param=value, LAYER a garment type or a 1-based layer index (repeatable), e.g. coat.friction=0.3.")] = None,
    arm_clearance: Annotated[str | None, typer.Option(help="Raise the arms clear of the dressed torso: 'layers' (by how far the dressed chest and the dressed arm stand off the body), a distance in metres, or 'none'.")] = "layers",
    mapping: Annotated[Path | None, typer.Option(help='Joint mapping JSON {"source_joint": "body_joint" or null} for the clip.')] = None,
    gltf: Annotated[bool, typer.Option(help="Also write ANIM_DIR/animation.glb (what a browser fetches).")] = True,
    json_output: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of text.")] = False,
) -> None:
    """Animate a dressed character with a motion capture clip: skin weights for every layer, cloth simulation, blending; write the Animation to ANIM_DIR."""
    import dataclasses

    from pipeline.animation import SimSettings, load_character, save_animation
    from pipeline.animation.bake import MODES, WEIGHTINGS, animate_clip
    from pipeline.body.model import BodyModel
    from pipeline.mocap import BVHError, RetargetError
    from station.cli import _fail, _warn

    if mode not in MODES:
        _fail(f"--mode {mode!r}: use {', '.join(MODES)}")
    if weights not in WEIGHTINGS:
        _fail(f"--weights {weights!r}: use {', '.join(WEIGHTINGS)}")
    if arm_clearance in (None, "none"):
        clear = None
    elif arm_clearance == "layers":
        clear = "layers"
    else:
        try:
            clear = float(arm_clearance)
        except ValueError:
            _fail(f"--arm-clearance {arm_clearance!r}: use 'layers', 'none' or metres")
    try:
        character = load_character(character_dir)
        for k, over in _cloth_overrides(list(cloth or []), [L.type for L in character.layers]).items():
            character.layers[k].cloth = {**character.layers[k].cloth, **over}
        settings = SimSettings(fps=fps, substeps=substeps, iterations=iterations)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    model = BodyModel.load()

    def progress(i: int, n: int) -> None:
        if not json_output and (i == n or i % max(1, n // 10) == 0):
            typer.echo(f"  frame {i}/{n}", err=True)

    try:
        anim = animate_clip(character, motion, mode=mode, weighting=weights, settings=settings, model=model, seconds=seconds,
                            mapping=mapping, clear_arms_by=clear, progress=progress)  # fmt: skip
    except (BVHError, RetargetError) as e:
        if json_output:
            typer.echo(json.dumps({"ok": False, "clip": str(motion), "error": str(e)}))
        _fail(str(e), code=1)
    except ValueError as e:
        _fail(str(e))
    try:
        save_animation(anim, out, gltf=gltf)
    except (FileExistsError, ValueError) as e:
        _fail(str(e))
    m, t = anim.info.get("metrics", {}), anim.info["timings"]
    summary = {
        "ok": True, "out": str(out), "mode": mode, "weights": anim.weighting, "frames": anim.n_frames, "fps": anim.fps,
        "layer_types": [L.type for L in anim.layers], "cloth_vertices": t["cloth_vertices"],
        "ms_per_frame": t["ms_per_frame_median"], "arm_raise_max_deg": t["arm_raise_max_deg"],
        **{k: v for k, v in m.items() if k != "per_frame"}, "settings": dataclasses.asdict(settings),
    }  # fmt: skip
    if json_output:
        typer.echo(json.dumps(summary))
        return
    typer.echo(f"{out}: {anim.n_frames} frames at {anim.fps:g} fps, mode {mode}" + (f" ({anim.weighting} weights)" if mode == "blend" else ""))
    if not anim.layers:
        typer.echo("  the character has no garment layers: the body alone is animated")
    else:
        typer.echo(f"  layers: {', '.join(L.type for L in anim.layers)} ({t['cloth_vertices']} cloth vertices); {t['ms_per_frame_median']:.1f} ms per frame (median)")
        typer.echo(f"  penetrating vertices: at most {100 * m['penetrating_fraction_max']:.2f}% in a frame "
                   f"(inside the body {100 * m['in_body_fraction_max']:.2f}%, behind a lower layer {100 * m['behind_layer_fraction_max']:.2f}%)")  # fmt: skip
        typer.echo(f"  edge strain: mean {100 * m['edge_strain_mean']:.2f}%, max {100 * m['edge_strain_max']:.0f}%")
        for L in m["layers"]:
            extra = f", shoulder drop {1000 * L['shoulder_drop_max_m']:.1f} mm" if "shoulder_drop_max_m" in L else ""
            typer.echo(f"    {L['index']} {L['type']}: strain mean {100 * L['edge_strain_mean']:.2f}% max {100 * L['edge_strain_max']:.0f}%{extra}")
        if t["arm_raise_max_deg"] > 0:
            typer.echo(f"  arms raised clear of the torso by up to {t['arm_raise_max_deg']:.1f} degrees")
    if gltf:
        typer.echo(f"  glTF: {out / 'animation.glb'}")
    _warn(list(anim.info.get("retarget_warnings", [])))


def export(
    anim_dir: Annotated[Path, typer.Argument(metavar="ANIM_DIR", help="An Animation folder written by `station animate`.")],
    format: Annotated[str, typer.Option("--format", help="gltf (GLB: skinned body, garments as morph targets) or usd (UsdSkel body, time-sampled garment points).")] = "gltf",
    out: Annotated[Path | None, typer.Option(help="Output file (default: ANIM_DIR.glb or ANIM_DIR.usdc beside the folder).")] = None,
    frame_step: Annotated[int, typer.Option(help="Keep every k-th frame.")] = 1,
) -> None:
    """Export an Animation to glTF 2.0 or USD."""
    from pipeline.animation import load_animation
    from station.cli import _fail

    if format not in ("gltf", "usd"):
        _fail(f"--format {format!r}: use gltf or usd")
    try:
        anim = load_animation(anim_dir)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    target = out or anim_dir.with_name(anim_dir.name + (".glb" if format == "gltf" else ".usdc"))
    try:
        if format == "gltf":
            from pipeline.animation.export_gltf import write_gltf

            write_gltf(anim, target, frame_step=frame_step)
        else:
            try:
                from pipeline.animation.export_usd import write_usd
            except ImportError:
                _fail("USD export needs usd-core: .venv/bin/pip install usd-core")
            write_usd(anim, target, frame_step=frame_step)
    except ValueError as e:
        _fail(str(e))
    typer.echo(f"{target}: {anim.n_frames} frames, body + {len(anim.layers)} layer(s), {target.stat().st_size / 1e6:.1f} MB")


def character(
    out_dir: Annotated[Path, typer.Argument(metavar="CHARACTER_DIR", help="Folder to write the character to.")],
    seed: Annotated[int, typer.Option(help="Seed of the virtual subject.")] = 1,
    layers: Annotated[str, typer.Option(help="Garments innermost first, comma separated (empty: the body alone).")] = "tshirt,trousers,skirt,coat",
    body: Annotated[str, typer.Option(help="random, mean or heldout:N.")] = "random",
) -> None:
    """Write a CHARACTER_DIR from a virtual subject's exact garments (for `station animate`)."""
    from pipeline.animation import character_from_subject, save_character
    from pipeline.synth.subject import make_subject
    from station.cli import _fail

    names = [s for s in (x.strip() for x in layers.split(",")) if s]
    try:
        ch = character_from_subject(make_subject(seed, names, body=body))
        save_character(ch, out_dir)
    except (ValueError, FileExistsError) as e:
        _fail(str(e))
    typer.echo(f"{out_dir}: body ({len(ch.body.vertices)} vertices) + {', '.join(f'{L.type} ({len(L.vertices)})' for L in ch.layers) or 'no layers'}")
