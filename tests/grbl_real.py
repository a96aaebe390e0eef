"""The real GRBL 1.1h firmware (grbl-sim) served on a pseudo-terminal, for tests and by hand.

``../shared/third_party/grbl-1.1h`` holds GRBL 1.1h and grbl-sim, which compiles the unmodified
firmware into a host program that speaks the serial protocol on stdin/stdout (its PROVENANCE.md
says how it was obtained and what it was seen to do). It is GPL v3 and a test fixture only: it is
built in a temporary copy, never shipped.

:func:`build` compiles it once per source tree (about 10 s with gcc) into a cache under the
system temp folder keyed by a hash of the sources, with the ``host-shim/fasttty.c`` LD_PRELOAD
shim that keeps grbl-sim near real time on a busy host, and with ``tests/grbl_host/
sreg_watchdog.c`` hooked into grbl-sim's host tick: it undoes a race between grbl-sim's two threads
that otherwise freezes the stepper for good (that file says how). Neither touches the firmware.
grbl-sim runs on one CPU (:func:`_one_cpu`), as the firmware runs on one core.

:class:`GrblSim` runs one grbl-sim process in a fresh working folder (no ``EEPROM.DAT``: factory
settings) on a raw pty of its own, and bridges it to a second pty, the one a serial client opens
(:attr:`GrblSim.port`, optionally a symlink). A thread copies bytes both ways, records every chunk
with its host time (:meth:`GrblSim.transcript`, printed by the tests when one fails), and can damage
the controller's status lines on the way (:meth:`GrblSim.corrupt_status`) the way line noise would.
Nothing is ever injected towards the firmware: grbl-sim quits on an ``0x06`` or ``0xFF`` byte.

Time: grbl-sim runs its own clock from the host's, at a fraction of real time when the host is
busy; tests check protocol behaviour and angles against the firmware's own reports, never wall
time.

Standalone: ``python -m tests.grbl_real --link /tmp/grbltty [--set 110=1440 ...]`` serves it until
Ctrl-C (SIGINT or SIGTERM), e.g. for ``station capture --turntable /tmp/grbltty``.
"""

from __future__ import annotations

import argparse
import collections
import fcntl
import hashlib
import os
import re
import select
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import tty
from pathlib import Path

from drivers.turntable.firmware import CORRUPTIONS, corrupt_report

REPO = Path(__file__).resolve().parents[1]
#: The firmware sources (read-only in CI); LAYERSCAN_GRBL_SRC overrides it.
SOURCE = Path(os.environ.get("LAYERSCAN_GRBL_SRC", REPO.parent / "shared" / "third_party" / "grbl-1.1h"))
BANNER = b"Grbl 1.1h ['$' for help]"
#: Our host-side repair, compiled into grbl-sim's simulator (not into the firmware).
SREG_WATCHDOG = Path(__file__).resolve().parent / "grbl_host" / "sreg_watchdog.c"
#: Where it hooks in: grbl-sim's simulator.c, before the emulated timers run each tick.
_TICK_HOOK = ("simulator.c", "  timer_interrupts();\n", "  layerscan_sreg_watchdog();\n  timer_interrupts();\n")


class BuildUnavailable(RuntimeError):
    """No C compiler or make on this machine: grbl-sim cannot be built here."""


def missing_tools() -> list[str]:
    """Build tools (gcc/cc, make) not found on PATH; empty when grbl-sim can be built."""
    missing = [] if (shutil.which("gcc") or shutil.which("cc")) else ["gcc"]
    return missing + ([] if shutil.which("make") else ["make"])


def source_hash(source: Path = SOURCE) -> str:
    """SHA-256 (hex, first 16) over every file's relative path and bytes under ``source``, and
    over the host-side repair compiled in with it."""
    h = hashlib.sha256()
    for path in sorted(p for p in source.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(source)).encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(SREG_WATCHDOG.read_bytes() + repr(_TICK_HOOK).encode())
    return h.hexdigest()[:16]


def _hook_sreg_watchdog(sim_dir: Path) -> None:
    """Compile :data:`SREG_WATCHDOG` into the copy's simulator and call it every tick."""
    name, anchor, hooked = _TICK_HOOK
    path = sim_dir / name
    text = path.read_text()
    if text.count(anchor) != 1:
        raise RuntimeError(
            f"grbl-sim's {name} no longer has one {anchor.strip()!r} to hook the "
            f"SREG watchdog in: update tests/grbl_real.py for this grbl-sim"
        )
    shutil.copy(SREG_WATCHDOG, sim_dir / SREG_WATCHDOG.name)
    path.write_text(f'#include "{SREG_WATCHDOG.name}"\n' + text.replace(anchor, hooked))


def build(source: Path = SOURCE, cache_root: Path | None = None) -> tuple[Path, Path]:
    """Compile grbl-sim and the fasttty shim once per source tree; returns (grbl_sim.exe, shim.so).

    Builds in a writable copy (``source`` may be read-only) under ``cache_root`` (default: the
    system temp folder), keyed by :func:`source_hash`; concurrent callers wait on a file lock and
    share the result. Raises :class:`BuildUnavailable` without gcc or make, ``FileNotFoundError``
    without the sources, ``RuntimeError`` (with the compiler output) when the build fails.
    """
    if not (source / "grbl" / "grbl-sim" / "Makefile").is_file():
        raise FileNotFoundError(f"no GRBL 1.1h / grbl-sim sources at {source} (set LAYERSCAN_GRBL_SRC)")
    if missing := missing_tools():
        raise BuildUnavailable(f"cannot build grbl-sim: {' and '.join(missing)} not installed")
    root = Path(cache_root or tempfile.gettempdir()) / f"layerscan-grbl-sim-{source_hash(source)}"
    exe, shim = root / "grbl" / "grbl-sim" / "grbl_sim.exe", root / "fasttty.so"
    root.parent.mkdir(parents=True, exist_ok=True)
    with open(root.parent / f"{root.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one build; the others wait and reuse it
        if exe.is_file() and shim.is_file():
            return exe, shim
        work = Path(tempfile.mkdtemp(prefix=f"{root.name}.", dir=root.parent))
        copy = work / "src"
        shutil.copytree(source, copy)
        for path in copy.rglob("*"):  # the copy keeps the read-only modes of shared/
            path.chmod(path.stat().st_mode | 0o200)
        copy.chmod(copy.stat().st_mode | 0o200)
        _hook_sreg_watchdog(copy / "grbl" / "grbl-sim")
        steps = [
            # -fcommon: newer gcc refuses grbl-sim's duplicate globals otherwise.
            (["make", "main", "FLAGS=-g -O2 -fcommon"], copy / "grbl" / "grbl-sim"),
            (
                [
                    "gcc",
                    "-shared",
                    "-fPIC",
                    "-O2",
                    "-o",
                    str(copy / "fasttty.so"),
                    str(copy / "host-shim" / "fasttty.c"),
                    "-ldl",
                ],
                copy,
            ),
        ]
        for argv, cwd in steps:
            r = subprocess.run(argv, cwd=cwd, capture_output=True, text=True)
            if r.returncode != 0:
                shutil.rmtree(work, ignore_errors=True)
                raise RuntimeError(
                    f"building grbl-sim failed ({' '.join(argv)}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
                )
        shutil.rmtree(root, ignore_errors=True)
        copy.rename(root)
        shutil.rmtree(work, ignore_errors=True)
        return exe, shim


def _one_cpu() -> None:
    """Run grbl-sim's two threads on one CPU, as the firmware runs on one core. On two, an
    interrupt handler runs truly alongside the main loop, which a single-core AVR never does: the
    homing cycle's ``st_reset()`` then clears the stepper state under a running stepper interrupt,
    which dereferences the cleared block pointer (stepper.c:397) and grbl-sim dies of SIGSEGV
    mid-homing (seen 1 in 10 homing cycles on a loaded host, and in CI as a ``$H`` that never got
    an answer). On one CPU the two interleave only where the kernel preempts one for the other."""
    os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})


class GrblSim:
    """One grbl-sim process on a pty bridge (see the module docstring).

    ``exe``/``shim``: from :func:`build`. ``workdir``: its working folder (EEPROM.DAT lives there;
    emptied of it at start for factory settings unless ``keep_eeprom``). ``link``: a symlink to the
    client pty to create (e.g. ``/tmp/grbltty``). ``time_factor``: grbl-sim's ``-t`` clock factor.
    ``transcript_limit``: chunks kept (oldest dropped first).
    """

    def __init__(
        self,
        exe: Path,
        shim: Path | None,
        workdir: Path,
        *,
        link: Path | None = None,
        keep_eeprom: bool = False,
        time_factor: float = 1.0,
        transcript_limit: int = 50_000,
    ):
        self.exe, self.shim, self.workdir = Path(exe), shim, Path(workdir)
        self.link = Path(link) if link is not None else None
        self.keep_eeprom = keep_eeprom
        self.time_factor = time_factor
        self._chunks: collections.deque[tuple[float, str, bytes]] = collections.deque(maxlen=transcript_limit)
        self._lock = threading.Lock()
        self._corruptions: collections.deque[str] = collections.deque()
        self.corrupted = 0  # status lines damaged so far
        self._proc: subprocess.Popen | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self._t0 = time.monotonic()
        self._client_master = self._client_slave = self._child_master = -1
        self._wake_r = self._wake_w = -1
        self.port = ""

    # ------------------------------------------------------------------ public

    def start(self, timeout: float = 30.0) -> "GrblSim":
        """Start grbl-sim and the bridge; return once its boot banner came (``timeout`` host s)."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        if not self.keep_eeprom:
            (self.workdir / "EEPROM.DAT").unlink(missing_ok=True)
        self._client_master, self._client_slave = os.openpty()
        tty.setraw(self._client_slave)
        # Keep the client side open ourselves: a client can then come and go without the master
        # seeing a hang-up, as a USB adapter stays while a program closes the port.
        self.port = os.ttyname(self._client_slave)
        os.set_blocking(self._client_master, False)
        child_master, child_slave = os.openpty()
        tty.setraw(child_slave)
        self._child_master = child_master
        self._proc = subprocess.Popen(
            self._argv(),
            stdin=child_slave,
            stdout=child_slave,
            stderr=subprocess.DEVNULL,
            cwd=self.workdir,
            env=self._env(),
            start_new_session=True,
            preexec_fn=_one_cpu,
        )
        os.close(child_slave)
        self._wake_r, self._wake_w = os.pipe()
        self._t0 = time.monotonic()
        self._running = True
        self._thread = threading.Thread(target=self._serve, name="grbl-sim bridge", daemon=True)
        self._thread.start()
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
            tmp.unlink(missing_ok=True)
            os.symlink(self.port, tmp)
            os.replace(tmp, self.link)
            self.port = str(self.link)
        deadline = time.monotonic() + timeout
        while BANNER not in self.received():
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"grbl-sim printed no banner within {timeout:.0f} s:\n" + self.transcript())
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        """Kill grbl-sim, stop the bridge, close the ptys and remove the link."""
        self._running = False
        if self._wake_w >= 0:
            os.write(self._wake_w, b"x")
        if self._proc is not None and self._proc.poll() is None:
            os.killpg(self._proc.pid, signal.SIGTERM)
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(self._proc.pid, signal.SIGKILL)
                self._proc.wait()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for fd in (self._client_master, self._client_slave, self._child_master, self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._client_master = self._client_slave = self._child_master = -1
        self._wake_r = self._wake_w = -1
        if self.link is not None and self.link.is_symlink():
            self.link.unlink()

    def __enter__(self) -> "GrblSim":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def alive(self) -> bool:
        """True while the grbl-sim process runs."""
        return self._proc is not None and self._proc.poll() is None

    def corrupt_status(self, *kinds: str) -> None:
        """Damage the next ``len(kinds)`` status reports on their way to the client, one kind each
        (:data:`~drivers.turntable.firmware.CORRUPTIONS`: the project
        simulator's own fault, so both are damaged alike)."""
        for kind in kinds:
            if kind not in CORRUPTIONS:
                raise ValueError(f"unknown corruption {kind!r} (one of {', '.join(CORRUPTIONS)})")
        with self._lock:
            self._corruptions.extend(kinds)

    def received(self) -> bytes:
        """Every byte the firmware sent so far (as it sent them, before any corruption)."""
        with self._lock:
            return b"".join(data for _, way, data in self._chunks if way == "<")

    def transcript(self, last: int | None = None) -> str:
        """The bytes that crossed the bridge, one chunk a line: host seconds since start (the
        first line gives the start on the host's monotonic clock), ``>`` client to firmware, ``<``
        firmware to client, ``!`` a corrupted line as delivered."""
        with self._lock:
            chunks = list(self._chunks)[-last:] if last else list(self._chunks)
        head = f"# start at host monotonic {self._t0:.6f} s"
        return "\n".join([head] + [f"{t:9.6f} {way} {data!r}" for t, way, data in chunks])

    # ------------------------------------------------------------------ process

    def _argv(self) -> list[str]:
        argv = [str(self.exe), "-n", "-s", "/dev/null", "-b", "/dev/null"]
        if self.time_factor != 1.0:
            argv += ["-t", f"{self.time_factor:g}"]
        # stdbuf -i0: grbl-sim reads stdin through stdio; an input buffer delays bytes it has.
        return (["stdbuf", "-i0"] if shutil.which("stdbuf") else []) + argv

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        if self.shim is not None:
            env["LD_PRELOAD"] = " ".join(p for p in (str(self.shim), env.get("LD_PRELOAD")) if p)
        return env

    # ------------------------------------------------------------------ bridge

    def _record(self, way: str, data: bytes) -> None:
        with self._lock:
            self._chunks.append((time.monotonic() - self._t0, way, data))

    def _serve(self) -> None:
        pending = b""  # firmware output short of a line end
        while self._running:
            r, _, _ = select.select([self._client_master, self._child_master, self._wake_r], [], [], 0.05)
            if self._client_master in r:
                try:
                    data = os.read(self._client_master, 4096)
                except (BlockingIOError, OSError):
                    data = b""
                if data:
                    self._record(">", data)
                    os.write(self._child_master, data)
            if self._child_master in r:
                try:
                    data = os.read(self._child_master, 4096)
                except OSError:  # EIO: grbl-sim exited
                    break
                if not data:
                    break
                self._record("<", data)
                pending += data
            # Whole lines go on at once (status lines may need damage); a partial line waits for
            # its end but not past one select period, so nothing is held back for long.
            *lines, rest = pending.split(b"\n")
            out = b"".join(self._deliver(line + b"\n") for line in lines)
            if rest and not r:
                out, rest = out + rest, b""
            pending = rest
            if out:
                self._send(out)

    def _deliver(self, line: bytes) -> bytes:
        if line.startswith(b"<"):
            with self._lock:
                kind = self._corruptions.popleft() if self._corruptions else None
            if kind is not None:
                damaged = corrupt_report(line, kind)
                self.corrupted += 1
                self._record("!", damaged)
                return damaged
        return line

    def _send(self, data: bytes) -> None:
        try:
            os.write(self._client_master, data)
        except (BlockingIOError, OSError):
            pass  # no client reading and the pty buffer is full: lost, like a UART's bytes


def _cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tests.grbl_real",
        description="Serve the real GRBL 1.1h firmware (grbl-sim) on a pseudo-terminal until stopped.",
    )
    parser.add_argument("--link", required=True, type=Path, help="symlink to create for the port")
    parser.add_argument("--workdir", type=Path, help="working folder (EEPROM.DAT); default: a fresh temporary one")
    parser.add_argument(
        "--keep-eeprom", action="store_true", help="keep the settings saved in WORKDIR/EEPROM.DAT (default: factory)"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="N=V",
        help="write setting $N=V after boot (repeatable), e.g. --set 110=1440",
    )
    parser.add_argument("--time-factor", type=float, default=1.0, help="grbl-sim's -t clock factor")
    parser.add_argument("--transcript", type=Path, help="write the bridge transcript here on exit")
    args = parser.parse_args(argv)
    exe, shim = build()
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="grbl-sim-"))
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    sim = GrblSim(
        exe, shim, workdir, link=args.link, keep_eeprom=args.keep_eeprom, time_factor=args.time_factor
    ).start()
    try:
        for item in args.set:
            _write_setting(sim, item)
        print(f"GRBL 1.1h (grbl-sim) at {sim.port} (working folder {workdir}); Ctrl-C to stop", flush=True)
        while not stop.wait(0.5) and sim.alive:
            pass
    finally:
        if args.transcript:
            args.transcript.write_text(sim.transcript() + "\n")
        sim.stop()
    return 0


def _write_setting(sim: GrblSim, item: str) -> None:
    """Write one ``N=V`` setting through the bridge's own client side, waiting for the ``ok``."""
    number, _, value = item.partition("=")
    if not (number.isdigit() and value):
        raise SystemExit(f"--set {item!r}: expected N=V, e.g. 110=1440")
    with open(sim.port, "r+b", buffering=0) as port:
        tty.setraw(port.fileno())
        before = len(sim.received())
        port.write(f"${number}={value}\n".encode("ascii"))
        deadline = time.monotonic() + 10
        while not re.search(rb"(ok|error:\d+)\r\n", sim.received()[before:]):
            if time.monotonic() > deadline:
                raise SystemExit(f"no answer to ${number}={value}")
            time.sleep(0.02)
        answer = sim.received()[before:]
        if b"error:" in answer:
            raise SystemExit(f"${number}={value} refused: {answer.decode(errors='replace').strip()}")


if __name__ == "__main__":
    raise SystemExit(_cli())
