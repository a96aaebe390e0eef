"""``station synth``, ``station capture``, ``station calibrate``, ``station fuse``: a virtual subject,
one rotation recorded on the turntable, the turntable-axis calibration, and a rotation fused into a
scan mesh."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from station.cli.errors import ExitCode, check_out_file, device_code, fail, warn
from station.cli.progress import bar_progress


def _load_axis(path: Optional[Path]):
    """(AxisCalibration, its document) from ``--axis``, (None, None) without one; exits naming the problem."""
    if path is None:
        return None, None
    from station.calibrate import load_calibration

    try:
        return load_calibration(path)
    except ValueError as e:
        fail(str(e), ExitCode.FAILED)


def _check_camera(camera: str) -> None:
    """Refuse a ``--camera`` spec that is not one (USAGE) or a virtual subject that is not there,
    before any device is opened."""
    from station.rig import parse_camera_spec

    try:
        kind, arg, _ = parse_camera_spec(camera)
    except ValueError as e:
        fail(str(e), ExitCode.USAGE)
    if kind == "virtual" and not Path(arg).is_dir():
        fail(
            f"--camera {camera}: no virtual subject folder {arg} (make one with `station synth {arg}`)", ExitCode.USAGE
        )


def _check_rig_timing(turntable: str, time_scale: float) -> None:
    if time_scale <= 0:
        fail("--time-scale must be > 0", ExitCode.USAGE)
    if turntable != "simulated" and time_scale != 1.0:
        fail("--time-scale only applies to the simulated turntable", ExitCode.USAGE)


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
        fail(str(e), ExitCode.USAGE)
    except FileExistsError as e:
        fail(str(e), ExitCode.OUTPUT)
    except FileNotFoundError as e:
        fail(str(e), ExitCode.FAILED)
    typer.echo(f"virtual subject, seed {seed}, body {body}: {len(manifest['scans'])} scans in {out_dir}")
    for s in manifest["scans"]:
        worn = ", ".join(s["garments"]) or "naked"
        typer.echo(f"  scan {s['layer']} ({worn}): {', '.join([s['files']['body'], *s['files']['layers']])}")
    typer.echo(f"  manifest: {out_dir / 'manifest.json'}")
    if preview:
        typer.echo(f"  preview:  {out_dir / 'preview.png'}")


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
        fail("--time-scale, --seconds and --fps must be > 0", ExitCode.USAGE)
    _check_rig_timing(turntable, time_scale)
    _check_camera(camera)
    if out.exists():
        fail(f"{out} exists; a Rotation is written once, never over another", ExitCode.OUTPUT)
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
        fail(str(e), device_code(e))
    except (CaptureError, FileNotFoundError) as e:
        fail(str(e), ExitCode.FAILED)
    except ValueError as e:  # the turntable cannot make the turn in --seconds, a frame rate it refuses
        fail(str(e), ExitCode.USAGE)
    except (FileExistsError, PermissionError) as e:
        fail(str(e), ExitCode.OUTPUT)
    st = manifest["stats"]
    typer.echo(
        f"rotation written to {out}: {st['frames']} frames over {st['angle_span_deg']:.1f} deg in {st['duration_s']:.1f} s ({st['frames_per_second']:.1f} frames/s), {st['dropped_frames']} dropped"
    )
    warn(manifest["warnings"])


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
    check_out_file(out)
    try:
        with open_turntable(turntable, time_scale) as (tt, sim):
            with open_camera(camera, tt, sim, time_scale=time_scale) as cam:
                cal = calibrate_axis(cam, tt, progress=lambda fraction, message: typer.echo(message))
                doc = save_calibration(cal, out, {"camera": camera, "turntable_port": turntable})
    except (CameraError, TurntableError) as e:
        fail(str(e), device_code(e))
    except CalibrationError as e:
        fail(str(e), ExitCode.FAILED)
    except ValueError as e:
        fail(str(e), ExitCode.USAGE)
    except OSError as e:
        fail(f"cannot write {out}: {e}", ExitCode.OUTPUT)
    typer.echo(
        f"axis (camera frame): direction {np.round(cal.direction, 4).tolist()}, platter centre {np.round(cal.centre * 1000, 1).tolist()} mm"
    )
    typer.echo(f"{cal.views} views, fit residual {cal.residual_mm:.2f} mm; stored in {out} ({doc['created']})")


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
    from pipeline.formats.rotation import RotationError, read_rotation

    if voxel_size <= 0 or frame_step < 1 or icp_every < 0 or target_vertices < 1:
        fail("--voxel-size must be > 0, --frame-step >= 1, --icp-every >= 0, --target-vertices >= 1", ExitCode.USAGE)
    check_out_file(out)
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
            scan = fuse_rotation(rotation, settings, progress=bar_progress(bar))
    except (RotationError, ValueError) as e:
        fail(str(e), ExitCode.FAILED)
    try:
        meta = write_scan(scan, out, {"rotation": str(rotation_dir), "camera_pose": rotation.pose_source})
    except OSError as e:
        fail(f"cannot write {out}: {e}", ExitCode.OUTPUT)
    drift = meta["loop_drift_deg"]
    typer.echo(
        f"scan written to {out} ({meta['vertices']} vertices, {meta['frames_integrated']} frames fused, loop drift {'n/a' if drift is None else f'{drift:.3f} deg'})"
    )
    warn(meta["warnings"])
