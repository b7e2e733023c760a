"""``nxtfleet scan``: the NXTs on USB, and those paired over Bluetooth (Linux)."""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from typing import Any

from nxtfleet.bridge.contract import keys
from nxtfleet.tool import UsageError

from .. import ui
from .options import describe, seconds

LEGO_OUI = "00:16:53"  # the Bluetooth address prefix of every NXT
BLUETOOTHCTL_TIMEOUT_S = 3.0
SIM_USB_BRICKS = ("arm", "base")  # scan --usb-backend sim: these simulated bricks
_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x01|\x02")
_BT_DEVICE = re.compile(r"Device\s+([0-9A-Fa-f]{2}(?::[0-9A-Fa-f]{2}){5})\s*(.*)$")


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "List the NXTs plugged in on USB (name, Bluetooth address, where on the "
                "bus, the link URL to put in fleet.yaml) and, on Linux, the NXTs paired "
                "over Bluetooth (from bluetoothctl). Opening a brick that a bridge already "
                "holds fails; its row says so.",
             "  nxtfleet scan\n"
             "  nxtfleet scan --usb-backend sim      # no brick here: two simulated ones\n")
    p.add_argument("--timeout", type=seconds, default=1.0, metavar="S",
                   help="USB transfer timeout (default 1)")
    p.add_argument("--usb-backend", default=None, metavar="NAME",
                   help="the pyusb backend to search with (sim: simulated bricks "
                        f"{' and '.join(SIM_USB_BRICKS)}, to try scan without hardware)")

def _usb_backend(name: str | None) -> Any:
    if name is None:
        return None
    if name != "sim":
        raise UsageError(f"unknown USB backend {name!r} (only sim)")
    from nxtfleet.bridge.sim.registry import wire_for
    from nxtfleet.bridge.sim.usb_backend import SimUsbBackend

    return SimUsbBackend([wire_for(n) for n in SIM_USB_BRICKS])


def usb_rows(bricks: list[dict[str, Any]]) -> list[list[str]]:
    names = [b.get("name") for b in bricks]
    rows = []
    for b in bricks:
        name = b.get("name")
        unique = name and names.count(name) == 1 and keys.BRICK_NAME.match(name)
        rows.append([name or "?", b.get("bt_address") or "?",
                     f"bus {b['bus']} address {b['address']}",
                     f"usb:{name}" if unique else b["url"],
                     b["error"] if b.get("error") else ""])
    return rows


def paired_nxts() -> tuple[list[tuple[str, str]], str | None]:
    """(address, name) of the NXTs bluetoothctl lists as paired; or why there are none."""
    if not sys.platform.startswith("linux"):
        return [], ("Bluetooth: listing paired bricks needs bluetoothctl (Linux); pair the "
                    "NXT in the system's Bluetooth settings and use bt:ADDRESS")
    exe = shutil.which("bluetoothctl")
    if exe is None:
        return [], "Bluetooth: bluetoothctl not found"
    why = "no answer"
    for argv in ([exe, "devices", "Paired"], [exe, "paired-devices"]):  # new, old BlueZ
        try:
            done = subprocess.run(argv, capture_output=True, text=True, errors="replace",
                                  stdin=subprocess.DEVNULL, timeout=BLUETOOTHCTL_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            return [], (f"Bluetooth: bluetoothctl did not answer in "
                        f"{BLUETOOTHCTL_TIMEOUT_S:g} s (is bluetoothd running?)")
        except OSError as e:
            return [], f"Bluetooth: cannot run bluetoothctl: {e.strerror}"
        out = _ANSI.sub("", done.stdout)
        if done.returncode != 0 or "Invalid command" in out:
            lines = (done.stderr or out).strip().splitlines()
            why = lines[-1] if lines else f"exit status {done.returncode}"
            continue
        found = []
        for line in out.splitlines():
            m = _BT_DEVICE.search(line)
            if m and m.group(1).upper().startswith(LEGO_OUI):
                found.append((m.group(1).upper(), m.group(2).strip()))
        return list(dict.fromkeys(found)), None
    return [], f"Bluetooth: bluetoothctl failed: {why}"


def find_usb(backend: str | None, timeout: float) -> tuple[list[dict[str, Any]], str | None]:
    """The NXTs on USB (find_bricks' dicts, ``link`` added: the URL for fleet.yaml), or
    why none could be listed."""
    from nxtfleet.bridge.link import LinkError
    from nxtfleet.bridge.link.usb import find_bricks

    try:
        bricks = find_bricks(_usb_backend(backend), names=True, timeout=timeout)
    except LinkError as e:
        return [], str(e).removeprefix("usb: ")
    for b, row in zip(bricks, usb_rows(bricks), strict=True):
        b["link"] = row[3]
    return bricks, None


def run(args: argparse.Namespace) -> int:
    bricks, usb_problem = find_usb(args.usb_backend, args.timeout)
    if bricks:
        rows = usb_rows(bricks)
        columns = ["name", "Bluetooth address", "USB", "link"]
        if any(r[-1] for r in rows):
            columns.append("note")
        else:
            rows = [r[:-1] for r in rows]
        ui.table("NXT bricks on USB", columns, rows)
    elif usb_problem:
        ui.say(f"USB: {usb_problem}")
    else:
        ui.say("USB: no NXT found (plugged in and switched on? On Linux a user needs the "
               "udev rule bridge/link/70-nxtfleet.rules)")
    paired, bt_problem = paired_nxts()
    if paired:
        ui.table("NXT bricks paired over Bluetooth", ["name", "Bluetooth address", "link"],
                 [[name or "?", address, f"bt:{address}"] for address, name in paired])
    elif bt_problem:
        ui.say(bt_problem)
    else:
        ui.say(f"Bluetooth: no paired NXT ({LEGO_OUI}:…); pair one with bluetoothctl "
               "(PIN 1234 by default)")
    if not bricks and not paired:
        ui.say("no brick found")
    return 0
