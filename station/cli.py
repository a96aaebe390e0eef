"""The ``station`` command line.

Every pipeline stage is runnable alone on files from here; the station service commands join them
as they are built.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from station.exit_codes import ExitCode, device_code, epilog
from station.exit_codes import fail as _fail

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


def _warn(warnings: list[str]) -> None:
    for w in warnings:
        typer.secho(f"warning: {w}", fg=typer.colors.YELLOW, err=True)


def _bar_progress(bar):
    """A ``progress(fraction, message)`` callback (pipeline.progress) driving a typer bar of 1000 steps."""
    state = {"done": 0}

    def report(fraction: float, message: str) -> None:
        step = int(min(max(fraction, 0.0), 1.0) * 1000) - state["done"]
        if step > 0:
            bar.update(step)
            state["done"] += step

    return report


def _step_progress():
    """A ``progress(fraction, message)`` callback (pipeline.progress) that prints each step once
    to stderr: the message up to its first colon ("stage 2 (all joints)", "cutting the skirt out"),
    whenever it changes."""
    last = {"step": None}

    def report(fraction: float, message: str) -> None:
        step = message.split(":")[0]
        if step != last["step"]:
            last["step"] = step
            typer.echo(f"  {step}", err=True)

    return report


def _load_axis(path: Optional[Path]):
    """(AxisCalibration, its document) from ``--axis``, (None, None) without one; exits naming the problem."""
    if path is None:
        return None, None
    from station.calibrate import load_calibration

    try:
        return load_calibration(path)
    except ValueError as e:
        _fail(str(e), ExitCode.FAILED)


def _check_out_folder(out_dir: Path, marker: str, what: str, kind: str | None = None) -> None:
    """Refuse (OUTPUT) before any work an output folder that the final write would refuse: one that
    exists, is not empty and is not a ``what`` folder (holding ``marker``, of ``kind``); see
    :func:`pipeline.folders.staged_folder`."""
    if out_dir.exists() and not out_dir.is_dir():
        _fail(f"{out_dir} exists and is not a folder; refusing to overwrite it", ExitCode.OUTPUT)
    from pipeline.folders import check_replaceable

    try:
        check_replaceable(out_dir, marker, what, kind)
    except FileExistsError as e:
        _fail(str(e), ExitCode.OUTPUT)


def _check_out_file(path: Path) -> None:
    """Refuse (OUTPUT) an output file path that is a folder."""
    if path.is_dir():
        _fail(f"{path} is a folder; give a file name", ExitCode.OUTPUT)


def _check_camera(camera: str) -> None:
    """Refuse a ``--camera`` spec that is not one (USAGE) or a virtual subject that is not there,
    before any device is opened."""
    from station.rig import parse_camera_spec

    try:
        kind, arg, _ = parse_camera_spec(camera)
    except ValueError as e:
        _fail(str(e), ExitCode.USAGE)
    if kind == "virtual" and not Path(arg).is_dir():
        _fail(
            f"--camera {camera}: no virtual subject folder {arg} (make one with `station synth {arg}`)", ExitCode.USAGE
        )


def _check_rig_timing(turntable: str, time_scale: float) -> None:
    if time_scale <= 0:
        _fail("--time-scale must be > 0", ExitCode.USAGE)
    if turntable != "simulated" and time_scale != 1.0:
        _fail("--time-scale only applies to the simulated turntable", ExitCode.USAGE)


class Benchmark(str, Enum):
    """The benchmarks of :mod:`station.bench` (``BENCHMARKS``)."""

    body_model = "body-model"
    fusion = "fusion"
    fit = "fit"
    garments = "garments"
    api = "api"
    animate = "animate"


@app.command()
def synth(
    out_dir: Annotated[
        Path, typer.Argument(help="Folder to write the subject to (created; replaced if it holds a subject).")
    ],
    seed: Annotated[int, typer.Option(help="Seed: shape, pose, breathing, colours and folds follow from it.")] = 1,
    layers: Annotated[
        str,
        typer.Option(
            help="Garments innermost first, comma separated: tshirt, longsleeve, shorts, trousers, skirt, dress, coat. Empty = naked only."
        ),
    ] = "tshirt,trousers,coat",
    body: Annotated[
        str,
        typer.Option(
            help="random (from the PCA model), mean, or heldout:N (an anny body not in the PCA sample, N = 0..11)."
        ),
    ] = "random",
    preview: Annotated[bool, typer.Option(help="Write preview.png (front, side, back of every scan).")] = True,
) -> None:
    """Build a virtual subject (body + garment layers with exact ground truth) and write it to OUT_DIR."""
    from pipeline.synth.subject import make_subject, write_subject

    names = [s for s in (x.strip() for x in layers.split(",")) if s]
    try:
        subject = make_subject(seed, names, body=body)
        manifest = write_subject(subject, out_dir, preview=preview)
    except ValueError as e:
        _fail(str(e), ExitCode.USAGE)
    except FileExistsError as e:
        _fail(str(e), ExitCode.OUTPUT)
    except FileNotFoundError as e:
        _fail(str(e), ExitCode.FAILED)
    typer.echo(f"virtual subject, seed {seed}, body {body}: {len(manifest['scans'])} scans in {out_dir}")
    for s in manifest["scans"]:
        worn = ", ".join(s["garments"]) or "naked"
        typer.echo(f"  scan {s['layer']} ({worn}): {', '.join([s['files']['body'], *s['files']['layers']])}")
    typer.echo(f"  manifest: {out_dir / 'manifest.json'}")
    if preview:
        typer.echo(f"  preview:  {out_dir / 'preview.png'}")


@app.command()
def bench(
    name: Annotated[Benchmark, typer.Argument(help="Benchmark to run.", case_sensitive=False)],
) -> None:
    """Run a benchmark; its last output line is one JSON object of figures."""
    from station import bench as benchmarks

    benchmarks.run(name.value)


@app.command()
def capture(
    camera: Annotated[
        str, typer.Option(help="virtual:SUBJECT_DIR[:LAYER] (LAYER = garments worn, 0 = naked) or oakd[:DEVICE_ID].")
    ],
    turntable: Annotated[
        str, typer.Option(help="simulated (firmware on a pseudo-terminal) or the controller's serial PORT.")
    ],
    out: Annotated[Path, typer.Option(help="Rotation folder to write (must not exist).")],
    time_scale: Annotated[
        float, typer.Option(help="Turntable seconds per host second (simulated turntable only).")
    ] = 1.0,
    seconds: Annotated[float, typer.Option(help="Duration of the revolution on the turntable's clock.")] = 30.0,
    fps: Annotated[float, typer.Option(help="Camera frames per second (turntable clock).")] = 30.0,
    axis: Annotated[
        Optional[Path],
        typer.Option(
            exists=True,
            dir_okay=False,
            help="Axis calibration JSON (station calibrate) to record in the rotation: its camera pose where the camera does not know its own (a real camera).",
        ),
    ] = None,
) -> None:
    """Record one rotation: turn the platter once while streaming RGBD frames; write it to OUT atomically."""
    from drivers.camera.base import CameraError
    from drivers.turntable import TurntableError
    from station.capture import CaptureError, CaptureSettings, capture_rotation
    from station.rig import open_camera, open_turntable

    if time_scale <= 0 or seconds <= 0 or fps <= 0:
        _fail("--time-scale, --seconds and --fps must be > 0", ExitCode.USAGE)
    _check_rig_timing(turntable, time_scale)
    _check_camera(camera)
    if out.exists():
        _fail(f"{out} exists; a Rotation is written once, never over another", ExitCode.OUTPUT)
    settings = CaptureSettings(seconds=seconds, time_scale=time_scale)
    axis_doc = _load_axis(axis)[1]
    try:
        with open_turntable(turntable, time_scale) as (tt, sim):
            cam = open_camera(camera, tt, sim, time_scale=time_scale, fps=fps)
            with cam, typer.progressbar(length=1000, label="capturing", show_eta=False) as bar:
                state = {"done": 0}

                def progress(p: dict) -> None:
                    step = int(p["fraction"] * 1000) - state["done"]
                    if step > 0:
                        bar.update(step)
                        state["done"] += step
                    bar.label = f"{p['phase']} {p['angle_deg']:6.1f} deg, {p['frames']} frames"
                    if step <= 0:
                        bar.render_progress()  # the turn is over but frames still come: show them

                manifest = capture_rotation(
                    cam,
                    tt,
                    out,
                    settings,
                    progress=progress,
                    axis=axis_doc,
                    metadata={"camera": camera, "turntable_port": turntable},
                )
    except (CameraError, TurntableError) as e:
        _fail(str(e), device_code(e))
    except (CaptureError, FileNotFoundError) as e:
        _fail(str(e), ExitCode.FAILED)
    except ValueError as e:  # the turntable cannot make the turn in --seconds, a frame rate it refuses
        _fail(str(e), ExitCode.USAGE)
    except (FileExistsError, PermissionError) as e:
        _fail(str(e), ExitCode.OUTPUT)
    st = manifest["stats"]
    typer.echo(
        f"rotation written to {out}: {st['frames']} frames over {st['angle_span_deg']:.1f} deg in {st['duration_s']:.1f} s ({st['frames_per_second']:.1f} frames/s), {st['dropped_frames']} dropped"
    )
    _warn(manifest["warnings"])


@app.command()
def calibrate(
    camera: Annotated[
        str, typer.Option(help="oakd[:DEVICE_ID], or virtual:board (a virtual ChArUco board on the platter).")
    ],
    turntable: Annotated[str, typer.Option(help="simulated or the controller's serial PORT.")],
    out: Annotated[Path, typer.Option(help="Where to store the calibration (JSON).")] = Path(
        "data/calibration/axis.json"
    ),
    time_scale: Annotated[
        float, typer.Option(help="Turntable seconds per host second (simulated turntable only).")
    ] = 1.0,
) -> None:
    """Turntable-axis calibration: stand the ChArUco board (5x4 squares of 10 cm, DICT_4X4_50) on the platter; the station turns it and recovers the axis."""
    from drivers.camera.base import CameraError
    from drivers.turntable import TurntableError
    from station.calibrate import CalibrationError, calibrate_axis, save_calibration
    from station.rig import open_camera, open_turntable

    _check_rig_timing(turntable, time_scale)
    _check_camera(camera)
    _check_out_file(out)
    try:
        with open_turntable(turntable, time_scale) as (tt, sim):
            with open_camera(camera, tt, sim, time_scale=time_scale) as cam:
                cal = calibrate_axis(cam, tt, progress=lambda fraction, message: typer.echo(message))
                doc = save_calibration(cal, out, {"camera": camera, "turntable_port": turntable})
    except (CameraError, TurntableError) as e:
        _fail(str(e), device_code(e))
    except CalibrationError as e:
        _fail(str(e), ExitCode.FAILED)
    except ValueError as e:
        _fail(str(e), ExitCode.USAGE)
    except OSError as e:
        _fail(f"cannot write {out}: {e}", ExitCode.OUTPUT)
    typer.echo(
        f"axis (camera frame): direction {np.round(cal.direction, 4).tolist()}, platter centre {np.round(cal.centre * 1000, 1).tolist()} mm"
    )
    typer.echo(f"{cal.views} views, fit residual {cal.residual_mm:.2f} mm; stored in {out} ({doc['created']})")


@app.command()
def fuse(
    rotation_dir: Annotated[
        Path,
        typer.Argument(
            exists=True,
            file_okay=False,
            help="A Rotation (station capture) or a plain folder: intrinsics.json + angles.csv + depth/*.png (see README).",
        ),
    ],
    out: Annotated[Path, typer.Option(help="Scan PLY to write; its metadata goes beside it as .json.")],
    axis: Annotated[
        Optional[Path],
        typer.Option(
            exists=True,
            dir_okay=False,
            help="Axis calibration JSON (station calibrate): the camera pose, instead of the rotation's own or the one recorded in it at capture.",
        ),
    ] = None,
    voxel_size: Annotated[float, typer.Option(help="TSDF voxel size, metres.")] = 0.004,
    frame_step: Annotated[int, typer.Option(help="Integrate every n-th frame.")] = 2,
    icp_every: Annotated[
        int,
        typer.Option(help="Refine the motor angle by axis-constrained ICP on every n-th integrated frame (0 = off)."),
    ] = 0,
    target_vertices: Annotated[int, typer.Option(help="Decimate the mesh to about this many vertices.")] = 60000,
) -> None:
    """Fuse one rotation into a clean, coloured Scan mesh (PLY + JSON metadata)."""
    import dataclasses as _dc

    from pipeline.fusion import FusionSettings, fuse_rotation, write_scan
    from pipeline.rotation import RotationError, read_rotation

    if voxel_size <= 0 or frame_step < 1 or icp_every < 0 or target_vertices < 1:
        _fail("--voxel-size must be > 0, --frame-step >= 1, --icp-every >= 0, --target-vertices >= 1", ExitCode.USAGE)
    _check_out_file(out)
    cal = _load_axis(axis)[0]
    settings = _dc.replace(
        FusionSettings(),
        voxel_size=voxel_size,
        frame_step=frame_step,
        icp_every=icp_every,
        target_vertices=target_vertices,
    )
    try:
        rotation = read_rotation(rotation_dir, axis=cal)
        with typer.progressbar(length=1000, label="fusing", show_eta=False) as bar:
            scan = fuse_rotation(rotation, settings, progress=_bar_progress(bar))
    except (RotationError, ValueError) as e:
        _fail(str(e), ExitCode.FAILED)
    try:
        meta = write_scan(scan, out, {"rotation": str(rotation_dir), "camera_pose": rotation.pose_source})
    except OSError as e:
        _fail(f"cannot write {out}: {e}", ExitCode.OUTPUT)
    drift = meta["loop_drift_deg"]
    typer.echo(
        f"scan written to {out} ({meta['vertices']} vertices, {meta['frames_integrated']} frames fused, loop drift {'n/a' if drift is None else f'{drift:.3f} deg'})"
    )
    _warn(meta["warnings"])


@app.command()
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

    _check_out_folder(out, "fit.json", "body")
    try:
        doc = fit_scan_file(scan, out, progress=_step_progress())
    except FitError as e:
        _fail(str(e), ExitCode.FAILED)
    except (FileExistsError, OSError) as e:
        _fail(str(e), ExitCode.OUTPUT)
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
    _warn(doc["warnings"])


@app.command()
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
    from station.body import load_body_dir

    if len(joint) != len(angles):
        _fail(f"give one --angles per --joint ({len(joint)} joints, {len(angles)} angle triples)", ExitCode.USAGE)
    _check_out_file(out)
    try:
        rigged, _ = load_body_dir(body_dir)
    except (OSError, ValueError) as e:
        _fail(str(e), ExitCode.FAILED)
    model = BodyModel.load()
    p = rigged.pose
    for name, a in zip(joint, angles):
        try:
            xyz = [float(x) for x in a.split(",")]
        except ValueError:
            xyz = []
        if len(xyz) != 3:
            _fail(f"--angles {a!r}: expected X,Y,Z in degrees, e.g. 0,0,45", ExitCode.USAGE)
        try:
            p = compose_pose(model, p, name, xyz)
        except KeyError as e:
            _fail(e.args[0], ExitCode.USAGE)
    v = rigged.posed(model, p)
    moved = np.linalg.norm(v - rigged.vertices, axis=1)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        trimesh.Trimesh(v, rigged.faces, vertex_colors=rigged.colors, process=False).export(out)
    except (OSError, ValueError) as e:  # trimesh: ValueError for an extension it cannot write
        _fail(f"cannot write {out}: {e}", ExitCode.OUTPUT)
    typer.echo(
        f"posed mesh written to {out}: {int((moved > 0.005).sum())} of {len(v)} vertices moved more than 5 mm (at most {moved.max() * 1000:.0f} mm)"
    )


@app.command()
def devices(
    port: Annotated[
        Optional[list[str]],
        typer.Option("--port", help="Also ask this serial port or pty for a GRBL controller (repeatable)."),
    ] = None,
) -> None:
    """List attached cameras and turntable controllers (USB serial ports asked for a GRBL banner: firmware and platter settings), and what is missing with the fix."""
    from drivers.discovery import discover

    findings = discover(port or [])
    for f in findings:
        typer.echo(f.line())
    try:
        from drivers.camera.oakd import available_devices

        for d in available_devices():
            typer.echo(f"depthai  camera    {d['name']} id {d['device_id']} ({d['state']}, {d['protocol']})")
    except Exception as e:  # depthai not usable here: the USB listing above still stands
        typer.echo(f"depthai unavailable: {e}")


@app.command("turntable-sim")
def turntable_sim(
    link: Annotated[Path, typer.Option(help="Stable symlink to create for the simulated serial port.")],
    time_scale: Annotated[float, typer.Option(help="Simulated seconds per host second (10 = ten times faster).")] = 1.0,
    factory: Annotated[
        bool,
        typer.Option(
            help="Boot with GRBL 1.1h's own defaults ($110=500 deg/min, $120=10 deg/s^2, homing off), as a new controller comes (see `station turntable configure`)."
        ),
    ] = False,
) -> None:
    """Run the simulated GRBL turntable firmware on a pseudo-terminal until stopped (Ctrl-C)."""
    from drivers.turntable.simulator import main as run_simulator

    if time_scale <= 0:
        _fail("--time-scale must be > 0", ExitCode.USAGE)
    run_simulator(str(link), time_scale, factory=factory)


# Command modules of their own.
from station.animate_cmd import animate, character, export  # noqa: E402
from station.demo_cmd import demo  # noqa: E402
from station.garments_cmd import dress, extract  # noqa: E402
from station.mocap_cmd import mocap  # noqa: E402
from station.service_cmd import register as register_service  # noqa: E402
from station.turntable_cmd import app as turntable_app  # noqa: E402

app.command(name="extract")(extract)
app.command(name="dress")(dress)
app.command(name="demo")(demo)
app.command(name="mocap")(mocap)
app.command(name="animate")(animate)
app.command(name="export")(export)
app.command(name="character")(character)
register_service(app)  # serve, worker, config, db-upgrade, token create|list|revoke
app.add_typer(turntable_app)  # turntable configure


def main(argv: Optional[list[str]] = None) -> None:
    app(argv)


if __name__ == "__main__":
    main()
