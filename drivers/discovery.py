"""What is attached: OAK cameras on USB (pyusb, Luxonis vendor id 03e7) and turntable controllers
on serial ports (pyserial; each USB serial port, and any port or pty named, is asked whether a
GRBL 1.1 controller answers on it).

Each finding says what it is and, when something is missing or unusable, how to fix it.
"""

from __future__ import annotations

import dataclasses
import glob
import os

LUXONIS_VENDOR_ID = 0x03E7
OAK_PRODUCTS = {0x2485: "OAK (unbooted, USB 2 boot loader)", 0xF63B: "OAK (booted)", 0xF63C: "OAK (boot loader)"}
UDEV_FIX = (
    'install the udev rule: echo \'SUBSYSTEM=="usb", ATTRS{idVendor}=="03e7", MODE="0666"\' | '
    "sudo tee /etc/udev/rules.d/80-movidius.rules && sudo udevadm control --reload-rules && sudo udevadm trigger"
)


@dataclasses.dataclass
class Finding:
    """One device (or one missing device): ``kind`` camera / turntable, ``status`` ok / missing /
    no-access / error, where it is, and what to do."""

    kind: str
    status: str
    name: str
    where: str = ""
    fix: str = ""
    details: tuple[str, ...] = ()  # more lines about what was found (e.g. its settings)

    def line(self) -> str:
        mark = {"ok": "found  ", "missing": "MISSING", "no-access": "NO ACCESS", "error": "ERROR  "}.get(
            self.status, self.status
        )
        out = f"{mark} {self.kind:9s} {self.name}" + (f"  [{self.where}]" if self.where else "")
        out += "".join(f"\n          {d}" for d in self.details)
        return out + (f"\n          fix: {self.fix}" if self.fix else "")


def usb_cameras() -> list[Finding]:
    """OAK devices on the USB bus (vendor 03e7), with whether this user may open them."""
    try:
        import usb.core
    except ImportError:
        return [Finding("camera", "error", "pyusb not installed", fix="pip install pyusb")]
    try:
        devices = list(usb.core.find(find_all=True, idVendor=LUXONIS_VENDOR_ID))
    except usb.core.NoBackendError:
        return [Finding("camera", "error", "no libusb backend for pyusb", fix="apt-get install libusb-1.0-0")]
    except (usb.core.USBError, OSError) as e:
        return [
            Finding(
                "camera",
                "error",
                f"USB bus not readable: {e}",
                fix="run as a user in the plugdev group, or check /dev/bus/usb is mounted",
            )
        ]
    out = []
    for d in devices:
        name = OAK_PRODUCTS.get(d.idProduct, f"Luxonis device {d.idProduct:04x}")
        where = f"bus {d.bus} address {d.address}"
        node = f"/dev/bus/usb/{d.bus:03d}/{d.address:03d}"
        if os.path.exists(node) and not os.access(node, os.R_OK | os.W_OK):
            out.append(Finding("camera", "no-access", name, where, fix=UDEV_FIX))
        else:
            out.append(Finding("camera", "ok", name, where))
    return out


def candidate_ports(extra: list[str] | tuple[str, ...] = ()) -> list[str]:
    """Serial ports that could be the turntable's controller: USB serial adapters and Arduinos
    (``/dev/ttyUSB*``, ``/dev/ttyACM*`` and what pyserial lists with a USB id), then ``extra``
    (e.g. a pty), each once, in that order."""
    from serial.tools import list_ports

    ports = sorted(glob.glob("/dev/ttyUSB*") + glob.glob("/dev/ttyACM*"))
    ports += [p.device for p in list_ports.comports() if p.hwid != "n/a"]  # n/a: bare on-board UARTs
    ports += list(extra)
    return list(dict.fromkeys(ports))


def boot_wait_for(port: str) -> float:
    """Host seconds to wait for a controller's boot banner after opening ``port``: an Arduino
    reboots when a port opens (DTR) and prints it within 1-2 s; a pseudo-terminal has no DTR line,
    so after a short wait the driver asks with a soft reset."""
    return 0.5 if os.path.realpath(port).startswith("/dev/pts/") else 2.5


def probe_grbl(port: str, boot_wait: float | None = None, timeout: float = 8.0) -> Finding:
    """Ask ``port`` for a GRBL 1.1 controller: its banner (an Arduino prints it when the port opens;
    else a soft reset, which an idle controller shrugs off), ``$I`` and ``$$``. The finding names
    the firmware and what its settings mean for the platter, or why nothing answered.

    A port another program holds through the driver is locked and left alone.
    """
    from drivers.turntable import Turntable, TurntableDisconnected, TurntableError
    from drivers.turntable.platter import PlatterLimits

    if not os.access(port, os.R_OK | os.W_OK) and os.path.exists(port):
        return Finding(
            "turntable",
            "no-access",
            "serial port",
            port,
            fix=f"add this user to the dialout group (sudo usermod -aG dialout $USER) or chmod {port}",
        )
    wait = boot_wait_for(port) if boot_wait is None else boot_wait
    table = Turntable(port, reconnect=False, boot_wait=wait, connect_timeout=timeout)
    try:
        info = table.connect()
        limits = PlatterLimits.from_settings(table.settings)
    except TurntableDisconnected as e:
        busy = "lock" in str(e).lower()
        return Finding(
            "turntable",
            "error",
            "in use by another program" if busy else "cannot open",
            port,
            fix="stop the program using it (a running station?)" if busy else str(e),
        )
    except (TurntableError, KeyError) as e:
        return Finding(
            "turntable",
            "error",
            "no GRBL 1.1 controller answers",
            port,
            fix=f"{e}; check it is the turntable controller, at 115200 baud, running GRBL 1.1",
        )
    finally:
        table.close()
    name = f"GRBL {info.version} (build {info.build_date}{', ' + info.user_text if info.user_text else ''})"
    options = limits.configure_options(360.0, 30.0)  # a capture's turn
    fix = f"to capture, let it turn faster: station turntable configure {port} {options}" if options else ""
    return Finding(
        "turntable",
        "ok",
        name,
        port,
        fix=fix,
        details=(*limits.describe(), limits.verdict(360.0, 30.0), *limits.warnings()),
    )


def discover(extra_ports: list[str] | tuple[str, ...] = ()) -> list[Finding]:
    """Everything attached, and what is missing with its fix; ``extra_ports`` are probed for a
    GRBL controller along with the USB serial ports."""
    cams = usb_cameras()
    found = cams or [
        Finding(
            "camera",
            "missing",
            "no OAK-D on USB",
            fix="plug the OAK-D into a USB 3 port; use --camera virtual:SUBJECT_DIR to work without it",
        )
    ]
    ports = [probe_grbl(p) for p in candidate_ports(extra_ports)]
    found += ports or [
        Finding(
            "turntable",
            "missing",
            "no serial port",
            fix="plug in the turntable controller's USB cable (or name a pty with --port); use --turntable simulated to work without it",
        )
    ]
    return found
