"""``station extract`` and ``station dress``: garment layers and the dressed character from files
(registered in ``root.py``)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from pipeline.garments.templates import GARMENT_TYPES
from station.cli.errors import ExitCode, check_out_folder, fail, warn

#: The garment types of the templates, as ``--garment`` choices.
GarmentType = Enum("GarmentType", {g: g for g in GARMENT_TYPES}, type=str)


def extract(
    body: Annotated[
        Path, typer.Option(exists=True, file_okay=False, help="Body folder of the naked scan (`station fit`).")
    ],
    scan: Annotated[
        Path,
        typer.Option(
            exists=True, dir_okay=False, help="The scan after the new garment was put on: the fused mesh (PLY)."
        ),
    ],
    garment: Annotated[GarmentType, typer.Option(help="What was put on.")],
    out: Annotated[
        Path,
        typer.Option(
            help="Layer folder to write: garment.ply, labels.npy, layer.json (pose, figures), layer.npz, scan.npz, preview.png."
        ),
    ],
    under: Annotated[
        Optional[list[Path]],
        typer.Option(
            exists=True,
            file_okay=False,
            help="Layer folder of each garment already worn (repeat: --under L1 --under L2).",
        ),
    ] = None,
) -> None:
    """Cut the new garment out of a scan: align the body (dressed up to the layers under it) inside the scan (Eq. 5-6), segment the garment (template, offset, colour, graph cut), skin it and bring it to the rest pose."""
    from pipeline.garments.align import AlignError
    from pipeline.garments.segment import NoNewGarment
    from pipeline.formats.garment_layer import LAYER_KIND
    from station.cli.progress import step_progress
    from station.garments import extract_garment_files

    check_out_folder(out, "layer.json", LAYER_KIND, kind=LAYER_KIND)
    try:
        doc = extract_garment_files(
            body,
            scan,
            garment.value,
            list(under or []),
            out,
            progress=step_progress(),
        )
    except (AlignError, NoNewGarment, ValueError, FileNotFoundError) as e:
        fail(str(e), ExitCode.FAILED)
    except (FileExistsError, OSError) as e:
        fail(str(e), ExitCode.OUTPUT)
    a, s, x = doc["alignment"], doc["segmentation"], doc["extraction"]
    typer.echo(
        f"layer {doc['index']} ({doc['type']}): {doc['garment_vertices']} vertices, {s['garment_area_m2']:.2f} m^2, "
        f"{s['hems']} hem curve(s), confidence {doc['confidence']:.2f}; {x['seconds']:.1f} s"
    )
    typer.echo(
        f"  body aligned inside the scan: uncovered parts {a['data_mean_mm']:.2f} mm from it; "
        f"{a['body_outside_1mm_before']} body vertices were outside by > 1 mm before the Eq. 6 projection, {a['body_outside_1mm_after']} after"
    )
    if doc["free_vertices"]:
        typer.echo(f"  free lower part: {doc['free_vertices']} vertices")
    typer.echo(f"layer written to {out}: garment.ply, labels.npy, layer.json, layer.npz, scan.npz, preview.png")
    warn(doc["warnings"])


def dress(
    body_dir: Annotated[
        Path, typer.Argument(exists=True, file_okay=False, help="Body folder of the naked scan (`station fit`).")
    ],
    layer_dirs: Annotated[
        list[Path],
        typer.Argument(exists=True, file_okay=False, help="Layer folders (`station extract`), one per garment."),
    ],
    out: Annotated[
        Path,
        typer.Option(help="Character folder to write (see pipeline/formats/character.py), with preview.png."),
    ],
) -> None:
    """Stack garment layers on the rigged body, innermost first, pushing out whatever lies inside the body or a lower layer (Eq. 7)."""
    from station.garments import dress_files

    check_out_folder(out, "character.json", "character")
    try:
        doc = dress_files(body_dir, list(layer_dirs), out)
    except (ValueError, FileNotFoundError) as e:
        fail(str(e), ExitCode.FAILED)
    except (FileExistsError, OSError) as e:
        fail(str(e), ExitCode.OUTPUT)
    for r in doc["layering"]:
        typer.echo(
            f"layer {r['index']} ({r['type']}): {r['moved']} vertices pushed out (at most {r['max_push_mm']:.1f} mm); "
            f"inside the body or a lower layer: {r['before']['inside']} before, {r['after']['inside']} after"
        )
    typer.echo(
        f"dressed character written to {out}: {len(doc['layers'])} layer(s), {doc['penetrating_vertices']} penetrating vertices"
    )
