"""The bridge's wall clock: deadlines (``@cmd/sync``) and sample times use this host's clock.

``NXTFLEET_CLOCK_OFFSET_MS`` shifts it, to rehearse hosts whose clocks disagree
(the orchestrator refuses a synchronized move when a bridge's clock is too far off).
"""

from __future__ import annotations

import os
import time

OFFSET_NS = int(float(os.environ.get("NXTFLEET_CLOCK_OFFSET_MS", "0")) * 1e6)


def now_ns() -> int:
    return time.time_ns() + OFFSET_NS
