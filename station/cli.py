"""The ``station`` command line.

Every pipeline stage is runnable alone on files from here; the station service commands join them
as they are built.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(
    name="station",
    help="Layerscan capture station: scan a person layer by layer, rig the body, extract garments, animate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _fail(message: str, code: int = 2) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


@app.command()
def synth(
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the subject to (created; replaced if it holds a subject).")],
    seed: Annotated[int, typer.Option(help="Seed: shape, pose, breathing, colours and folds follow from it.")] = 1,
    layers: Annotated[str, typer.Option(help="Garments innermost first, comma separated: tshirt, longsleeve, shorts, trousers, skirt, dress, coat. Empty = naked only.")] = "tshirt,trousers,coat",
    body: Annotated[str, typer.Option(help="random (from the PCA model), mean, or heldout:N (an anny body not in the PCA sample, N = 0..11).")] = "random",
    preview: Annotated[bool, typer.Option(help="Write preview.png (front, side, back of every scan).")] = True,
) -> None:
    """Build a virtual subject (body + garment layers with exact ground truth) and write it to OUT_DIR."""
    from pipeline.synth.subject import make_subject, write_subject

    names = [s for s in (x.strip() for x in layers.split(",")) if s]
    try:
        subject = make_subject(seed, names, body=body)
        manifest = write_subject(subject, out_dir, preview=preview)
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        _fail(str(e))
    typer.echo(f"virtual subject, seed {seed}, body {body}: {len(manifest['scans'])} scans in {out_dir}")
    for s in manifest["scans"]:
        worn = ", ".join(s["garments"]) or "naked"
        typer.echo(f"  scan {s['layer']} ({worn}): {', '.join([s['files']['body'], *s['files']['layers']])}")
    typer.echo(f"  manifest: {out_dir / 'manifest.json'}")
    if preview:
        typer.echo(f"  preview:  {out_dir / 'preview.png'}")


@app.command()
def demo(
    out_dir: Annotated[Path, typer.Option(help="Where the demo writes its files.")] = Path("out/demo"),
    seed: Annotated[int, typer.Option(help="Seed of the virtual subject.")] = 1,
) -> None:
    """The main job, end to end on virtual devices: for now, build a virtual subject wearing a t-shirt, trousers and a coat and show where its files went."""
    synth(out_dir / "subject", seed=seed, layers="tshirt,trousers,coat", body="random", preview=True)
    typer.echo(f"\nOpen {out_dir / 'subject' / 'preview.png'} to see the subject, scan by scan.")


@app.command()
def bench(
    name: Annotated[str, typer.Argument(help="Benchmark to run: body-model.")],
) -> None:
    """Run a benchmark; its last output line is one JSON object of figures."""
    from station import bench as benchmarks

    try:
        benchmarks.run(name)
    except KeyError as e:
        _fail(e.args[0])


@app.command("turntable-sim")
def turntable_sim(
    link: Annotated[Path, typer.Option(help="Stable symlink to create for the simulated serial port.")],
    time_scale: Annotated[float, typer.Option(help="Simulated seconds per host second (10 = ten times faster).")] = 1.0,
) -> None:
    """Run the simulated GRBL turntable firmware on a pseudo-terminal until stopped (Ctrl-C)."""
    from drivers.turntable.simulator import main as run_simulator

    if time_scale <= 0:
        _fail("--time-scale must be > 0")
    run_simulator(str(link), time_scale)


def main(argv: Optional[list[str]] = None) -> None:
    app(argv)


if __name__ == "__main__":
    main()
