"""The station image, built and run for real with podman (tools/image.sh; no registry needed).

The image is built (from a debootstrapped Debian base where no registry answers), started with
`docker/compose.booth.yml` through podman-compose on a loopback port, and the demo's scans run
through the container's API: a naked layer (capture, fusion, fit) and a t-shirt (extraction,
approval), then the dressed character.  Also: the web UI and the clip library are served from
inside, the real-device settings are accepted, the user is in dialout, no test tool is installed.

Skipped, saying why, where podman cannot run (not installed, or `podman info` fails).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import socket
import string
import subprocess
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
IMAGE_SH = ROOT / "tools" / "image.sh"
IMAGE = "localhost/layerscan-station:latest"

pytestmark = pytest.mark.slow


def _podman_problem() -> str | None:
    for tool in ("podman", "podman-compose", "runc"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed (apt-get install -y podman runc debootstrap podman-compose)"
    r = subprocess.run(
        [str(IMAGE_SH), "podman", "info", "--format", "{{.Host.OCIRuntime.Name}}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    if r.returncode != 0:
        return f"podman cannot run here: {(r.stderr or r.stdout).strip()[-400:]}"
    return None


@pytest.fixture(scope="module")
def image():
    problem = _podman_problem()
    if problem:
        pytest.skip(problem)
    t0 = time.monotonic()
    r = subprocess.run([str(IMAGE_SH), "build"], cwd=ROOT, capture_output=True, text=True, timeout=3600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-6000:]
    print(f"image built in {time.monotonic() - t0:.0f} s")
    return IMAGE


def _run(
    image: str, *args: str, env: dict[str, str] | None = None, entrypoint: str | None = None
) -> subprocess.CompletedProcess:
    cmd = [str(IMAGE_SH), "podman", "run", "--rm", "--network=none"]
    if entrypoint:
        cmd += ["--entrypoint", entrypoint]
    for k, v in (env or {}).items():
        cmd += ["-e", f"{k}={v}"]
    return subprocess.run([*cmd, image, *args], capture_output=True, text=True, timeout=300)


def test_image_holds_the_runtime_only_and_accepts_real_devices(image):
    r = _run(image, "--version")
    assert r.returncode == 0 and r.stdout.startswith("station (layerscan) "), r.stdout + r.stderr
    # Runtime dependencies only: the test tools are not in the image.
    r = _run(
        image,
        "-c",
        "import importlib.util as u; print([m for m in ('pytest', 'playwright', 'schemathesis', 'deptry', 'hypothesis') if u.find_spec(m)])",
        entrypoint="python",
    )
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
    # The turntable's group, the clip library and the front end inside.
    r = _run(image, "-c", "id -nG; ls $LAYERSCAN_MOCAP_DIR; ls /opt/layerscan/web/dist", entrypoint="sh")
    assert r.returncode == 0, r.stderr
    assert "dialout" in r.stdout.splitlines()[0].split()
    assert "cmu_01_01.bvh" in r.stdout and "index.html" in r.stdout
    # The real booth is two variables: the compose defaults must not refuse them.
    real = {
        "LAYERSCAN_CAMERA": "oakd",
        "LAYERSCAN_TURNTABLE": "/dev/layerscan-turntable",
        "LAYERSCAN_TIME_SCALE": "1",
        "LAYERSCAN_FPS": "30",
    }
    r = _run(image, "config", env=real)
    assert r.returncode == 0, r.stdout + r.stderr
    assert '"turntable": "/dev/layerscan-turntable"' in r.stdout or "/dev/layerscan-turntable" in r.stdout
    # open3d's system libraries: every shared object of the big native packages resolves.
    r = _run(
        image,
        "-c",
        "for f in $(find /opt/venv/lib/python3*/site-packages/open3d/libOpen3D* /opt/venv/lib/python3*/site-packages/open3d/pybind* /opt/venv/lib/python3*/site-packages/cv2/*.so /opt/venv/lib/python3*/site-packages/depthai*.so -name '*.so*'); do ldd $f | grep 'not found' && echo \"in $f\"; done; true",
        entrypoint="sh",
    )
    assert r.returncode == 0 and "not found" not in r.stdout, r.stdout


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _token() -> str:
    alnum = string.ascii_letters + string.digits
    return (
        "lsk_"
        + "".join(secrets.choice(alnum) for _ in range(8))
        + "_"
        + "".join(secrets.choice(alnum) for _ in range(32))
    )


def test_booth_compose_runs_the_demo_scans_through_the_container_api(image):
    from station.cli.demo import run_demo

    port, token = _free_port(), _token()
    project = f"layerscan-test-{os.getpid()}"
    env = os.environ | {
        "LAYERSCAN_HOST_PORT": str(port),
        "LAYERSCAN_BOOTSTRAP_ADMIN_TOKEN": token,
        "LAYERSCAN_TIME_SCALE": "10",  # the simulated turntable: a 30 s rotation in 3 s
        "LAYERSCAN_FPS": "10",
    }
    compose = [str(IMAGE_SH), "compose", "-p", project, "-f", str(ROOT / "docker" / "compose.booth.yml")]
    t0 = time.monotonic()
    r = subprocess.run([*compose, "up", "-d"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    base = f"http://127.0.0.1:{port}"
    log = ""
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                if httpx.get(f"{base}/api/v1/health", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "the container's station did not answer /api/v1/health within 180 s"
            ps = subprocess.run(
                [
                    str(IMAGE_SH),
                    "podman",
                    "ps",
                    "-a",
                    "--filter",
                    f"label=io.podman.compose.project={project}",
                    "--format",
                    "{{.Restarts}} {{.Status}}",
                ],
                capture_output=True,
                text=True,
                timeout=60,
            ).stdout.split()
            assert not ps or (ps[0] == "0" and not ps[1].startswith("Exited")), (
                f"the station container stopped or restarted: {' '.join(ps)}"
            )
            time.sleep(1)
        started = time.monotonic() - t0
        lines: list[str] = []
        with httpx.Client(base_url=f"{base}/api/v1", headers={"Authorization": f"Bearer {token}"}, timeout=60) as api:
            got = run_demo(api, ["tshirt"], lines.append, timeout=900)
            assert got["character"]["id"]
            clips = api.get(f"/sessions/{got['session_id']}/clips").json()["items"]
            assert {"cmu_01_01.bvh", "games105_walk60.bvh"} <= {c.get("name") for c in clips}, clips
        page = httpx.get(f"{base}/", timeout=10)
        assert page.status_code == 200 and "<html" in page.text.lower(), page.text[:200]
        print(
            json.dumps({"container_started_s": round(started, 1), "scans_s": round(time.monotonic() - t0 - started, 1)})
        )
    finally:
        log = subprocess.run([*compose, "logs"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120).stdout[
            -3000:
        ]
        subprocess.run([*compose, "down", "-v"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        print(log)


def test_scaled_compose_runs_a_scan_on_postgres_redis_and_two_workers(image):
    """compose.scaled.yml: PostgreSQL and Redis built from Debian's packages, the daemon without a
    worker of its own, and two workers (`deploy.replicas`) on the Redis queue; one scan through it."""
    from station.cli.demo import _wait

    r = subprocess.run([str(IMAGE_SH), "services"], cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    base = subprocess.run([str(IMAGE_SH), "base"], cwd=ROOT, capture_output=True, text=True, timeout=600).stdout.strip()
    port, token = _free_port(), _token()
    project = f"layerscan-scaled-test-{os.getpid()}"
    env = os.environ | {
        "LAYERSCAN_HOST_PORT": str(port),
        "LAYERSCAN_BOOTSTRAP_ADMIN_TOKEN": token,
        "LAYERSCAN_TIME_SCALE": "10",
        "LAYERSCAN_FPS": "10",
        "LAYERSCAN_IMAGE_BASE": base,
    }
    compose = [str(IMAGE_SH), "compose", "-p", project, "-f", str(ROOT / "docker" / "compose.scaled.yml")]
    podman = [str(IMAGE_SH), "podman"]
    t0 = time.monotonic()
    r = subprocess.run([*compose, "up", "-d"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    try:
        api_base = f"http://127.0.0.1:{port}/api/v1"
        deadline = time.monotonic() + 240
        while True:
            try:
                if httpx.get(f"{api_base}/health", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "the scaled station did not answer /api/v1/health within 240 s"
            time.sleep(1)
        started = time.monotonic() - t0
        with httpx.Client(base_url=api_base, headers={"Authorization": f"Bearer {token}"}, timeout=60) as api:
            deadline = time.monotonic() + 300
            while not api.get("/devices").json()["camera"].get("subject_ready"):
                assert time.monotonic() < deadline, "the virtual subject was not built in time"
                time.sleep(1)
            sid = api.post(
                "/sessions", json={"name": "scaled", "subject_ref": "SCALED-1", "garments": ["tshirt"]}
            ).json()["id"]
            r = api.post(f"/sessions/{sid}/captures", json={"layer": 0})
            assert r.status_code == 202, r.text
            _wait(api, r.json()["scan"]["id"], lambda *_: None, 600)
            body = api.get(f"/sessions/{sid}").json()["layers"][0]["artifacts"]["body"]
            assert body["id"]
            jobs = api.get("/jobs", params={"session_id": sid}).json()["items"]
            assert jobs and all(j["state"] == "succeeded" for j in jobs), jobs
        # Both workers are up on the Redis queue and the PostgreSQL database; the jobs ran on them.
        workers = []
        for name in (f"{project}_worker_1", f"{project}_worker_2"):
            out = subprocess.run([*podman, "logs", name], capture_output=True, text=True, timeout=60)
            text = out.stdout + out.stderr
            assert "queue redis://redis:6379/0" in text and "postgresql" in text, (name, text[-2000:])
            if "succeeded" in text:
                workers.append(name.rsplit("_", 1)[1])
        assert workers, "no worker's log shows a job that succeeded"
        ps = subprocess.run(
            [*podman, "ps", "--filter", f"label=io.podman.compose.project={project}", "--format", "{{.Names}}"],
            capture_output=True,
            text=True,
            timeout=60,
        ).stdout.split()
        assert any("postgres" in n for n in ps) and any("redis" in n for n in ps), ps
        print(
            json.dumps(
                {
                    "scaled_started_s": round(started, 1),
                    "scaled_scan_s": round(time.monotonic() - t0 - started, 1),
                    "jobs": len(jobs),
                    "workers_used": workers,
                }
            )
        )
    finally:
        print(
            subprocess.run([*compose, "logs"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120).stdout[
                -3000:
            ]
        )
        subprocess.run([*compose, "down", "-v"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
