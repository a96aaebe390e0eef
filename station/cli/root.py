"""The ``station`` command line: the root app and every command group registered on it, in the
order of ``station --help``.

Every pipeline stage is runnable alone on files from here; the station service commands join them.
One module per command group beside this one (``scan``, ``body``, ``devices``, ``garments``,
``animate``, ``mocap``, ``demo``, ``service``, ``turntable``, ``bench``), each failing and warning
through ``errors``.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from station.cli import animate, bench, body, demo, devices, garments, mocap, scan, service, turntable
from station.cli.errors import epilog

app = typer.Typer(
    name="station",
    help="Layerscan capture station: scan a person layer by layer, rig the body, extract garments, animate.",
    epilog=epilog(),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"station (layerscan) {version('layerscan')}")
        except PackageNotFoundError:
            typer.echo("station (layerscan) not installed: run tools/bootstrap.sh")
        raise typer.Exit()


@app.callback()
def _station(
    version: Annotated[
        bool, typer.Option("--version", callback=_print_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    pass


app.command()(scan.synth)
app.command()(bench.bench)
app.command()(scan.capture)
app.command()(scan.calibrate)
app.command()(scan.fuse)
app.command()(body.fit)
app.command()(body.pose)
app.command()(devices.devices)
app.command("turntable-sim")(devices.turntable_sim)
app.command(name="extract")(garments.extract)
app.command(name="dress")(garments.dress)
app.command(name="demo")(demo.demo)
app.command(name="mocap")(mocap.mocap)
app.command(name="animate")(animate.animate)
app.command(name="export")(animate.export)
app.command(name="character")(animate.character)
service.register(app)  # serve, worker, config, db-upgrade, token create|list|revoke
app.add_typer(turntable.app)  # turntable configure


def main(argv: Optional[list[str]] = None) -> None:
    app(argv)


if __name__ == "__main__":
    main()
