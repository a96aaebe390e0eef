"""The command line as the README documents it: every command it lists answers `--help` (and `-h`),
with the options the README gives it; `station --version` and `station --help` from the installed
entry point."""

from __future__ import annotations

import re
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest
from typer.testing import CliRunner

from station.cli import app

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _documented() -> list[tuple[list[str], list[str]]]:
    """(command words, documented --options) of each `station ...` in the README's command table."""
    out = []
    for line in README.splitlines():
        if not line.startswith("| `station "):
            continue
        cell = line.replace("\\|", "/").split("|")[1]
        for usage in re.findall(r"`(station [^`]*)`", cell):
            words = []
            for tok in usage.split()[1:]:
                if not re.fullmatch(r"[a-z][a-z0-9-]*", tok):
                    break
                words.append(tok)
            out.append((words, sorted(set(re.findall(r"--[a-z][a-z0-9-]*", usage)))))
    return out


DOCUMENTED = _documented()


def test_the_readme_table_was_found():
    names = {" ".join(w) for w, _ in DOCUMENTED}
    assert len(DOCUMENTED) >= 20, DOCUMENTED
    assert {"demo", "fit", "animate", "export", "serve", "worker", "config", "token create"} <= names


def _help(args: list[str]):
    return CliRunner().invoke(app, args, env={"COLUMNS": "240", "TERMINAL_WIDTH": "240", "NO_COLOR": "1"})


@pytest.mark.parametrize(("words", "options"), DOCUMENTED, ids=[" ".join(w) or "station" for w, _ in DOCUMENTED])
def test_documented_command_answers_help(words, options):
    r = _help([*words, "--help"])
    assert r.exit_code == 0, f"station {' '.join(words)} --help exited {r.exit_code}: {r.output}"
    assert "Usage: station" in r.output
    missing = [o for o in options if o not in r.output]
    assert not missing, f"the README gives `station {' '.join(words)}` options its --help does not list: {missing}"
    assert _help([*words, "-h"]).output == r.output


def test_version_and_help_from_the_entry_point():
    station = Path(sys.executable).with_name("station")
    assert station.exists(), "the station entry point is not installed (pip install -e .)"
    r = subprocess.run([str(station), "--version"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == f"station (layerscan) {version('layerscan')}", r.stdout + r.stderr
    r = subprocess.run([str(station), "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Usage: station" in r.stdout, r.stdout + r.stderr
