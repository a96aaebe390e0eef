"""The front end's own logic, unit-tested with Vitest (web/test/*.test.ts): label painting with
undo and redo, the brush and the hem on the quad mesh, the API client's errors and its event
stream parser, colour maps, shortcut matching, fault advice, the animation preview's shared clock
(time, frames and the scrub slider) and its layer names."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

WEB = Path(__file__).resolve().parents[1] / "web"

pytestmark = pytest.mark.skipif(
    shutil.which("npm") is None,
    reason="node and npm are needed for the front end's tests (apt-get install -y nodejs npm)",
)


def test_front_end_unit_tests():
    # Installs the locked packages and builds (type check included) when something changed.
    subprocess.run([str(WEB / "build.sh")], check=True, cwd=WEB, timeout=600)
    r = subprocess.run(
        [str(WEB / "node_modules" / ".bin" / "vitest"), "run"], cwd=WEB, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-3000:]
    assert " passed" in r.stdout
