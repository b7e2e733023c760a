"""``usb`` / ``usb:ID``: an NXT on USB, through pyusb.

The NXT is vendor 0x0694, product 0x0002, with one vendor-class interface:
bulk OUT 0x01 and bulk IN 0x82, 64-byte packets. One bulk transfer carries
one telegram, without the Bluetooth length prefix; a reply is one IN transfer.

``ID`` picks one of several attached bricks: its name (as GET_DEVICE_INFO
reports it) or its Bluetooth address, with or without colons, any case
(``usb:arm``, ``usb:00:16:53:0A:75:7B``, ``usb:0016530a757b``). An address is
first looked for in the USB serial numbers, which the firmware sets to the
Bluetooth address: that costs no telegram. Otherwise each brick is opened in
turn and asked GET_DEVICE_INFO. Without an ID, the first NXT found is used.

Options: ``?timeout=2`` (seconds, for every transfer) and ``?backend=NAME``.

``?backend=NAME`` names a pyusb backend registered with the link layer
(``register_usb_backend``): the simulator registers ``sim``, its in-process bricks on a
simulated USB bus, so that pyusb's real code path runs against them
(``usb:NAME?backend=sim``; nxtfleet/bridge/sim/usb_backend.py). ``backend=`` given as an
object from Python is any pyusb backend. Without it pyusb picks its default (libusb 1.0).

On Linux, a user needs the rights to open the device: install
``bridge/link/70-nxtfleet.rules`` (see that file).
"""

from __future__ import annotations

import contextlib
import errno
import math
import re
import time
from typing import Any

import usb.core
import usb.util
from usb.core import USBError, USBTimeoutError

from ..protocol import NxtError, command, decode_reply, encode_request
from . import USB_BACKENDS, resolve
from .base import DEFAULT_TIMEOUT, Link, LinkError, LinkLost, LinkTimeout, LinkURLError

NXT_IDS = {"idVendor": 0x0694, "idProduct": 0x0002}
PACKET = 64  # bytes: the NXT's endpoint size and its largest telegram
INTERFACE = 0
UDEV_HINT = ("install the udev rule: sudo cp bridge/link/70-nxtfleet.rules /etc/udev/rules.d/ "
             "&& sudo udevadm control --reload-rules && sudo udevadm trigger, then replug the NXT")
NO_LIBUSB = ("pyusb found no USB backend: libusb 1.0 is missing. Install it (Debian/Ubuntu: "
             "sudo apt install libusb-1.0-0; Fedora: sudo dnf install libusb1; macOS: "
             "brew install libusb; Windows: put libusb-1.0.dll on PATH and give the NXT the "
             "WinUSB driver, e.g. with Zadig)")
_DEVICE_INFO = command("get_device_info")


def address_key(text: str) -> str | None:
    """12 upper-case hex digits if ``text`` is a Bluetooth address (colons optional)."""
    digits = text.replace(":", "").replace("-", "")
    return digits.upper() if re.fullmatch(r"[0-9A-Fa-f]{12}", digits) else None


def with_colons(key: str) -> str:
    return ":".join(key[i:i + 2] for i in range(0, 12, 2))


def _ms(seconds: float) -> int:
    return max(1, math.ceil(seconds * 1000))  # libusb takes 0 ms as "wait forever"


def usb_error(url: str, e: USBError, doing: str) -> LinkError:
    """The link error for a pyusb error: LinkTimeout for a timeout, else LinkLost."""
    if isinstance(e, USBTimeoutError) or e.errno == errno.ETIMEDOUT:
        return LinkTimeout(f"{url}: {doing}: no answer in time ({e})")
    why = {
        errno.ENODEV: "the NXT is gone (unplugged or switched off)",
        errno.ENOENT: "the NXT is gone or not configured",
        errno.EIO: "USB input/output error (cable, hub or a brick in trouble)",
        errno.EACCES: f"permission denied; {UDEV_HINT}",
        errno.EBUSY: "the NXT is in use by another program (another bridge or nxt-python?)",
        errno.EPIPE: "the NXT stalled the endpoint",
    }.get(e.errno, "USB error")
    return LinkLost(f"{url}: {doing}: {why} ({e})")


def _list_nxts(backend: Any, url: str) -> list[usb.core.Device]:
    try:
        return list(usb.core.find(find_all=True, backend=backend, **NXT_IDS))
    except usb.core.NoBackendError:
        raise LinkLost(f"{url}: {NO_LIBUSB}") from None
    except USBError as e:
        raise usb_error(url, e, "listing USB devices") from e


def _serial(dev: usb.core.Device) -> str | None:
    """The USB serial number (the brick's Bluetooth address), None if unreadable."""
    try:
        return usb.util.get_string(dev, dev.iSerialNumber) if dev.iSerialNumber else None
    except (USBError, ValueError, NotImplementedError):
        return None  # e.g. no permission to open the device: the fallback will say so


def _where(dev: usb.core.Device) -> str:
    return f"bus {dev.bus} address {dev.address}"


def named_backend(url: str, name: str, target: str | None) -> tuple[Any, str | None]:
    """(pyusb backend, target) of a registered backend NAME: for a URL's ``target``, or
    None to list the bricks on it."""
    if name not in USB_BACKENDS:
        known = " or ".join(f"backend={n}" for n in USB_BACKENDS) or "no named backend"
        raise LinkURLError(f"link {url!r}: unknown backend {name!r}; use {known} (registered),"
                           " or leave it out for libusb")
    return resolve(USB_BACKENDS[name])(target)


class _Opened:
    """One claimed NXT: its device and bulk endpoints."""

    def __init__(self, dev: usb.core.Device, url: str, timeout: float) -> None:
        self.dev, self.url, self.timeout = dev, url, timeout
        # No dev.reset() here, though nxt-python resets the brick before configuring
        # it (except on Windows). A reset is optional: it only helps a brick left in
        # a bad state by a crashed client, while it costs time, breaks the session of
        # any other program using the brick, and can make the host re-enumerate the
        # device, which invalidates the handle (libusb then says NOT_FOUND). A brick
        # in a bad state shows up as LinkLost or LinkTimeout; the bridge reopens.
        try:
            dev.set_configuration()
            usb.util.claim_interface(dev, INTERFACE)
            intf = dev.get_active_configuration()[(INTERFACE, 0)]
            bulk = {usb.util.endpoint_direction(ep.bEndpointAddress): ep for ep in intf
                    if usb.util.endpoint_type(ep.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK}
        except USBError as e:
            self.release()
            raise usb_error(url, e, f"opening the NXT at {_where(dev)}") from e
        if usb.util.ENDPOINT_OUT not in bulk or usb.util.ENDPOINT_IN not in bulk:
            self.release()
            raise LinkLost(f"{url}: the device at {_where(dev)} has no bulk IN/OUT endpoints")
        self.out, self.inp = bulk[usb.util.ENDPOINT_OUT], bulk[usb.util.ENDPOINT_IN]

    def device_info(self) -> tuple[str, str]:
        """(name, Bluetooth address) by GET_DEVICE_INFO."""
        deadline = time.monotonic() + self.timeout
        try:
            self.out.write(encode_request("get_device_info"), _ms(self.timeout))
            while True:  # skip a stale reply an earlier client left on the IN endpoint
                reply = self.inp.read(PACKET, _ms(deadline - time.monotonic())).tobytes()
                if reply[:2] == bytes((0x02, _DEVICE_INFO.opcode)):
                    break
        except USBError as e:
            raise usb_error(self.url, e, f"asking the NXT at {_where(self.dev)} its name") from e
        try:
            info = decode_reply(_DEVICE_INFO, reply)
        except NxtError as e:  # a malformed reply, or an error status
            raise LinkLost(f"{self.url}: bad GET_DEVICE_INFO reply from {_where(self.dev)}: "
                           f"{e}") from e
        return info["brick_name"], info["bt_address"]

    def release(self) -> None:
        with contextlib.suppress(USBError):
            usb.util.release_interface(self.dev, INTERFACE)
        with contextlib.suppress(USBError):
            usb.util.dispose_resources(self.dev)


class UsbLink(Link):
    scheme = "usb"
    type = "usb"

    def __init__(self, url: str, target: str = "", timeout: float = DEFAULT_TIMEOUT,
                 backend: Any = None) -> None:
        super().__init__(url, timeout)
        if isinstance(backend, str):
            backend, named = named_backend(url, backend, target)
            target = named or target
        self.target = target
        opened = self._select(_list_nxts(backend, url), target)
        self.device = opened.dev
        self._opened = opened
        self._out, self._in = opened.out, opened.inp

    def _select(self, devices: list[usb.core.Device], target: str) -> _Opened:
        if not devices:
            raise LinkLost(f"{self.url}: no NXT on USB (0694:0002); is it plugged in and "
                           "switched on?")
        if not target:
            return _Opened(devices[0], self.url, self.timeout)
        key = address_key(target)
        serials = [_serial(dev) for dev in devices]
        if key is not None:
            for dev, serial in zip(devices, serials, strict=True):
                if serial is not None and serial.upper() == key:
                    return _Opened(dev, self.url, self.timeout)
        found = []
        for dev, serial in zip(devices, serials, strict=True):
            if key is not None and serial is not None and address_key(serial):
                found.append(f"{with_colons(serial.upper())} ({_where(dev)})")
                continue  # its address is known and is not the one asked for
            try:
                opened = _Opened(dev, self.url, self.timeout)
            except LinkError as e:
                found.append(f"{_where(dev)}: {e}")
                continue
            try:
                name, address = opened.device_info()
            except LinkError as e:
                opened.release()
                found.append(f"{_where(dev)}: {e}")
                continue
            if name == target or address_key(address) == key:
                return opened
            opened.release()
            found.append(f"{name!r} {address} ({_where(dev)})")
        raise LinkLost(f"{self.url}: no NXT named or with the address {target!r} on USB; "
                       "found: " + "; ".join(found))

    def send(self, telegram: bytes) -> None:
        try:
            self._out.write(telegram, _ms(self.timeout))
        except USBError as e:
            raise usb_error(self.url, e, f"sending opcode 0x{telegram[1]:02X}") from e

    def recv(self, timeout: float) -> bytes:
        try:
            return self._in.read(PACKET, _ms(timeout)).tobytes()
        except USBError as e:
            raise usb_error(self.url, e, "waiting for a reply") from e

    def close(self) -> None:
        if not self.closed:
            super().close()
            self._opened.release()


def find_bricks(backend: Any = None, *, names: bool = False,
                timeout: float = DEFAULT_TIMEOUT) -> list[dict[str, Any]]:
    """The NXTs on USB, for ``nxtfleet scan``: one dict per brick.

    Keys: ``serial`` (the USB serial number, None if unreadable), ``bt_address``
    (from the serial, ``00:16:53:…``, or None), ``bus`` and ``address`` (where
    the device sits on USB), ``url`` (a link URL that opens this brick). Costs
    no telegram unless ``names``: then each brick is opened and asked
    GET_DEVICE_INFO, adding ``name`` (and ``bt_address`` if the serial was
    unreadable), or ``error`` when it cannot be opened.
    """
    if isinstance(backend, str):
        backend, _ = named_backend("usb", backend, None)
    bricks = []
    for dev in _list_nxts(backend, "usb"):
        serial = _serial(dev)
        key = address_key(serial) if serial else None
        entry: dict[str, Any] = {"serial": serial, "bt_address": key and with_colons(key),
                                 "bus": dev.bus, "address": dev.address}
        if names:
            try:
                opened = _Opened(dev, "usb", timeout)
                try:
                    entry["name"], address = opened.device_info()
                    entry["bt_address"] = entry["bt_address"] or address
                finally:
                    opened.release()
            except LinkError as e:
                entry["error"] = str(e)
        entry["url"] = f"usb:{entry['bt_address']}" if entry["bt_address"] else "usb"
        bricks.append(entry)
    return bricks
