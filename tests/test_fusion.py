"""Fusion of a rotation into a Scan, against the virtual subject's ground truth.

The rotations here are rendered straight from the virtual camera model into the plain folder
format (intrinsics.json + angles.csv + depth PNGs, as another tool would write it), with the motor
angle off by a realistic 0.05 degree noise; `station capture` itself is tested in test_capture.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera.virtual import StereoNoise, default_rig
from pipeline.fusion import FusionSettings, fuse_rotation
from pipeline.formats.rotation import RotationError, read_rotation
from pipeline.scan_accuracy import scan_accuracy, visible_samples
from pipeline.synth.subject import make_subject, read_scan, write_subject
from station.rig import subject_scene

FRAMES = 360  # one per degree


def _render_plain_rotation(subject_dir: Path, layer: int, out: Path, frames: int = FRAMES, seed: int = 0) -> None:
    K, pose = default_rig("portrait")
    scene = subject_scene(subject_dir, layer)
    rng = np.random.default_rng(seed)
    (out / "depth").mkdir(parents=True)
    (out / "color").mkdir()
    rows = []
    for i, a in enumerate(np.linspace(0.0, 360.0, frames, endpoint=False)):
        depth, color = scene.render(K, pose, a, StereoNoise(), rng)
        cv2.imwrite(str(out / "depth" / f"{i:05d}.png"), depth)
        cv2.imwrite(str(out / "color" / f"{i:05d}.jpg"), color[:, :, ::-1])
        rows.append(f"depth/{i:05d}.png,{a + rng.normal(0, 0.05):.4f}")
    (out / "angles.csv").write_text("# file,angle_deg\n" + "\n".join(rows) + "\n")
    (out / "intrinsics.json").write_text(json.dumps({**K.to_dict(), "camera_to_turntable": pose.tolist()}))


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    d = tmp_path_factory.mktemp("fusion") / "subject"
    write_subject(make_subject(1, ["tshirt", "trousers", "coat"]), d, preview=False)
    return d


@pytest.fixture(scope="module")
def naked_rotation(subject, tmp_path_factory):
    out = tmp_path_factory.mktemp("rot") / "naked"
    _render_plain_rotation(subject, 0, out)
    return out


def _accuracy(scan, subject, layer, rotation):
    truth = [(np.asarray(m.vertices), np.asarray(m.faces)) for m in read_scan(subject, layer).meshes]
    vis = visible_samples(
        truth, rotation.K, rotation.width, rotation.height, rotation.camera_to_turntable, np.arange(0, 360, 15)
    )
    return scan_accuracy(scan.vertices, scan.faces, truth, vis)


def _colour_agreement(vertices: np.ndarray, colors: np.ndarray, subject, layer: int) -> float:
    """The share of scan vertices whose colour is that of the true surface they lie on: the
    albedo (skin or a garment's colour) of the nearest true mesh is the nearest, by chromaticity,
    to the vertex's colour.  Shading only scales the albedo, so chromaticity survives it."""
    import open3d as o3d

    meshes = read_scan(subject, layer).meshes
    albedo = np.array([np.asarray(m.visual.vertex_colors[0, :3], dtype=np.float64) for m in meshes])
    dist = []
    for m in meshes:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(m.vertices, np.float32)), o3d.core.Tensor(np.asarray(m.faces, np.uint32))
        )
        dist.append(scene.compute_distance(o3d.core.Tensor(np.asarray(vertices, np.float32))).numpy())
    on = np.argmin(np.stack(dist, 1), axis=1)

    def chroma(rgb):
        rgb = np.asarray(rgb, dtype=np.float64)
        return rgb / np.maximum(rgb.sum(1, keepdims=True), 1e-9)

    looks = np.argmin(np.linalg.norm(chroma(colors)[:, None, :] - chroma(albedo)[None], axis=2), axis=1)
    if len(meshes) == 1:  # nothing to mistake it for: within 0.03 of the skin's chromaticity
        return float(np.mean(np.linalg.norm(chroma(colors) - chroma(albedo), axis=1) < 0.03))
    return float(np.mean(looks == on))


def test_station_fuse_naked_subject_meets_the_accuracy(subject, naked_rotation, tmp_path):
    """`station fuse` on a plain folder: mean distance to the true surface <= 2 mm, 95th
    percentile <= 5 mm, most of the visible surface covered, the loop closes."""
    out = tmp_path / "scan.ply"
    r = subprocess.run(
        [sys.executable, "-m", "station.cli", "fuse", str(naked_rotation), "--out", str(out), "--frame-step", "1"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["frames_integrated"] == FRAMES and abs(meta["loop_drift_deg"]) <= 0.5
    import trimesh

    mesh = trimesh.load(out, process=False)
    from pipeline.fusion import Scan

    scan = Scan(
        np.asarray(mesh.vertices),
        np.asarray(mesh.faces),
        np.zeros((len(mesh.vertices), 3)),
        np.zeros((len(mesh.vertices), 3), np.uint8),
        meta,
    )
    acc = _accuracy(scan, subject, 0, read_rotation(naked_rotation))
    print(acc)
    assert acc["mean_error_mm"] <= 2.0
    assert acc["p95_error_mm"] <= 5.0
    assert acc["completeness"] >= 0.95  # the 98% target is reported by `station bench fusion`
    # colour came through: the skin's, on nearly every vertex (the hole filling once handed back
    # colours from freed memory; a grey default or garbage fails this)
    assert _colour_agreement(mesh.vertices, np.asarray(mesh.visual.vertex_colors)[:, :3], subject, 0) >= 0.95


def test_three_layers_meet_the_accuracy(subject, tmp_path):
    """The subject wearing a t-shirt, trousers and a coat: the scan follows the outer surface."""
    out = tmp_path / "dressed"
    _render_plain_rotation(subject, 3, out, seed=1)
    rotation = read_rotation(out)
    scan = fuse_rotation(rotation, FusionSettings(frame_step=1))
    acc = _accuracy(scan, subject, 3, rotation)
    print(acc)
    assert acc["mean_error_mm"] <= 2.0 and acc["p95_error_mm"] <= 5.0 and acc["completeness"] >= 0.95
    # each garment's own colour where it is outermost (hems blur a few vertices either way)
    assert _colour_agreement(scan.vertices, scan.colors, subject, 3) >= 0.95


def _copy_rotation(src: Path, dst: Path, keep=lambda i, row: True, edit=lambda i, row: row) -> Path:
    dst.mkdir()
    shutil.copy(src / "intrinsics.json", dst)
    (dst / "depth").symlink_to(src / "depth")
    (dst / "color").symlink_to(src / "color")
    rows = [r for r in (src / "angles.csv").read_text().splitlines() if r and not r.startswith("#")]
    kept = [edit(i, r) for i, r in enumerate(rows) if keep(i, r)]
    (dst / "angles.csv").write_text("\n".join(kept) + "\n")
    return dst


def test_dropped_frames_and_a_pause_still_fuse(subject, naked_rotation, tmp_path):
    """A rotation with a third of its frames dropped, and one whose platter paused for 30 frames
    (the same view repeated, as a stall that recovered would give), both fuse accurately."""
    dropped = _copy_rotation(naked_rotation, tmp_path / "dropped", keep=lambda i, r: i % 3 != 1)
    rows = [r for r in (naked_rotation / "angles.csv").read_text().splitlines() if r and not r.startswith("#")]
    paused = _copy_rotation(naked_rotation, tmp_path / "paused")
    pause = [f"{rows[100].split(',')[0]},{rows[100].split(',')[1]}"] * 30
    (paused / "angles.csv").write_text("\n".join(rows[:100] + pause + rows[100:]) + "\n")
    for folder in (dropped, paused):
        rotation = read_rotation(folder)
        scan = fuse_rotation(rotation, FusionSettings(frame_step=2))
        acc = _accuracy(scan, subject, 0, rotation)
        assert acc["mean_error_mm"] <= 2.0 and acc["p95_error_mm"] <= 5.0, (folder.name, acc)


def test_corrupt_or_empty_depth_is_refused_and_nothing_is_written(naked_rotation, tmp_path):
    """An empty depth file and a corrupt one: `station fuse` names the file and writes no scan."""
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(naked_rotation / "intrinsics.json", bad)
    shutil.copy(naked_rotation / "angles.csv", bad)
    shutil.copytree(naked_rotation / "depth", bad / "depth")
    (bad / "depth" / "00040.png").write_bytes(b"")
    out = tmp_path / "scan.ply"
    r = subprocess.run(
        [sys.executable, "-m", "station.cli", "fuse", str(bad), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 1 and "00040.png" in r.stderr and "empty" in r.stderr
    assert not out.exists() and not list(tmp_path.glob(".scan*"))
    (bad / "depth" / "00040.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    r = subprocess.run(
        [sys.executable, "-m", "station.cli", "fuse", str(bad), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 1 and "not a readable image" in r.stderr
    assert not out.exists()


def test_malformed_rotation_folders_are_refused(naked_rotation, tmp_path):
    with pytest.raises(RotationError, match="neither a Rotation"):
        read_rotation(tmp_path)
    back = _copy_rotation(
        naked_rotation, tmp_path / "back", edit=lambda i, r: r if i != 50 else r.split(",")[0] + ",3.0"
    )
    with pytest.raises(RotationError, match="must increase"):
        read_rotation(back)
    nopose = _copy_rotation(naked_rotation, tmp_path / "nopose")
    intr = json.loads((nopose / "intrinsics.json").read_text())
    del intr["camera_to_turntable"]
    (nopose / "intrinsics.json").write_text(json.dumps(intr))
    with pytest.raises(RotationError, match="station calibrate"):
        read_rotation(nopose)


def test_subject_partly_outside_the_crop_is_warned(naked_rotation):
    """A capture cylinder narrower than the subject's arm span: fused, with a warning."""
    rotation = read_rotation(naked_rotation)
    scan = fuse_rotation(rotation, FusionSettings(frame_step=4, crop_radius=0.35))
    assert any("capture cylinder" in w for w in scan.meta["warnings"])
    assert np.hypot(scan.vertices[:, 0], scan.vertices[:, 2]).max() < 0.35 + 0.05


def test_reangle_reintegrates_with_the_final_angles(naked_rotation):
    """Frames added with angles 1 degree off, then given their true angles: the Scan is the one
    fused with the true angles from the start (and a change under the tolerance integrates nothing again)."""
    from pipeline.fusion import Fusion

    rotation = read_rotation(naked_rotation)
    s = FusionSettings(voxel_size=0.006, frame_step=3, target_vertices=15000)
    frames = list(rotation.frames())
    true = np.array([f.angle_deg for f in frames])
    right, wrong = (
        Fusion(rotation.K, rotation.width, rotation.height, rotation.camera_to_turntable, s) for _ in range(2)
    )
    for f in frames:
        right.add(f.depth, f.color, f.angle_deg)
        wrong.add(f.depth, f.color, f.angle_deg + 1.0)
    assert wrong.reangle(true) == pytest.approx(1.0)
    assert wrong.reangle(true + 0.01) == pytest.approx(0.01)  # under 0.02 degree: kept as integrated
    a, b = right.finish(), wrong.finish()
    assert abs(len(a.vertices) - len(b.vertices)) <= 0.01 * len(a.vertices)
    import scipy.spatial

    d = scipy.spatial.cKDTree(a.vertices).query(b.vertices)[0]
    assert np.mean(d) < 2e-4, np.mean(d)  # metres
    with pytest.raises(ValueError, match="angles for"):
        right.reangle(true[:-1])


def _capture_fused_live(subject: Path, tmp_path: Path, settings: FusionSettings, seconds: float, preview_every: float):
    """A rotation of the naked subject captured through the simulated turntable (time scale 20)
    and the virtual camera (5 frames/s) with a LiveFusion attached; returns (live, manifest)."""
    from station.capture import CaptureSettings, capture_rotation
    from station.live_fusion import LiveFusion
    from station.rig import open_camera, open_turntable

    with open_turntable("simulated", 20.0) as (tt, sim):
        with open_camera(f"virtual:{subject}:0", tt, sim, time_scale=20.0, fps=5.0) as cam:
            K = cam.intrinsics
            live = LiveFusion(
                tmp_path / "spool", K.matrix, K.width, K.height, cam.extrinsics, settings, preview_every=preview_every
            )
            manifest = capture_rotation(
                cam,
                tt,
                tmp_path / "rotation",
                CaptureSettings(seconds=seconds, time_scale=20.0),
                on_frame=live.on_frame,
            )
    return live, manifest


def test_live_fusion_during_a_capture_gives_the_scan_of_the_stored_rotation(subject, tmp_path):
    """Capture through the simulated turntable and virtual camera with the live fusion attached:
    frames are fused while the platter turns, the provisional angles agree with the manifest's,
    and the Scan matches fusing the stored Rotation afterwards; the spool is gone and the
    fusion process has ended."""
    import scipy.spatial
    import trimesh

    s = FusionSettings(voxel_size=0.006, frame_step=1, target_vertices=15000)
    live, manifest = _capture_fused_live(subject, tmp_path, s, seconds=12.0, preview_every=0.5)
    preview = live.preview()
    meta, faces = live.finish(manifest, tmp_path / "scan.ply", {"note": "live"})
    assert not (tmp_path / "spool").exists() and not live._proc.is_alive()
    assert meta["note"] == "live" and meta["frames_seen"] == len(manifest["frames"])
    assert meta["live"]["frames_fused_during_turn"] > 0 and meta["live"]["provisional_angle_error_max_deg"] < 0.02, (
        meta["live"]
    )
    assert preview is None or (len(preview[1]) > 0 and preview[2].max() < len(preview[1]))
    offline = fuse_rotation(read_rotation(tmp_path / "rotation"), s)
    scan = trimesh.load(tmp_path / "scan.ply", process=False)
    assert abs(len(scan.vertices) - len(offline.vertices)) <= 0.01 * len(offline.vertices) and faces == len(scan.faces)
    d = scipy.spatial.cKDTree(offline.vertices).query(np.asarray(scan.vertices))[0]
    assert np.mean(d) < 1e-4, np.mean(d)  # metres: the same frames, the same angles


def test_live_fusion_refuses_frames_that_are_not_the_rotations(subject, tmp_path):
    """A manifest whose frames the live fusion did not see (another capture's) is refused, not fused."""
    from station.live_fusion import LiveFusionError

    live, manifest = _capture_fused_live(
        subject,
        tmp_path,
        FusionSettings(voxel_size=0.008, frame_step=1, target_vertices=5000),
        seconds=10.0,
        preview_every=0,
    )
    shifted = {**manifest, "frames": [{**f, "t": f["t"] + 0.5} for f in manifest["frames"]]}
    with pytest.raises(LiveFusionError, match="not the rotation's"):
        live.finish(shifted, tmp_path / "scan.ply")
    assert not (tmp_path / "scan.ply").exists() and not (tmp_path / "spool").exists()
