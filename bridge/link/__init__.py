"""Links to bricks, picked by a URL-like name (as pyserial's ``serial_for_url``).

=========================  ===============================================
``usb`` / ``usb:ID``       pyusb; ID is the brick's name or Bluetooth address
``serial:PATH``            a serial device (/dev/rfcomm0), Bluetooth framing
``bt:AA:BB:CC:DD:EE:FF``   an RFCOMM socket (Linux), Bluetooth framing
``tcp:HOST:PORT``          an nxt-server (nxt-python's socket protocol)
=========================  ===============================================

Options follow a ``?``: ``usb?timeout=2``, ``tcp:pi.local:2727?timeout=3``. Each scheme
declares its options as data (:class:`Option`: name, type, allowed values), so a URL is
checked before the link opens, and before anything starts from a fleet file
(``check_options``, ``check_url``); a backend may check more itself (``Link.check_options``).

Each scheme is one entry of a registry: a backend named by ``module:Class`` (imported
on first use, so pyusb loads only for ``usb:``) or the class itself. Backends that live
elsewhere register themselves, as pyserial's URL handlers do: the simulator adds
``sim`` / ``sim:NAME`` (nxtfleet/bridge/sim/__init__.py), and nothing here knows it.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl

from .base import DEFAULT_TIMEOUT, Link, LinkError, LinkLost, LinkTimeout, LinkURLError


@dataclass(frozen=True)
class Option:
    """One ``?name=value`` option of a scheme: its type (str, int or float) and, when it
    has them, its allowed values (or a function giving them, for a registry that grows)."""

    name: str
    type: type = str
    choices: tuple[str, ...] | Callable[[], Iterable[str]] = ()

    def allowed(self) -> tuple[str, ...]:
        return tuple(self.choices() if callable(self.choices) else self.choices)

    def check(self, value: str) -> None:
        """ValueError saying what is wrong with ``value``."""
        if (allowed := self.allowed()) and value not in allowed:
            raise ValueError(f"unknown {self.name} {value!r} (expected {', '.join(allowed)})")
        try:
            self.type(value)
        except ValueError:
            kind = {int: "a whole number", float: "a number"}.get(self.type, self.type.__name__)
            raise ValueError(f"{self.name}={value!r}: expected {kind}") from None


TIMEOUT = Option("timeout", float)  # every scheme's: seconds for each reply


@dataclass(frozen=True)
class Scheme:
    backend: str | type[Link]  # "package.module:Class", or the class
    example: str = ""  # a target, when the scheme needs one ("/dev/rfcomm0")
    options: tuple[Option, ...] | None = None  # None: not declared, passed on unchecked


SCHEMES: dict[str, Scheme] = {}


def register(scheme: str, backend: str | type[Link], example: str = "",
             first: bool = False, options: Iterable[Option] | None = None) -> None:
    """Serve ``scheme:`` links with ``backend``; ``example`` makes a target required.
    ``first`` lists the scheme before those registered so far (in messages and docs).
    ``options``: the ``?`` options its links take besides ``timeout`` (every link's)."""
    declared = None if options is None else (TIMEOUT, *options)
    entry = {scheme: Scheme(backend, example, declared)}
    rest = {s: e for s, e in SCHEMES.items() if s != scheme}
    SCHEMES.clear()
    SCHEMES.update({**entry, **rest} if first else {**rest, **entry})


# ``usb:…?backend=NAME``: NAME -> factory(target) -> (pyusb backend, target to open), or
# factory(None) -> (backend, None) to list the bricks on it ("module:function" or it)
USB_BACKENDS: dict[str, str | Callable[[str | None], tuple[Any, str | None]]] = {}

for _scheme, _backend, _example, _options in (
    ("usb", "usb:UsbLink", "", (Option("backend", choices=lambda: tuple(USB_BACKENDS)),)),
    ("serial", "serial:SerialLink", "/dev/rfcomm0", (Option("baudrate", int),)),
    ("bt", "bt:BluetoothLink", "00:16:53:AA:BB:CC", (Option("channel", int),)),
    ("tcp", "tcp:TcpLink", "127.0.0.1:2727", ()),
):
    register(_scheme, f"{__name__}.{_backend}", _example, options=_options)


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


def check_options(scheme: str, options: dict[str, str]) -> None:
    """ValueError for an option the scheme does not declare (naming the closest one) or a
    value it does not take; nothing to check for a scheme that declares none."""
    declared = SCHEMES[scheme].options
    if declared is None:
        return
    by_name = {o.name: o for o in declared}
    for name, value in options.items():
        if name not in by_name:
            close = difflib.get_close_matches(name, by_name, 1)
            hint = f", did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"unknown option {name!r}{hint} (a {scheme}: link takes "
                             f"{', '.join(by_name)})")
        by_name[name].check(value)


def check_url(url: str, backend_checks: bool = True) -> None:
    """LinkURLError if a URL names no backend, does not parse, has an option its scheme
    does not declare or a value it does not take, or (``backend_checks``, which imports
    the backend) options its backend refuses (e.g. a ``program`` a simulated brick cannot
    hold)."""
    scheme, target, options = parse_url(url)
    try:
        check_options(scheme, options)
        if backend_checks:
            backend(scheme).check_options(target, options)
    except ValueError as e:
        raise LinkURLError(f"link {url!r}: {e}") from None


def open_link(url: str, **options: Any) -> Link:
    """Open the link a URL names; keyword options override the URL's ``?options``."""
    scheme, target, url_options = parse_url(url)
    try:
        check_options(scheme, url_options)
    except ValueError as e:
        raise LinkURLError(f"link {url!r}: {e}") from None
    merged: dict[str, Any] = {**url_options, **options}
    if "timeout" in merged:
        merged["timeout"] = float(merged["timeout"])
    try:
        return backend(scheme)(url, target, **merged)
    except TypeError as e:
        raise LinkURLError(f"link {url!r}: {e}") from None


__all__ = ["DEFAULT_TIMEOUT", "SCHEMES", "TIMEOUT", "USB_BACKENDS", "Link", "LinkError",
           "LinkLost", "LinkTimeout", "LinkURLError", "Option", "Scheme", "backend",
           "check_options", "check_url", "open_link", "parse_url", "register",
           "register_usb_backend", "resolve"]
