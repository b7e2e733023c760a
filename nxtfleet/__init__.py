"""nxtfleet: drive a fleet of LEGO MINDSTORMS NXT bricks over Zenoh.

The one import name of the distribution. The repository keeps its two halves as
top-level folders, linked here: ``nxtfleet.bridge`` (everything that touches one
brick) and ``nxtfleet.orchestrator`` (everything about many). ``from nxtfleet
import Fleet`` is the client API; it is imported on first use, so that a bridge
process never loads the orchestrator.
"""

from __future__ import annotations

from typing import Any

from ._version import __version__

__all__ = ["Fleet", "__version__"]


def __getattr__(name: str) -> Any:
    if name == "Fleet":
        from .orchestrator.fleet import Fleet

        return Fleet
    raise AttributeError(f"module 'nxtfleet' has no attribute {name!r}")
