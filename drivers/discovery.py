"""What is attached: OAK cameras on USB (pyusb, Luxonis vendor id 03e7) and serial ports (pyserial).

Each finding says what it is and, when something is missing or unusable, how to fix it.
"""

from __future__ import annotations

import dataclasses
import os

LUXONIS_VENDOR_ID = 0x03E7
OAK_PRODUCTS = {0x2485: "OAK (unbooted, USB 2 boot loader)", 0xF63B: "OAK (booted)", 0xF63C: "OAK (boot loader)"}
UDEV_FIX = (
    "install the udev rule: echo 'SUBSYSTEM==\"usb\", ATTRS{idVendor}==\"03e7\", MODE=\"0666\"' | "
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

    def line(self) -> str:
        mark = {"ok": "found  ", "missing": "MISSING", "no-access": "NO ACCESS", "error": "ERROR  "}.get(self.status, self.status)
        out = f"{mark} {self.kind:9s} {self.name}" + (f"  [{self.where}]" if self.where else "")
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
        return [Finding("camera", "error", f"USB bus not readable: {e}", fix="run as a user in the plugdev group, or check /dev/bus/usb is mounted")]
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


def serial_ports() -> list[Finding]:
    """Serial ports that could be the turntable's controller (USB serial adapters, Arduinos)."""
    from serial.tools import list_ports

    out = []
    for p in list_ports.comports():
        if p.hwid == "n/a":  # legacy on-board UARTs with nothing behind them
            continue
        desc = p.description or "serial port"
        if not os.access(p.device, os.R_OK | os.W_OK):
            out.append(Finding("turntable", "no-access", desc, p.device, fix=f"add this user to the dialout group (sudo usermod -aG dialout $USER) or chmod {p.device}"))
        else:
            out.append(Finding("turntable", "ok", desc, p.device))
    return out


def discover() -> list[Finding]:
    """Everything attached, and what is missing with its fix."""
    cams = usb_cameras()
    found = cams or [Finding("camera", "missing", "no OAK-D on USB", fix="plug the OAK-D into a USB 3 port; use --camera virtual:SUBJECT_DIR to work without it")]
    ports = serial_ports()
    found += ports or [Finding("turntable", "missing", "no serial port", fix="plug in the turntable controller's USB cable; use --turntable simulated to work without it")]
    return found
