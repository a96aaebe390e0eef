"""A device model in a child process, talking to its parent over a pickling connection.

The virtual camera's sensor and the simulated turntable firmware run apart from the capture, as the
real devices do (their work must not hold the capture process's interpreter lock).  The child is a
fresh interpreter (``python -m drivers.child``), not a fork: it inherits no threads or locks, and
unlike multiprocessing's ``spawn`` it never re-imports the parent's main script.

    proc, conn = start_child("drivers.camera.virtual:_render_main")
    conn.send(request); reply = conn.recv()

The child's function gets the connection as its only argument; when it returns, the child ends.
"""

from __future__ import annotations

import importlib
import os
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parent.parent)  # the folder holding the drivers package


def start_child(target: str) -> tuple[subprocess.Popen, Connection]:
    """Start ``python -m drivers.child TARGET FD``; returns the process and the parent's end.

    ``target`` is ``module:function``.  The child's stdout and stderr are the parent's.
    """
    ours, theirs = socket.socketpair()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (_ROOT, env.get("PYTHONPATH")) if p)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "drivers.child", target, str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            env=env,
            stdin=subprocess.DEVNULL,
        )
    finally:
        theirs.close()
    return proc, Connection(ours.detach())


def stop_child(proc: subprocess.Popen, conn: Connection, timeout: float = 5.0) -> None:
    """Ask the child to end (a ``None`` message), wait ``timeout`` s, then kill it."""
    try:
        conn.send(None)
    except OSError:  # it is gone already
        pass
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(2.0)
    conn.close()


def _main(argv: list[str]) -> int:
    module, _, name = argv[0].partition(":")
    func = getattr(importlib.import_module(module), name)
    conn = Connection(int(argv[1]))
    try:
        func(conn)
    finally:
        conn.close()
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
