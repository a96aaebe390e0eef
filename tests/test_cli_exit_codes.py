"""The command line's conventions (issue 22, item 4): one exit code per kind of failure, the same
table in station/cli/errors.py, `station --help` and the README; fixed choices as enums that match
what the code accepts; a refused command writes nothing (its output folder's parent stays empty);
`--camera oakd` without the oakd extra names the fix."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from station.cli import app
from station.cli.errors import MEANING, ExitCode, device_code

ROOT = Path(__file__).resolve().parents[1]
ENV = {"COLUMNS": "240", "TERMINAL_WIDTH": "240", "NO_COLOR": "1"}


def _run(args: list[str]):
    return CliRunner().invoke(app, args, env=ENV)


def test_the_exit_codes_are_documented_in_help_and_readme():
    assert [int(c) for c in ExitCode] == list(range(len(ExitCode))) and set(MEANING) == set(ExitCode)
    out = " ".join(_run(["--help"]).output.split())
    assert "Exit codes:" in out
    for c in ExitCode:
        assert f"{int(c)} {' '.join(MEANING[c].split())}" in out, c
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("### Exit codes") :]
    rows = dict(re.findall(r"^\| (\d+) \| `(\w+)` \|", section, flags=re.M))
    assert rows == {str(int(c)): c.name for c in ExitCode}, rows


def test_the_choices_are_those_the_code_accepts():
    from pipeline.animation.bake import MODES, WEIGHTINGS
    from pipeline.garments.templates import GARMENT_TYPES
    from station.cli.animate import Mode, Weights
    from station.bench import BENCHMARKS
    from station.cli.bench import Benchmark
    from station.cli.garments import GarmentType
    from station.service.models import ROLES
    from station.cli.service import Role

    assert tuple(m.value for m in Mode) == tuple(MODES)
    assert tuple(w.value for w in Weights) == tuple(WEIGHTINGS)
    assert tuple(g.value for g in GarmentType) == tuple(GARMENT_TYPES)
    assert tuple(b.value for b in Benchmark) == tuple(BENCHMARKS)
    assert tuple(r.value for r in Role) == tuple(ROLES)
    h = _run(["token", "create", "--help"]).output
    assert "asset|reviewer|operator|admin" in h and not re.search(r"\bviewer\b", h)
    assert "blend|lbs|physics" in _run(["animate", "--help"]).output
    assert "gltf|usd" in _run(["export", "--help"]).output
    assert "on|off" in _run(["turntable", "configure", "--help"]).output


@pytest.fixture
def inputs(tmp_path):
    """Inputs outside the folder the refused commands are pointed at: an empty folder, an empty
    file, a BVH that is not one."""
    d = tmp_path / "in"
    (d / "empty").mkdir(parents=True)
    (d / "empty.ply").write_bytes(b"")
    (d / "clip.bvh").write_text("not a clip\n")
    return d


# (args, with {w} the folder that must stay empty and {i} the inputs, expected exit code)
REFUSED = [
    ("synth {w}/s --layers coat,tshirt", ExitCode.USAGE),
    ("synth {w}/s --layers cape", ExitCode.USAGE),
    ("character {w}/c --layers coat,tshirt", ExitCode.USAGE),
    ("capture --camera bogus --turntable simulated --out {w}/rot", ExitCode.USAGE),
    ("capture --camera virtual:{i}/nothing --turntable simulated --out {w}/rot", ExitCode.USAGE),
    ("capture --camera virtual:{i}/empty --turntable simulated --out {w}/rot --fps 0", ExitCode.USAGE),
    ("capture --camera virtual:{i}/empty --turntable {i}/no-port --time-scale 5 --out {w}/rot", ExitCode.USAGE),
    ("capture --camera virtual:{i}/empty --turntable simulated --out {w}/rot --axis {i}/none.json", ExitCode.USAGE),
    ("capture --camera oakd --turntable {i}/no-port --out {w}/rot", ExitCode.DEVICE),
    ("calibrate --camera bogus --turntable simulated --out {w}/axis.json", ExitCode.USAGE),
    ("calibrate --camera virtual:board --turntable {i}/no-port --time-scale 5 --out {w}/axis.json", ExitCode.USAGE),
    ("calibrate --camera oakd --turntable {i}/no-port --out {w}/axis.json", ExitCode.DEVICE),
    ("fuse {i}/none --out {w}/s.ply", ExitCode.USAGE),
    ("fuse {i}/empty --out {w}/s.ply --voxel-size 0", ExitCode.USAGE),
    ("fuse {i}/empty --out {w}/s.ply", ExitCode.FAILED),
    ("fit {i}/none.ply --out {w}/body", ExitCode.USAGE),
    ("fit {i}/empty.ply --out {w}/body", ExitCode.FAILED),
    ("pose {i}/empty --joint a --joint b --angles 0,0,1 --out {w}/p.ply", ExitCode.USAGE),
    ("pose {i}/empty --joint a --angles 0,0,1 --out {w}/p.ply", ExitCode.FAILED),
    ("extract --body {i}/empty --scan {i}/empty.ply --garment cape --out {w}/l", ExitCode.USAGE),
    ("extract --body {i}/none --scan {i}/empty.ply --garment coat --out {w}/l", ExitCode.USAGE),
    ("extract --body {i}/empty --scan {i}/empty.ply --garment coat --out {w}/l", ExitCode.FAILED),
    ("dress {i}/empty {i}/none --out {w}/c", ExitCode.USAGE),
    ("dress {i}/empty {i}/empty --out {w}/c", ExitCode.FAILED),
    ("animate {i}/empty --motion {i}/clip.bvh --out {w}/a --mode bogus", ExitCode.USAGE),
    ("animate {i}/empty --motion {i}/clip.bvh --out {w}/a --weights eq9", ExitCode.USAGE),
    ("animate {i}/empty --motion {i}/clip.bvh --out {w}/a --fps 0", ExitCode.USAGE),
    ("animate {i}/empty --motion {i}/none.bvh --out {w}/a", ExitCode.USAGE),
    ("animate {i}/empty --motion {i}/clip.bvh --out {w}/a", ExitCode.FAILED),
    ("export {i}/none --out {w}/x.glb", ExitCode.USAGE),
    ("export {i}/empty --format fbx --out {w}/x.glb", ExitCode.USAGE),
    ("export {i}/empty --out {w}/x.glb", ExitCode.FAILED),
    ("mocap {i}/none.bvh", ExitCode.USAGE),
    ("mocap {i}/clip.bvh", ExitCode.FAILED),
    ("token create --name booth --role viewer --data-dir {w}/data", ExitCode.USAGE),
    ("token create --role operator --data-dir {w}/data", ExitCode.USAGE),
    ("token create --name ' ' --data-dir {w}/data", ExitCode.USAGE),
    ("token create --name booth --expires-in-days 0 --data-dir {w}/data", ExitCode.USAGE),
    ("turntable configure {w}/no-port --homing maybe --yes", ExitCode.USAGE),
    ("bench nothing", ExitCode.USAGE),
]


@pytest.mark.parametrize(("args", "code"), REFUSED, ids=[a for a, _ in REFUSED])
def test_a_refused_command_writes_nothing(args, code, inputs, tmp_path, monkeypatch):
    import shlex

    w = tmp_path / "w"
    w.mkdir()
    monkeypatch.chdir(w)  # a default output (data/, station.db) would land here too
    r = _run([a.format(w=w, i=inputs) for a in shlex.split(args)])
    assert r.exit_code == code, f"exit {r.exit_code}, not {int(code)} ({code.name}): {r.output}"
    assert "Traceback" not in r.output
    assert not list(w.iterdir()), f"a refused `station {args}` wrote {sorted(p.name for p in w.iterdir())}"


def test_an_output_folder_of_another_kind_is_refused_before_the_work(inputs, tmp_path):
    """`station fit` (and extract, dress, animate, character) refuses an output folder it would
    not replace before it fits anything, and leaves it as it was."""
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep\n")
    (inputs / "scan.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    for args in (["fit", str(inputs / "scan.ply"), "--out", str(foreign)],
                 ["character", str(foreign)],
                 ["dress", str(inputs / "empty"), str(inputs / "empty"), "--out", str(foreign)]):  # fmt: skip
        r = _run(args)
        assert r.exit_code == ExitCode.OUTPUT and "refusing to overwrite" in r.output, r.output
        assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


def test_oakd_without_the_extra_names_the_fix(monkeypatch):
    """`--camera oakd` where depthai is not installed: a CameraNotFound that says to install the
    oakd extra, and exit code NOT_INSTALLED."""
    from drivers.camera.base import CameraNotFound
    from station.rig import CameraDriverMissing, open_camera

    monkeypatch.setitem(sys.modules, "depthai", None)  # import depthai -> ImportError
    monkeypatch.delitem(sys.modules, "drivers.camera.oakd", raising=False)
    with pytest.raises(CameraDriverMissing) as err:
        open_camera("oakd", turntable=None)
    assert isinstance(err.value, CameraNotFound) and "pip install '.[oakd]'" in str(err.value)
    assert device_code(err.value) == ExitCode.NOT_INSTALLED
