"""``station fit`` and ``station pose``: the body model fitted to a naked scan and the scan rigged
with it, and the rigged scan posed."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from station.cli.errors import ExitCode, check_out_file, check_out_folder, fail, warn


def fit(
    scan: Annotated[
        Path,
        typer.Argument(
            exists=True,
            dir_okay=False,
            help="The naked scan: a mesh or point cloud (PLY, OBJ, STL...), metres, +Y up (millimetres/centimetres and Z-up are detected and converted with a warning).",
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            help="Body folder to write: rigged.glb, rigged.npz, fitted.ply (in the scan's own frame and units), fit.json. When the fit refuses the scan, the best attempt (fitted.ply, fit.json with the reason and the residual per vertex) is left here and the command exits 1."
        ),
    ],
) -> None:
    """Fit the body model to a naked scan (shape and joint angles, Eq. 4), rig the scan with it, measure the body."""
    from pipeline.body.fit import FitError
    from station.body import fit_scan_file
    from station.cli.progress import step_progress

    check_out_folder(out, "fit.json", "body")
    try:
        doc = fit_scan_file(scan, out, progress=step_progress())
    except FitError as e:
        fail(str(e), ExitCode.FAILED)
    except (FileExistsError, OSError) as e:
        fail(str(e), ExitCode.OUTPUT)
    r = doc["residuals"]
    typer.echo(
        f"fitted in {doc['fit_seconds']:.1f} s, rigged in {doc['rig_seconds']:.1f} s: scan to body {r['scan_to_model_mean_mm']:.1f} mm mean "
        f"({r['scan_to_model_p95_mm']:.1f} mm p95), {100 * r['model_matched']:.0f}% of the body matched"
    )
    m = doc["measurements"]
    typer.echo(
        "measurements: " + ", ".join(f"{k.removesuffix('_mm')} {v:.0f} mm" for k, v in m.items() if k.endswith("_mm"))
    )
    typer.echo(f"body written to {out}: rigged.glb, rigged.npz, fitted.ply, detailed.ply, fit.json")
    warn(doc["warnings"])


def pose(
    body_dir: Annotated[
        Path, typer.Argument(exists=True, file_okay=False, help="A body folder written by `station fit`.")
    ],
    joint: Annotated[
        list[str],
        typer.Option(help="Joint to turn (repeat with --angles for several), e.g. lowerarm_l, thigh_r, spine_02."),
    ],
    angles: Annotated[
        list[str],
        typer.Option(
            help="X,Y,Z degrees about the joint's bone axes (Y runs along the bone), one per --joint, added to the scanned pose."
        ),
    ],
    out: Annotated[Path, typer.Option(help="Posed mesh to write (PLY/OBJ/GLB by extension).")] = Path("posed.ply"),
) -> None:
    """Pose the rigged scan (joint angles on top of the scanned pose) and write the posed mesh."""
    import trimesh

    from pipeline.body.model import BodyModel
    from pipeline.body.rig import compose_pose
    from pipeline.formats.body import load_body_dir

    if len(joint) != len(angles):
        fail(f"give one --angles per --joint ({len(joint)} joints, {len(angles)} angle triples)", ExitCode.USAGE)
    check_out_file(out)
    try:
        rigged, _ = load_body_dir(body_dir)
    except (OSError, ValueError) as e:
        fail(str(e), ExitCode.FAILED)
    model = BodyModel.load()
    p = rigged.pose
    for name, a in zip(joint, angles):
        try:
            xyz = [float(x) for x in a.split(",")]
        except ValueError:
            xyz = []
        if len(xyz) != 3:
            fail(f"--angles {a!r}: expected X,Y,Z in degrees, e.g. 0,0,45", ExitCode.USAGE)
        try:
            p = compose_pose(model, p, name, xyz)
        except KeyError as e:
            fail(e.args[0], ExitCode.USAGE)
    v = rigged.posed(model, p)
    moved = np.linalg.norm(v - rigged.vertices, axis=1)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        trimesh.Trimesh(v, rigged.faces, vertex_colors=rigged.colors, process=False).export(out)
    except (OSError, ValueError) as e:  # trimesh: ValueError for an extension it cannot write
        fail(f"cannot write {out}: {e}", ExitCode.OUTPUT)
    typer.echo(
        f"posed mesh written to {out}: {int((moved > 0.005).sum())} of {len(v)} vertices moved more than 5 mm (at most {moved.max() * 1000:.0f} mm)"
    )
