"""Links to bricks, picked by a URL-like name (as pyserial's ``serial_for_url``).

=========================  ===============================================
``sim`` / ``sim:NAME``     a simulated brick inside this process
``usb`` / ``usb:ID``       pyusb; ID is the brick's name or Bluetooth address
``serial:PATH``            a serial device (/dev/rfcomm0), Bluetooth framing
``bt:AA:BB:CC:DD:EE:FF``   an RFCOMM socket (Linux), Bluetooth framing
``tcp:HOST:PORT``          an nxt-server (nxt-python's socket protocol)
=========================  ===============================================

Options follow a ``?``: ``sim:arm?profile=bluetooth&seed=3``, ``usb?timeout=2``,
``sim:arm?program=line.rxe,probe.rxe`` (files preloaded into a new simulated brick).
"""

from __future__ import annotations

import importlib
from typing import Any
from urllib.parse import parse_qsl

from .base import DEFAULT_TIMEOUT, Link, LinkError, LinkLost, LinkTimeout, LinkURLError

BACKENDS = {
    "sim": "nxtfleet.bridge.link.sim:SimLink",
    "usb": "nxtfleet.bridge.link.usb:UsbLink",
    "serial": "nxtfleet.bridge.link.serial:SerialLink",
    "bt": "nxtfleet.bridge.link.bt:BluetoothLink",
    "tcp": "nxtfleet.bridge.link.tcp:TcpLink",
}


def parse_url(url: str) -> tuple[str, str, dict[str, str]]:
    """(scheme, target, options) of a link URL; LinkURLError if it names no backend."""
    base, _, query = url.partition("?")
    scheme, _, target = base.partition(":")
    if scheme not in BACKENDS:
        raise LinkURLError(f"link {url!r}: unknown kind {scheme!r}; use one of "
                           + ", ".join(f"{s}:" for s in BACKENDS))
    if scheme in ("serial", "bt", "tcp") and not target:
        raise LinkURLError(f"link {url!r}: {scheme}: needs a target, e.g. "
                           + {"serial": "serial:/dev/rfcomm0", "bt": "bt:00:16:53:AA:BB:CC",
                              "tcp": "tcp:127.0.0.1:2727"}[scheme])
    try:
        options = dict(parse_qsl(query, strict_parsing=True)) if query else {}
    except ValueError:
        raise LinkURLError(f"link {url!r}: options must look like ?key=value&key=value") from None
    return scheme, target, options


def backend(scheme: str) -> type[Link]:
    module, _, cls = BACKENDS[scheme].partition(":")
    return getattr(importlib.import_module(module), cls)


def check_url(url: str) -> None:
    """LinkURLError if a URL names no backend, does not parse, or has options its backend
    refuses (e.g. a ``program`` a simulated brick cannot hold)."""
    scheme, target, options = parse_url(url)
    try:
        backend(scheme).check_options(target, options)
    except ValueError as e:
        raise LinkURLError(f"link {url!r}: {e}") from None


def open_link(url: str, **options: Any) -> Link:
    """Open the link a URL names; keyword options override the URL's ``?options``."""
    scheme, target, url_options = parse_url(url)
    merged: dict[str, Any] = {**url_options, **options}
    if "timeout" in merged:
        merged["timeout"] = float(merged["timeout"])
    try:
        return backend(scheme)(url, target, **merged)
    except TypeError as e:
        raise LinkURLError(f"link {url!r}: {e}") from None


__all__ = ["BACKENDS", "DEFAULT_TIMEOUT", "Link", "LinkError", "LinkLost", "LinkTimeout",
           "LinkURLError", "backend", "check_url", "open_link", "parse_url"]
