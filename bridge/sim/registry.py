"""Simulated bricks living in this process, by name (link URL ``sim:NAME``)."""

from __future__ import annotations

import threading
from typing import Any

from .brick import SimBrick
from .wire import Wire

_lock = threading.Lock()
_wires: dict[str, Wire] = {}


def wire_for(name: str = "NXT", profile: str = "none", seed: int = 0, **brick: Any) -> Wire:
    """The wire to the in-process brick ``name``, created on first use."""
    with _lock:
        if name not in _wires:
            _wires[name] = Wire(SimBrick(name, **brick), profile, seed)
        return _wires[name]


def known(name: str) -> bool:
    """Whether this process has made the brick ``name`` already."""
    with _lock:
        return name in _wires


def forget(name: str | None = None) -> None:
    """Remove one simulated brick (or all): the next ``wire_for`` makes a fresh one."""
    with _lock:
        if name is None:
            _wires.clear()
        else:
            _wires.pop(name, None)


def all_wires() -> list[Wire]:
    """The wires of every in-process brick, in the order they were made."""
    with _lock:
        return list(_wires.values())
