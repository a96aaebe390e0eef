"""One layer of a virtual subject through the station's real path: simulated turntable, virtual
camera, capture to a Rotation on disk, fusion into a Scan.  For benchmarks, tests and the demo."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pipeline.fusion import FusionSettings, Scan, fuse_rotation
from pipeline.formats.rotation import read_rotation
from station.capture import CaptureSettings, capture_rotation
from station.rig import open_camera, open_turntable

# What the demo uses: a 30 s turn at 10 frames/s, ten times faster than real time, 4 mm voxels.
DEMO_FUSION = dataclasses.replace(FusionSettings(), voxel_size=0.004, frame_step=1, icp_every=0, target_vertices=60000)


def capture_and_fuse(
    subject_dir: str | Path,
    layer: int,
    rotation_dir: str | Path,
    time_scale: float = 10.0,
    fps: float = 10.0,
    seconds: float = 30.0,
    fusion: FusionSettings = DEMO_FUSION,
) -> Scan:
    """Scan layer ``layer`` of the subject in ``subject_dir``: write the Rotation to ``rotation_dir``
    (which must not exist) and return its fused Scan (turntable frame, metres)."""
    with open_turntable("simulated", time_scale) as (tt, sim):
        with open_camera(f"virtual:{subject_dir}:{layer}", tt, sim, time_scale=time_scale, fps=fps) as cam:
            capture_rotation(cam, tt, Path(rotation_dir), CaptureSettings(seconds=seconds, time_scale=time_scale))
    return fuse_rotation(read_rotation(rotation_dir), fusion)
