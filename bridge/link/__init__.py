"""Links to bricks, picked by a URL-like name (as pyserial's ``serial_for_url``).

=========================  ===============================================
``usb`` / ``usb:ID``       pyusb; ID is the brick's name or Bluetooth address
``serial:PATH``            a serial device (/dev/rfcomm0), Bluetooth framing
``bt:AA:BB:CC:DD:EE:FF``   an RFCOMM socket (Linux), Bluetooth framing
``tcp:HOST:PORT``          an nxt-server (nxt-python's socket protocol)
=========================  ===============================================

Options follow a ``?``: ``usb?timeout=2``, ``tcp:pi.local:2727?timeout=3``; a backend
checks its own before the link opens (``check_url``).

Each scheme is one entry of a registry: a backend named by ``module:Class`` (imported
on first use, so pyusb loads only for ``usb:``) or the class itself. Backends that live
elsewhere register themselves, as pyserial's URL handlers do: the simulator adds
``sim`` / ``sim:NAME`` (nxtfleet/bridge/sim/__init__.py), and nothing here knows it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl

from .base import DEFAULT_TIMEOUT, Link, LinkError, LinkLost, LinkTimeout, LinkURLError


@dataclass(frozen=True)
class Scheme:
    backend: str | type[Link]  # "package.module:Class", or the class
    example: str = ""  # a target, when the scheme needs one ("/dev/rfcomm0")


SCHEMES: dict[str, Scheme] = {}


def register(scheme: str, backend: str | type[Link], example: str = "",
             first: bool = False) -> None:
    """Serve ``scheme:`` links with ``backend``; ``example`` makes a target required.
    ``first`` lists the scheme before those registered so far (in messages and docs)."""
    entry = {scheme: Scheme(backend, example)}
    rest = {s: e for s, e in SCHEMES.items() if s != scheme}
    SCHEMES.clear()
    SCHEMES.update({**entry, **rest} if first else {**rest, **entry})


for _scheme, _backend, _example in (
    ("usb", "usb:UsbLink", ""),
    ("serial", "serial:SerialLink", "/dev/rfcomm0"),
    ("bt", "bt:BluetoothLink", "00:16:53:AA:BB:CC"),
    ("tcp", "tcp:TcpLink", "127.0.0.1:2727"),
):
    register(_scheme, f"{__name__}.{_backend}", _example)


# ``usb:…?backend=NAME``: NAME -> factory(target) -> (pyusb backend, target to open), or
# factory(None) -> (backend, None) to list the bricks on it ("module:function" or it)
USB_BACKENDS: dict[str, str | Callable[[str | None], tuple[Any, str | None]]] = {}


def register_usb_backend(name: str, factory: str | Callable[[str | None],
                                                           tuple[Any, str | None]]) -> None:
    USB_BACKENDS[name] = factory


def resolve(target: str | Callable[..., Any] | type[Link]) -> Any:
    """What a registry entry names: ``module:attr`` imported, or the object itself."""
    if isinstance(target, str):
        module, _, attr = target.partition(":")
        return getattr(importlib.import_module(module), attr)
    return target


def parse_url(url: str) -> tuple[str, str, dict[str, str]]:
    """(scheme, target, options) of a link URL; LinkURLError if it names no backend."""
    base, _, query = url.partition("?")
    scheme, _, target = base.partition(":")
    if scheme not in SCHEMES:
        raise LinkURLError(f"link {url!r}: unknown kind {scheme!r}; use one of "
                           + ", ".join(f"{s}:" for s in SCHEMES))
    example = SCHEMES[scheme].example
    if example and not target:
        raise LinkURLError(f"link {url!r}: {scheme}: needs a target, e.g. {scheme}:{example}")
    try:
        options = dict(parse_qsl(query, strict_parsing=True)) if query else {}
    except ValueError:
        raise LinkURLError(f"link {url!r}: options must look like ?key=value&key=value") from None
    return scheme, target, options


def backend(scheme: str) -> type[Link]:
    return resolve(SCHEMES[scheme].backend)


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


__all__ = ["DEFAULT_TIMEOUT", "SCHEMES", "USB_BACKENDS", "Link", "LinkError", "LinkLost",
           "LinkTimeout", "LinkURLError", "Scheme", "backend", "check_url", "open_link",
           "parse_url", "register", "register_usb_backend", "resolve"]
