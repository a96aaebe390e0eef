"""``station animate``, ``station export`` and ``station character``: a dressed character driven by a
motion capture clip, its export to glTF / USD, and a character folder from a virtual subject
(registered in ``root.py``)."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from station.cli.errors import ExitCode, check_out_file, check_out_folder, fail, warn


# The choices of pipeline.animation.bake (MODES, WEIGHTINGS), here so that --help needs no Warp.
class Mode(str, Enum):
    blend = "blend"
    lbs = "lbs"
    physics = "physics"


class Weights(str, Enum):
    smooth = "smooth"
    paper = "paper"


class ExportFormat(str, Enum):
    gltf = "gltf"
    usd = "usd"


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
                raise ValueError(
                    f"--cloth {item!r}: no {target!r} layer; the character has {', '.join(layer_types) or 'no layers'}"
                )
        for k in ks:
            out.setdefault(k, {})[param] = val
    return out


def animate(
    character_dir: Annotated[
        Path,
        typer.Argument(
            metavar="CHARACTER_DIR",
            exists=True,
            file_okay=False,
            help="A character folder (`station dress` or `station character`; see pipeline/formats/character.py).",
        ),
    ],
    motion: Annotated[
        Path,
        typer.Option(
            "--motion", metavar="CLIP.bvh", exists=True, dir_okay=False, help="The motion capture clip (BVH)."
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            metavar="ANIM_DIR",
            help="Folder to write the Animation to (created; replaced if it holds an animation).",
        ),
    ],
    mode: Annotated[
        Mode,
        typer.Option(
            help="blend (Eq. 8: simulation blended with skinning), lbs (skinning only) or physics (simulation only)."
        ),
    ] = Mode.blend,
    weights: Annotated[
        Weights,
        typer.Option(
            help="Physics weights for blend: smooth (per vertex, by distance from the body) or paper (Eq. 9, per garment part)."
        ),
    ] = Weights.smooth,
    seconds: Annotated[float | None, typer.Option(help="Only the first SECONDS of the clip.")] = None,
    fps: Annotated[float, typer.Option(help="Animation (and simulation) frame rate.")] = 30.0,
    substeps: Annotated[int, typer.Option(help="Simulation substeps per frame.")] = 10,
    iterations: Annotated[int, typer.Option(help="Constraint sweeps per substep.")] = 2,
    cloth: Annotated[
        list[str] | None,
        typer.Option(
            help="Override a cloth parameter: LAYER.param=value, LAYER a garment type or a 1-based layer index (repeatable), e.g. coat.friction=0.3."
        ),
    ] = None,
    arm_clearance: Annotated[
        str | None,
        typer.Option(
            help="Raise the arms clear of the dressed torso: 'layers' (by how far the dressed chest and the dressed arm stand off the body), a distance in metres, or 'none'."
        ),
    ] = "layers",
    mapping: Annotated[
        Path | None,
        typer.Option(
            exists=True, dir_okay=False, help='Joint mapping JSON {"source_joint": "body_joint" or null} for the clip.'
        ),
    ] = None,
    gltf: Annotated[bool, typer.Option(help="Also write ANIM_DIR/animation.glb (what a browser fetches).")] = True,
    json_output: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of text.")] = False,
) -> None:
    """Animate a dressed character with a motion capture clip: skin weights for every layer, cloth simulation, blending; write the Animation to ANIM_DIR."""
    import dataclasses

    from pipeline.animation import SimSettings
    from pipeline.formats.animation import save_animation
    from pipeline.animation.bake import animate_clip
    from pipeline.body.model import BodyModel
    from pipeline.formats.character import load_character
    from pipeline.mocap import BVHError, RetargetError

    mode, weights = mode.value, weights.value
    if fps <= 0 or substeps < 1 or iterations < 1 or (seconds is not None and seconds <= 0):
        fail("--fps and --seconds must be > 0, --substeps and --iterations >= 1", ExitCode.USAGE)
    if arm_clearance in (None, "none"):
        clear = None
    elif arm_clearance == "layers":
        clear = "layers"
    else:
        try:
            clear = float(arm_clearance)
        except ValueError:
            fail(f"--arm-clearance {arm_clearance!r}: use 'layers', 'none' or metres", ExitCode.USAGE)
    check_out_folder(out, "animation.json", "animation")
    try:
        character = load_character(character_dir)
    except (FileNotFoundError, ValueError) as e:
        fail(str(e), ExitCode.FAILED)
    try:
        for k, over in _cloth_overrides(list(cloth or []), [L.type for L in character.layers]).items():
            character.layers[k].cloth = {**character.layers[k].cloth, **over}
        settings = SimSettings(fps=fps, substeps=substeps, iterations=iterations)
    except ValueError as e:
        fail(str(e), ExitCode.USAGE)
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
        fail(str(e), ExitCode.FAILED)
    except ValueError as e:
        fail(str(e), ExitCode.FAILED)
    try:
        save_animation(anim, out, gltf=gltf)
    except (FileExistsError, OSError) as e:
        fail(str(e), ExitCode.OUTPUT)
    except ValueError as e:
        fail(str(e), ExitCode.FAILED)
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
    typer.echo(
        f"{out}: {anim.n_frames} frames at {anim.fps:g} fps, mode {mode}"
        + (f" ({anim.weighting} weights)" if mode == "blend" else "")
    )
    if not anim.layers:
        typer.echo("  the character has no garment layers: the body alone is animated")
    else:
        typer.echo(
            f"  layers: {', '.join(L.type for L in anim.layers)} ({t['cloth_vertices']} cloth vertices); {t['ms_per_frame_median']:.1f} ms per frame (median)"
        )
        typer.echo(f"  penetrating vertices: at most {100 * m['penetrating_fraction_max']:.2f}% in a frame "
                   f"(inside the body {100 * m['in_body_fraction_max']:.2f}%, behind a lower layer {100 * m['behind_layer_fraction_max']:.2f}%)")  # fmt: skip
        typer.echo(f"  edge strain: mean {100 * m['edge_strain_mean']:.2f}%, max {100 * m['edge_strain_max']:.0f}%")
        for L in m["layers"]:
            extra = f", shoulder drop {1000 * L['shoulder_drop_max_m']:.1f} mm" if "shoulder_drop_max_m" in L else ""
            typer.echo(
                f"    {L['index']} {L['type']}: strain mean {100 * L['edge_strain_mean']:.2f}% max {100 * L['edge_strain_max']:.0f}%{extra}"
            )
        if t["arm_raise_max_deg"] > 0:
            typer.echo(f"  arms raised clear of the torso by up to {t['arm_raise_max_deg']:.1f} degrees")
    if gltf:
        typer.echo(f"  glTF: {out / 'animation.glb'}")
    warn(list(anim.info.get("retarget_warnings", [])))


def export(
    anim_dir: Annotated[
        Path,
        typer.Argument(
            metavar="ANIM_DIR", exists=True, file_okay=False, help="An Animation folder written by `station animate`."
        ),
    ],
    format: Annotated[
        ExportFormat,
        typer.Option(
            "--format",
            help="gltf (GLB: skinned body, garments as morph targets) or usd (UsdSkel body, time-sampled garment points).",
        ),
    ] = ExportFormat.gltf,
    out: Annotated[
        Path | None, typer.Option(help="Output file (default: ANIM_DIR.glb or ANIM_DIR.usdc beside the folder).")
    ] = None,
    frame_step: Annotated[int, typer.Option(help="Keep every k-th frame.")] = 1,
) -> None:
    """Export an Animation to glTF 2.0 or USD."""
    from pipeline.formats.animation import load_animation

    format = format.value
    if frame_step < 1:
        fail("--frame-step must be >= 1", ExitCode.USAGE)
    target = out or anim_dir.with_name(anim_dir.name + (".glb" if format == "gltf" else ".usdc"))
    check_out_file(target)
    if format == "usd":
        import importlib.util

        if importlib.util.find_spec("pxr") is None:
            fail("USD export needs the usd extra (usd-core): .venv/bin/pip install '.[usd]'", ExitCode.NOT_INSTALLED)
    try:
        anim = load_animation(anim_dir)
    except (FileNotFoundError, ValueError) as e:
        fail(str(e), ExitCode.FAILED)
    try:
        if format == "gltf":
            from pipeline.animation.export_gltf import write_gltf

            write_gltf(anim, target, frame_step=frame_step)
        else:
            from pipeline.animation.export_usd import write_usd

            write_usd(anim, target, frame_step=frame_step)
    except ValueError as e:
        fail(str(e), ExitCode.FAILED)
    except OSError as e:
        fail(f"cannot write {target}: {e}", ExitCode.OUTPUT)
    typer.echo(
        f"{target}: {anim.n_frames} frames, body + {len(anim.layers)} layer(s), {target.stat().st_size / 1e6:.1f} MB"
    )


def character(
    out_dir: Annotated[Path, typer.Argument(metavar="CHARACTER_DIR", help="Folder to write the character to.")],
    seed: Annotated[int, typer.Option(help="Seed of the virtual subject.")] = 1,
    layers: Annotated[
        str, typer.Option(help="Garments innermost first, comma separated (empty: the body alone).")
    ] = "tshirt,trousers,skirt,coat",
    body: Annotated[str, typer.Option(help="random, mean or heldout:N.")] = "random",
) -> None:
    """Write a CHARACTER_DIR from a virtual subject's exact garments (for `station animate`)."""
    from pipeline.formats.character import save_character
    from pipeline.synth.character import character_from_subject
    from pipeline.synth.subject import make_subject

    names = [s for s in (x.strip() for x in layers.split(",")) if s]
    check_out_folder(out_dir, "character.json", "character")
    try:
        ch = character_from_subject(make_subject(seed, names, body=body))
    except ValueError as e:
        fail(str(e), ExitCode.USAGE)
    try:
        save_character(ch, out_dir)
    except (FileExistsError, OSError) as e:
        fail(str(e), ExitCode.OUTPUT)
    typer.echo(
        f"{out_dir}: body ({len(ch.body.vertices)} vertices) + {', '.join(f'{L.type} ({len(L.vertices)})' for L in ch.layers) or 'no layers'}"
    )
