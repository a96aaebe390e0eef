"""The Rotation format (pipeline.formats.rotation): where a rotation's camera pose comes from, the direction
of that transform, and frame files that must stay inside their folder.

The calibrated path of a real booth, end to end: the axis is calibrated with the virtual ChArUco
board (`station calibrate`), a subject is captured (`station capture`), the rotation's own pose is
removed (``camera_to_turntable: null``, as an OAK-D capture has it) and it is fused through the
calibration, from the CLI (``--axis``) and through the service (an upload to a station whose
calibration is active).  Each is checked against the subject's true surface beside the same
rotation fused with the rig's true pose.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from drivers.camera.virtual import default_rig
from pipeline.calibration import AxisCalibration
from pipeline.formats.calibration import calibration_document, calibration_from_document
from pipeline.formats.rotation import RotationError, read_rotation, rotation_manifest, write_rotation_manifest
from pipeline.scan_accuracy import scan_accuracy, visible_samples
from pipeline.synth.subject import make_subject, read_scan, write_subject

# The CLI's fusion defaults, which the service below is given too, so that both fuse alike.
FUSION = {"fusion_voxel_size": 0.004, "fusion_frame_step": 2, "fusion_target_vertices": 60000, "fusion_icp_every": 0}


def _station(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "station.cli", *args], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"station {' '.join(args)}:\n{r.stdout[-1500:]}\n{r.stderr[-3000:]}"
    return r


def _rig_calibration() -> AxisCalibration:
    """The virtual rig's exact axis, in the calibration's own terms (camera frame)."""
    _, T_tc = default_rig()
    T_ct = np.linalg.inv(T_tc)
    return AxisCalibration(
        direction=T_ct[:3, :3] @ [0.0, 1.0, 0.0],
        centre=T_ct[:3, 3],
        residual_mm=0.0,
        views=3,
        angles_deg=[0.0, 10.0, 20.0],
    )


def _tiny_rotation(folder: Path, **manifest_fields) -> Path:
    """A manifest with 12 frame entries (the files need not exist to read the manifest)."""
    K, pose = default_rig()
    fields = {"camera_to_turntable": pose, "axis": None} | manifest_fields
    frames = [
        {"index": i, "t": i / 30, "angle_deg": 30.0 * i, "depth": f"depth/{i:06d}.png", "color": f"color/{i:06d}.jpg"}
        for i in range(12)
    ]
    m = rotation_manifest(
        intrinsics=K.to_dict(),
        created="2026-01-01T00:00:00+00:00",
        turntable={},
        stats={},
        warnings=[],
        frames=frames,
        **fields,
    )
    folder.mkdir(parents=True)
    write_rotation_manifest(folder, m)
    return folder


def test_the_calibrations_matrix_is_the_camera_pose_in_the_turntable_frame():
    """AxisCalibration.camera_to_turntable() of the rig's exact axis is the rig's own pose
    (T_turntable_camera, translation = the camera's position (0, 1.0, 1.7) m), not its inverse."""
    _, T_tc = default_rig()
    T = _rig_calibration().camera_to_turntable()
    assert np.allclose(T, T_tc, atol=1e-9)
    assert np.allclose(T[:3, 3], [0.0, 1.0, 1.7], atol=1e-9)


def test_the_pose_comes_from_the_manifest_then_the_recorded_calibration(tmp_path):
    """Tried: a manifest with its own pose; with none but the calibration it was captured with;
    with neither; with a given calibration overriding both; with a broken recorded one."""
    cal = _rig_calibration()
    doc = calibration_document(cal, "2026-01-01T00:00:00+00:00")
    own = read_rotation(_tiny_rotation(tmp_path / "own"))
    assert own.pose_source == "manifest" and np.allclose(own.camera_to_turntable, default_rig()[1])

    recorded = read_rotation(_tiny_rotation(tmp_path / "recorded", camera_to_turntable=None, axis=doc))
    assert recorded.pose_source == "recorded calibration"
    assert np.allclose(recorded.camera_to_turntable, cal.camera_to_turntable())

    with pytest.raises(RotationError, match="no camera_to_turntable pose and no axis calibration.*station calibrate"):
        read_rotation(_tiny_rotation(tmp_path / "none", camera_to_turntable=None))

    other = AxisCalibration(cal.direction, cal.centre + [0.01, 0.0, 0.0], 0.5, 4, [0.0, 5.0, 10.0, 15.0])
    given = read_rotation(tmp_path / "own", axis=other)
    assert given.pose_source == "given calibration" and np.allclose(
        given.camera_to_turntable, other.camera_to_turntable()
    )

    folder = _tiny_rotation(tmp_path / "broken", camera_to_turntable=None, axis=doc)
    m = json.loads((folder / "manifest.json").read_text())
    m["axis"]["centre_m"] = [0.0, "NaN", 1.7]
    (folder / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(RotationError, match="recorded in it is unusable"):
        read_rotation(folder)


def test_a_pose_that_is_not_rigid_or_a_bad_calibration_is_refused(tmp_path):
    K, pose = default_rig()
    skewed = pose.copy()
    skewed[:3, :3] *= 1.5
    with pytest.raises(ValueError, match="rigid"):
        rotation_manifest(
            intrinsics=K.to_dict(),
            camera_to_turntable=skewed,
            axis=None,
            created="x",
            turntable={},
            stats={},
            warnings=[],
            frames=[],
        )
    doc = calibration_document(_rig_calibration(), "x")
    for broken, why in (({**doc, "kind": "layerscan.rotation"}, "not an axis calibration"), ({**doc, "direction": [0, 0, 0]}, "must not be zero"),
                        ({k: v for k, v in doc.items() if k != "centre_m"}, "lacks 'centre_m'"), ({**doc, "residual_mm": float("inf")}, "finite")):  # fmt: skip
        with pytest.raises(ValueError, match=why):
            calibration_from_document(broken)


@pytest.mark.parametrize("name", ["/etc/passwd", "../other/depth/000001.png", "depth/../../x.png", "", 7])
def test_frame_files_must_stay_inside_the_rotation(tmp_path, name):
    """A manifest (an upload, say) naming a frame file elsewhere is refused before any file is
    opened, without saying whether it exists: an absolute path, a way up, an empty name, a number."""
    folder = _tiny_rotation(tmp_path / "r")
    m = json.loads((folder / "manifest.json").read_text())
    m["frames"][3]["depth"] = name
    (folder / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(RotationError, match="malformed frame entry 3") as e:
        read_rotation(folder)
    assert "No such file" not in str(e.value) and "exist" not in str(e.value)


# --- the calibrated booth, end to end -------------------------------------------------------------


@pytest.fixture(scope="module")
def calibrated_capture(tmp_path_factory):
    """(folder, calibration JSON, the captured rotation, its pose-less copy)."""
    d = tmp_path_factory.mktemp("calibrated")
    write_subject(make_subject(5, []), d / "subject", preview=False)
    _station(
        "calibrate",
        "--camera",
        "virtual:board",
        "--turntable",
        "simulated",
        "--time-scale",
        "10",
        "--out",
        str(d / "axis.json"),
    )
    _station(
        "capture",
        "--camera",
        f"virtual:{d / 'subject'}:0",
        "--turntable",
        "simulated",
        "--time-scale",
        "3",
        "--fps",
        "10",
        "--out",
        str(d / "rot"),
    )
    nopose = d / "nopose"
    shutil.copytree(d / "rot", nopose, copy_function=os.link)
    m = json.loads((nopose / "manifest.json").read_text())
    m["camera_to_turntable"] = None
    (nopose / "manifest.json").unlink()  # a hard link to the original's: write a new file
    (nopose / "manifest.json").write_text(json.dumps(m))
    return d, d / "axis.json", d / "rot", nopose


def _error_mm(mesh_path: Path, subject: Path, rotation: Path) -> float:
    """Mean distance (mm) of the scan to the subject's true surface, two-way as scan_accuracy has it."""
    rot = read_rotation(rotation)
    truth = [(np.asarray(m.vertices), np.asarray(m.faces)) for m in read_scan(subject, 0).meshes]
    vis = visible_samples(truth, rot.K, rot.width, rot.height, rot.camera_to_turntable, np.arange(0, 360, 15))
    m = trimesh.load(mesh_path, process=False)
    acc = scan_accuracy(np.asarray(m.vertices), np.asarray(m.faces), truth, vis)
    assert acc["completeness"] > 0.97, acc
    return acc["mean_error_mm"]


@pytest.fixture(scope="module")
def true_pose_error(calibrated_capture):
    d, _, rot, _ = calibrated_capture
    _station("fuse", str(rot), "--out", str(d / "true.ply"))
    return _error_mm(d / "true.ply", d / "subject", rot)


def test_the_cli_fuses_a_rotation_without_its_pose_through_the_calibration(calibrated_capture, true_pose_error):
    """`station fuse --axis`: within 0.2 mm (mean) of the same rotation fused with the true pose
    (it was 85 mm with the calibration's matrix inverted); without --axis it is refused, naming
    the fix; with the calibration recorded at capture (`station capture --axis`) it needs none."""
    d, axis, rot, nopose = calibrated_capture
    refused = subprocess.run(
        [sys.executable, "-m", "station.cli", "fuse", str(nopose), "--out", str(d / "x.ply")],
        capture_output=True,
        text=True,
    )
    assert refused.returncode == 1 and "station calibrate" in refused.stderr and not (d / "x.ply").exists()
    _station("fuse", str(nopose), "--axis", str(axis), "--out", str(d / "cal.ply"))
    assert json.loads((d / "cal.json").read_text())["camera_pose"] == "given calibration"
    err = _error_mm(d / "cal.ply", d / "subject", rot)
    print(f"mean error: true pose {true_pose_error:.3f} mm, through the calibration {err:.3f} mm")
    assert true_pose_error < 2.0 and abs(err - true_pose_error) <= 0.2

    doc = json.loads(axis.read_text())
    assert np.allclose(
        read_rotation(nopose, axis=calibration_from_document(doc)).camera_to_turntable,
        np.asarray(doc["camera_to_turntable"]),
    )


def test_the_service_fuses_an_upload_without_its_pose_through_the_active_calibration(
    calibrated_capture, true_pose_error, tmp_path
):
    """A pose-less rotation uploaded to a station without a calibration: 422 naming the fix; after
    the calibration is uploaded and active: accepted, and its scan within 0.2 mm (mean) of the
    true-pose fusion."""
    from station.bench.harness import FAST, serve_for_tests, wait_for

    d, axis, rot, nopose = calibrated_capture
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        for p in sorted(nopose.rglob("*")):
            if p.is_file():
                z.write(p, p.relative_to(nopose).as_posix())
    settings = {**FAST, **FUSION, "data_dir": tmp_path / "data", "max_upload_bytes": 1 << 30}
    with (
        contextlib.contextmanager(serve_for_tests)(settings, tmp_path) as (st, token),
        st.client(token, timeout=120) as api,
    ):
        sid = api.post("/sessions", json={"name": "calibrated upload"}).json()["id"]
        r = api.post(f"/sessions/{sid}/rotations", params={"layer": 0}, content=buf.getvalue())
        assert r.status_code == 422 and "no active axis calibration" in r.json()["detail"], r.text
        assert api.post("/calibrations", json=json.loads(axis.read_text())).status_code == 201
        r = api.post(f"/sessions/{sid}/rotations", params={"layer": 0}, content=buf.getvalue())
        assert r.status_code == 201, r.text
        scan_id = r.json()["scan"]["id"]

        def fused():
            jobs = api.get("/jobs", params={"scan_id": scan_id, "kind": "fuse"}).json()["items"]
            return jobs[0] if jobs and jobs[0]["state"] in ("succeeded", "failed") else None

        job = wait_for(fused, 600, "the fuse job")
        assert job["state"] == "succeeded", job
        art = api.get(f"/artifacts/{job['artifact_id']}").json()
        assert art["meta"]["camera_pose"] == "given calibration", art["meta"]
        mesh = api.get(f"/artifacts/{job['artifact_id']}/files/scan.ply")
        assert mesh.status_code == 200
        (tmp_path / "service.ply").write_bytes(mesh.content)
    err = _error_mm(tmp_path / "service.ply", d / "subject", rot)
    print(f"mean error: true pose {true_pose_error:.3f} mm, the service through the calibration {err:.3f} mm")
    assert abs(err - true_pose_error) <= 0.2
