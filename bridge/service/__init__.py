"""The bridge service: one brick on Zenoh, split by concern (server.py says which).

``Bridge`` (server.py) and ``Rates`` (telemetry.py) are what ``nxtfleet bridge`` and the
tests start; ``MAX_QUEUED`` (commands.py) is the most user commands waiting for the link.
"""

from .commands import MAX_QUEUED
from .server import Bridge
from .telemetry import Rates

__all__ = ["MAX_QUEUED", "Bridge", "Rates"]
