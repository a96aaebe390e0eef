"""Check exported glTF files with outside tools: the Khronos glTF-Validator and Blender's importer.

Not part of ``pipeline`` (which is pure): these run other programs.

- :func:`validate` runs ``tools/gltf-validator/validate.mjs`` under node (the official validator from
  npm, pinned in ``tools/gltf-validator/package-lock.json``; ``npm ci`` installs it there the first
  time) and returns the validator's report (``report["issues"]["numErrors"]`` etc.).
- :func:`blender_import` imports the file in headless Blender with ``tools/blender_check.py`` and
  returns what came in (armatures, bones, meshes, vertices, armature modifier, vertex groups).

Both raise :class:`ToolMissingError` (a RuntimeError) saying what to install when node/npm or
blender is absent, and RuntimeError when the tool itself fails.

Command line:  ``python tools/gltf_check.py FILE.glb [--blender]`` prints the report(s) as JSON and
exits 1 when the validator found errors.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

TOOLS_DIR = Path(__file__).resolve().parent
VALIDATOR_DIR = TOOLS_DIR / "gltf-validator"
VALIDATE_SCRIPT = VALIDATOR_DIR / "validate.mjs"
BLENDER_SCRIPT = TOOLS_DIR / "blender_check.py"


class ToolMissingError(RuntimeError):
    """An outside program (node, npm, blender) is not installed."""


def _ensure_validator() -> str:
    """Path of node, after installing the locked validator into tools/gltf-validator if missing."""
    node = shutil.which("node")
    if node is None:
        raise ToolMissingError("node is not installed (the glTF validator runs on it): apt-get install -y nodejs npm")
    if (VALIDATOR_DIR / "node_modules" / "gltf-validator" / "package.json").exists():
        return node
    npm = shutil.which("npm")
    if npm is None:
        raise ToolMissingError(
            "npm is not installed (needed once to install the glTF validator): apt-get install -y npm"
        )
    # Several test processes may get here at once: one installs, the others wait for it.
    key = hashlib.sha256(str(VALIDATOR_DIR).encode()).hexdigest()[:12]
    with open(Path(tempfile.gettempdir()) / f"layerscan-gltf-validator-{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (VALIDATOR_DIR / "node_modules" / "gltf-validator" / "package.json").exists():
            proc = subprocess.run(
                [npm, "ci", "--no-audit", "--no-fund", "--loglevel=error"],
                cwd=VALIDATOR_DIR,
                capture_output=True,
                text=True,
                timeout=600,
            )
            if proc.returncode != 0:
                raise RuntimeError(f"`npm ci` in {VALIDATOR_DIR} failed ({proc.returncode}):\n{proc.stderr.strip()}")
    return node


def validate(path: str | Path) -> dict:
    """The Khronos glTF-Validator's report on a .glb/.gltf file.

    Returns:
        The report as a dict; ``report["issues"]`` has ``numErrors``, ``numWarnings``,
        ``numInfos``, ``numHints`` and ``messages`` (each with ``code``, ``message``, ``severity``
        0=error..3=hint, ``pointer``).  A file with errors still returns its report.
    Raises:
        ToolMissingError: node (or npm, for the first install) is missing.
        RuntimeError: the validator could not read the input at all.
    """
    path = Path(path).resolve()
    if not path.is_file():
        raise FileNotFoundError(path)
    node = _ensure_validator()
    proc = subprocess.run([node, str(VALIDATE_SCRIPT), str(path)], capture_output=True, text=True, timeout=600)
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"glTF validator failed on {path} ({proc.returncode}): {proc.stderr.strip()}")
    return json.loads(proc.stdout)


def _blender_env() -> dict:
    # Blender runs its own (system) Python: keep the venv's settings out of it.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.setdefault("HOME", "/tmp")
    return env


def blender_import(path: str | Path, *, time: float | None = None, dump: str | Path | None = None) -> dict:
    """Import a .glb in headless Blender and report what came in (see tools/blender_check.py).

    Args:
        path: the .glb file.
        time: optional animation time in seconds to set the scene to (with ``dump``).
        dump: optional .npy path for the first mesh's deformed vertices, (V, 3) metres, +Y up.
    Returns:
        dict with ``armatures``, ``bones``, ``bone_names``, ``meshes``, ``vertices``,
        ``armature_modifier``, ``vertex_groups_are_joints``, ``missing_vertex_groups``, ``actions``,
        ``blender_version``, ``importer_version``.
    Raises:
        ToolMissingError: blender is not installed.
        RuntimeError: Blender failed or its importer raised.
    """
    blender = shutil.which("blender")
    if blender is None:
        raise ToolMissingError("blender is not installed: apt-get install -y blender python3-numpy")
    path = Path(path).resolve()
    if not path.is_file():
        raise FileNotFoundError(path)
    cmd = [
        blender,
        "-b",
        "--factory-startup",
        "--python-exit-code",
        "1",
        "--python",
        str(BLENDER_SCRIPT),
        "--",
        str(path),
    ]
    if time is not None:
        cmd += ["--time", repr(float(time))]
    if dump is not None:
        cmd += ["--dump", str(Path(dump).resolve())]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=_blender_env())
    report = None
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("{"):
            try:
                report = json.loads(line)
                break
            except json.JSONDecodeError:
                continue
    if report is None:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-20:])
        raise RuntimeError(f"blender gave no report on {path} (exit {proc.returncode}):\n{tail}")
    if "error" in report or proc.returncode != 0:
        raise RuntimeError(f"blender could not import {path} (exit {proc.returncode}): {report.get('error', '')}")
    return report


def main(argv: list[str]) -> int:
    if not argv or argv[0].startswith("-"):
        print("usage: python tools/gltf_check.py FILE.glb [--blender]", file=sys.stderr)
        return 2
    report = validate(argv[0])
    print(json.dumps(report, indent=1))
    if "--blender" in argv[1:]:
        print(json.dumps(blender_import(argv[0]), indent=1))
    return 1 if report["issues"]["numErrors"] else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
