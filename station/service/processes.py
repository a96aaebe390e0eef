"""Run a real station in child processes: what ``station demo`` starts, and the benchmarks and tests
(through :mod:`station.bench.harness`).

:class:`StationProcess` starts ``python -m station.cli.service serve`` (uvicorn on a free loopback
port, the settings given as ``LAYERSCAN_*`` variables), waits for ``/api/v1/health``, and can stop
it gracefully (SIGTERM) or kill it (SIGKILL); :class:`WorkerProcess` does the same for ``station
worker``.  :func:`admin_token` creates a token directly in the database.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(settings: dict[str, Any]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAYERSCAN_")}
    for k, v in settings.items():
        if v is not None:
            env[f"LAYERSCAN_{k.upper()}"] = str(v).lower() if isinstance(v, bool) else str(v)
    env["PYTHONUNBUFFERED"] = "1"
    return env


class _Child:
    args: list[str] = []

    def __init__(self, settings: dict[str, Any], log_path: Path):
        self.settings = dict(settings)
        self.log_path = Path(log_path)
        self.proc: subprocess.Popen | None = None

    def start(self):
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "station.cli.service", *self.args], env=_env(self.settings), stdout=log, stderr=subprocess.STDOUT,
                                     cwd=Path(__file__).resolve().parents[2])  # fmt: skip
        log.close()
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM and wait; returns the exit code (None if it was not running)."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL: the process gets no chance to clean up."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


class StationProcess(_Child):
    """``station serve`` in a child process."""

    args = ["serve"]

    def __init__(self, settings: dict[str, Any], log_path: Path):
        settings = dict(settings)
        settings.setdefault("host", "127.0.0.1")
        if settings.get("port") is None:
            settings["port"] = free_port()
        super().__init__(settings, log_path)
        self.base = f"http://127.0.0.1:{self.settings['port']}/api/v1"

    def start(self, timeout: float = 60.0):
        super().start()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"station serve exited with {self.proc.returncode}:\n{self.log()[-3000:]}")
            try:
                r = httpx.get(f"{self.base}/health", timeout=2.0)
                if r.status_code in (200, 503):
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"station serve did not answer within {timeout} s:\n{self.log()[-3000:]}")

    def client(self, token: str | None, timeout: float = 30.0) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.base, headers=headers, timeout=timeout)


class WorkerProcess(_Child):
    """``station worker`` in a child process."""

    args = ["worker"]


def admin_token(settings: dict[str, Any], role: str = "admin", name: str = "test") -> str:
    """Create a token straight in the station's database (migrating it first)."""
    from station.service.auth import create_token
    from station.service.db import Database, migrate
    from station.service.settings import load_settings

    s = load_settings(**{k: v for k, v in settings.items() if k in ("data_dir", "database_url")})
    db = Database(s.resolved_database_url)
    try:
        migrate(db)
        with db.write() as session:
            _, token = create_token(session, name, role)
    finally:
        db.dispose()
    return token
