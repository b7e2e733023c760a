"""nxtfleet's orchestrator: everything about many bricks.

``from nxtfleet import Fleet`` gives the client API (orchestrator/fleet.py); it is
imported on first use so that ``nxtfleet bridge`` starts without it.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Fleet"]


def __getattr__(name: str) -> Any:
    if name == "Fleet":
        from .fleet import Fleet

        return Fleet
    raise AttributeError(name)
