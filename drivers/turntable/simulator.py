"""Simulated GRBL 1.1 turntable served on a pseudo-terminal, with a stable symlink and faults.

``SimulatedTurntable(link="/tmp/turntable")`` opens a pty, points ``link`` at its slave side
(``/dev/pts/N``) and runs :class:`~.firmware.Firmware` behind it in a thread, so any serial client
(pyserial, a terminal, the :class:`~.driver.Turntable` driver) talks GRBL to ``link`` as to a USB
controller. Like an Arduino running GRBL, the firmware reboots each time a client opens the port
(the DTR auto-reset), ``boot_delay`` host seconds later it prints its banner.

Time: simulated time runs ``time_scale`` times faster than the host's monotonic clock (``1.0`` is
real time; ``20`` turns a 30 s revolution into 1.5 s). Motion, homing and status values are in
simulated seconds; fault durations (the length of a disconnect) are host seconds, since they are
about the cable, which the host's timeouts see.

Faults (:meth:`SimulatedTurntable.inject`, or :class:`Faults` at construction):

- stall: the platter stops advancing while the status keeps saying ``Run`` (at once, or when the
  platter passes ``stall_at_deg``); cleared by a soft reset.
- disconnect: the pty is closed and the link removed for ``outage`` host seconds (at once, or when
  the platter passes ``disconnect_at_deg``), then a fresh pty appears at the same link path with the
  firmware in its power-up state (position 0, Alarm when homing is enabled).
- noise: garbage bytes around (or inside) the next N status reports.
- drop_ok: the next N ``ok`` answers are never sent.
- alarm: an asynchronous ``ALARM:N`` (the platter halts and the firmware locks).
- homing_alarm: every homing cycle fails with ``ALARM:N`` (8 or 9), then the ``ok`` of ``$H``,
  then a reset banner (0 makes homing work again).
- hang: the controller stops answering anything (the pty stays: a crashed board on a USB adapter)
  until it reboots (a client reopening the port, as the DTR reset does).
- corrupt: the next status reports damaged, one kind each (``byte``, ``cut``, ``digit``).

``factory=True`` boots the firmware with GRBL 1.1h's own defaults and a fresh EEPROM, as a new
controller (or grbl-sim) comes: ``$110=500`` deg/min, ``$120=10`` deg/s^2, homing off, no switch
(see :mod:`.firmware`).

Run it alone with ``python -m drivers.turntable.simulator --link PATH [--time-scale K]`` (or the
station CLI's ``station turntable-sim``); it serves until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import errno
import fcntl
import logging
import os
import select
import signal
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path

from .firmware import CORRUPTIONS, Firmware

log = logging.getLogger(__name__)


@dataclass
class Faults:
    """Faults armed when the simulator starts (angles in degrees, durations in host seconds)."""

    stall_at_deg: float | None = None
    disconnect_at_deg: float | None = None
    outage: float = 1.0
    noise: int = 0
    drop_ok: int = 0
    homing_alarm: int | None = None  # None: the firmware's own (factory: 8), 0: homing works


class SimulatedTurntable:
    """A GRBL 1.1 turntable on a pty at ``link`` (see the module docstring).

    ``time_scale``: simulated seconds per host second. ``settings``: GRBL ``$N`` values overriding
    :data:`~.firmware.DEFAULT_SETTINGS` (X in degrees), or :data:`~.firmware.FACTORY_SETTINGS`
    with ``factory``. ``boot_delay``: host seconds from a client opening the port to the banner.
    ``reset_on_open``: reboot when a client opens the port, as an Arduino does. ``seed``: for the
    noise bytes.
    """

    def __init__(
        self,
        link: str | os.PathLike[str],
        time_scale: float = 1.0,
        *,
        settings: dict[int, float] | None = None,
        faults: Faults | None = None,
        boot_delay: float = 0.1,
        reset_on_open: bool = True,
        seed: int = 0,
        factory: bool = False,
    ):
        if time_scale <= 0:
            raise ValueError(f"time_scale must be positive, got {time_scale}")
        self.link = Path(link)
        self.time_scale = float(time_scale)
        self.boot_delay = boot_delay
        self.reset_on_open = reset_on_open
        self.firmware = Firmware(settings, seed=seed, factory=factory)
        self._faults = faults or Faults()
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._running = False
        self._master: int | None = None
        self._attached = False
        self._boot_at: float | None = None  # host time the pending reboot prints its banner
        self._outage_until: float | None = None
        self._outage = self._faults.outage
        self._wake_r, self._wake_w = -1, -1
        self._t0 = time.monotonic()
        self.disconnects = 0  # how many simulated cable pulls so far
        self.connected = threading.Event()  # set while a pty is served at `link`

    # ------------------------------------------------------------------ public

    @property
    def port(self) -> str:
        """The path a serial client should open (the symlink)."""
        return str(self.link)

    def sim_time(self) -> float:
        """Simulated seconds since :meth:`start`."""
        return (time.monotonic() - self._t0) * self.time_scale

    def position_deg(self) -> float:
        """The true platter angle now (deg), for checking a client against the motor."""
        with self._lock:
            return self.firmware.position(self.sim_time())

    def position_at(self, t_host: float) -> float:
        """The true platter angle (deg) at host monotonic time ``t_host``: exact within the move in
        progress (its profile is analytic), so a virtual camera can ask for the angle at each
        exposure even when it gets round to it late."""
        with self._lock:
            return self.firmware.position((t_host - self._t0) * self.time_scale)

    def state(self) -> str:
        """The firmware state now, as a status report would print it."""
        with self._lock:
            self.firmware.advance(self.sim_time())
            return self.firmware.state_name()

    def start(self) -> "SimulatedTurntable":
        """Create the pty and the link, power the firmware up and start serving."""
        if self._running:
            return self
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._t0 = time.monotonic()
        f = self._faults
        with self._lock:
            self.firmware.stall_at_deg = f.stall_at_deg
            self.firmware.disconnect_at_deg = f.disconnect_at_deg
            self.firmware.noise = f.noise
            self.firmware.drop_ok = f.drop_ok
            if f.homing_alarm is not None:
                self.firmware.homing_alarm = f.homing_alarm or None
        self._open_pty()
        self._running = True
        self._thread = threading.Thread(target=self._serve, name=f"grbl-sim {self.link}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving, close the pty and remove the link."""
        if not self._running:
            return
        self._running = False
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)
        self._wake_r = self._wake_w = -1

    def __enter__(self) -> "SimulatedTurntable":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def inject(
        self,
        *,
        stall: bool | None = None,
        stall_at_deg: float | None = None,
        disconnect: float | None = None,
        disconnect_at_deg: float | None = None,
        outage: float | None = None,
        noise: int | None = None,
        drop_ok: int | None = None,
        alarm: int | None = None,
        homing_alarm: int | None = None,
        hang: bool | None = None,
        corrupt: tuple[str, ...] | list[str] | None = None,
    ) -> None:
        """Arm faults now.

        ``stall=True`` freezes the platter at once (``False`` frees it); ``stall_at_deg`` when it
        passes that angle. ``disconnect=S`` pulls the cable now for S host seconds;
        ``disconnect_at_deg`` when the platter passes that angle, for ``outage`` seconds.
        ``noise=N`` garbles the next N status reports, ``drop_ok=N`` swallows the next N ``ok``.
        ``alarm=N`` halts the platter and pushes ``ALARM:N`` (1 = hard limit) now.
        ``homing_alarm=N`` fails every homing cycle with ``ALARM:N`` (0: homing works).
        ``hang=True`` silences the controller (``False`` brings it back as it was).
        ``corrupt=("byte", "digit", ...)`` damages the next status reports, one kind each.
        """
        with self._lock:
            fw, now = self.firmware, self.sim_time()
            fw.advance(now)
            if stall is not None:
                fw.stall(now, stall)
            if stall_at_deg is not None:
                fw.stall_at_deg = stall_at_deg
            if outage is not None:
                self._outage = outage
            if disconnect_at_deg is not None:
                fw.disconnect_at_deg = disconnect_at_deg
            if disconnect is not None:
                self._begin_outage(disconnect)
            if noise is not None:
                fw.noise = noise
            if drop_ok is not None:
                fw.drop_ok = drop_ok
            if alarm is not None:
                self._write(fw.raise_alarm(alarm, now))
            if homing_alarm is not None:
                fw.homing_alarm = homing_alarm or None
            if hang is not None:
                fw.hung = hang
            if corrupt is not None:
                for kind in corrupt:
                    if kind not in CORRUPTIONS:
                        raise ValueError(f"unknown corruption {kind!r} (one of {CORRUPTIONS})")
                fw.corrupt.extend(corrupt)
        self._wake()

    # ------------------------------------------------------------------ pty

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, no \n -> \r\n: bytes pass untouched
        slave_name = os.ttyname(slave)
        # Close our slave end: the master then reports POLLHUP until a client opens the port,
        # which is how the firmware notices a "USB plug" and reboots like an Arduino.
        os.close(slave)
        fcntl.fcntl(master, fcntl.F_SETFL, fcntl.fcntl(master, fcntl.F_GETFL) | os.O_NONBLOCK)
        self.link.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(slave_name, tmp)
        os.replace(tmp, self.link)  # atomic: a client never sees a half-made link
        self._master = master
        self._attached = False
        self.connected.set()
        log.info("simulated GRBL turntable on %s -> %s", self.link, slave_name)

    def _close_pty(self) -> None:
        self.connected.clear()
        if self._master is not None:
            os.close(self._master)
            self._master = None
        self._attached = False
        try:
            if self.link.is_symlink():
                self.link.unlink()
        except FileNotFoundError:
            pass

    def _begin_outage(self, seconds: float) -> None:
        log.info("simulated cable pull for %.2f s", seconds)
        self._close_pty()
        self.disconnects += 1
        self._boot_at = None
        self._outage_until = time.monotonic() + seconds

    def _wake(self) -> None:
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except BlockingIOError:
                pass

    def _write(self, data: bytes) -> None:
        if not data or self._master is None or not self._attached:
            return  # nobody listening: like a UART with no cable, the bytes are lost
        try:
            os.write(self._master, data)
        except (BlockingIOError, OSError) as e:
            if e.errno not in (errno.EAGAIN, errno.EIO):
                raise
            log.debug("dropped %d output bytes (%s)", len(data), e)

    # ------------------------------------------------------------------ loop

    def _serve(self) -> None:
        poller = select.poll()
        poller.register(self._wake_r, select.POLLIN)
        registered: int | None = None
        while self._running:
            host_now = time.monotonic()
            with self._lock:
                fw = self.firmware
                if self._outage_until is not None:
                    if host_now >= self._outage_until:
                        self._outage_until = None
                        self._open_pty()
                        fw.power_on(self.sim_time())  # the board was unpowered
                        log.info("simulated cable plugged back")
                    timeout = 0.05
                else:
                    if self._boot_at is not None and host_now >= self._boot_at:
                        self._boot_at = None
                        self._write(fw.power_on(self.sim_time()))
                    self._write(fw.advance(self.sim_time()))
                    if fw.disconnect_requested:
                        fw.disconnect_requested = False
                        self._begin_outage(self._outage)
                    timeout = self._timeout(host_now)
            if registered != self._master:
                if registered is not None:
                    try:
                        poller.unregister(registered)
                    except KeyError:
                        pass
                registered = None
                if self._master is not None:
                    poller.register(self._master, select.POLLIN)
                    registered = self._master
            if not self._attached and registered is not None:
                # No client: the master would report POLLHUP continuously; look for a client
                # opening the port no more than 20 times a second instead of spinning.
                timeout = min(timeout, 0.05)
                events = dict(poller.poll(0))
                if not events.get(registered, 0) & select.POLLHUP:
                    self._on_client_open()
                    continue
                self._sleep(timeout)
                continue
            events = poller.poll(max(0, int(timeout * 1000)))
            for fd, mask in events:
                if fd == self._wake_r:
                    self._drain_wake()
                elif fd == registered:
                    if mask & select.POLLIN:
                        self._read_client()
                    elif mask & (select.POLLHUP | select.POLLERR):
                        log.info("client closed %s", self.link)
                        self._attached = False

    def _timeout(self, host_now: float) -> float:
        """Host seconds to sleep: until the next firmware event or reboot, at most 0.1 s."""
        timeout = 0.1
        event = self.firmware.next_event()
        if event is not None:
            timeout = min(timeout, max(0.0, (event - self.sim_time()) / self.time_scale))
        if self._boot_at is not None:
            timeout = min(timeout, max(0.0, self._boot_at - host_now))
        return timeout

    def _sleep(self, seconds: float) -> None:
        r, _, _ = select.select([self._wake_r], [], [], seconds)
        if r:
            self._drain_wake()

    def _drain_wake(self) -> None:
        try:
            while os.read(self._wake_r, 64):
                pass
        except BlockingIOError:
            pass

    def _on_client_open(self) -> None:
        with self._lock:
            self._attached = True
            log.info("client opened %s", self.link)
            if self.reset_on_open:
                # DTR reset: the board reboots; what the client sends meanwhile is lost, and the
                # banner comes when the boot is over.
                self._boot_at = time.monotonic() + self.boot_delay

    def _read_client(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as e:
            if e.errno != errno.EIO:
                raise
            self._attached = False  # the client closed the port
            return
        if not data:
            return
        with self._lock:
            if self._boot_at is not None:
                return  # still booting: the bootloader eats it
            self._write(self.firmware.receive(data, self.sim_time()))


def main(link: str, time_scale: float = 1.0, faults: Faults | None = None, factory: bool = False) -> int:
    """Serve a simulated turntable at ``link`` until SIGINT or SIGTERM (``factory``: with GRBL's
    own default settings); returns the exit status."""
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with SimulatedTurntable(link, time_scale, faults=faults, factory=factory) as sim:
            print(f"simulated GRBL 1.1 turntable at {sim.port} (time scale {time_scale:g}); Ctrl-C to stop", flush=True)
            while not stop.wait(0.5):
                pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


def _cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m drivers.turntable.simulator",
        description="Serve a simulated GRBL 1.1 turntable on a pseudo-terminal until stopped.",
    )
    parser.add_argument("--link", required=True, help="path of the symlink to the pty (the port to open)")
    parser.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per host second (default 1.0)")
    parser.add_argument("--stall-at", type=float, metavar="DEG", help="stall when the platter passes DEG")
    parser.add_argument("--disconnect-at", type=float, metavar="DEG", help="pull the cable when the platter passes DEG")
    parser.add_argument(
        "--outage", type=float, default=1.0, metavar="S", help="seconds the cable stays pulled (default 1.0)"
    )
    parser.add_argument("--noise", type=int, default=0, metavar="N", help="garble the first N status reports")
    parser.add_argument("--drop-ok", type=int, default=0, metavar="N", help="never send the first N ok")
    parser.add_argument(
        "--factory",
        action="store_true",
        help="GRBL 1.1h's own default settings ($110=500, $120=10, homing off), as a new controller comes",
    )
    parser.add_argument(
        "--homing-alarm", type=int, metavar="N", help="fail every homing cycle with ALARM:N (0: homing works)"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log connections and faults")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    faults = Faults(args.stall_at, args.disconnect_at, args.outage, args.noise, args.drop_ok, args.homing_alarm)
    return main(args.link, args.time_scale, faults, args.factory)


if __name__ == "__main__":
    raise SystemExit(_cli())
