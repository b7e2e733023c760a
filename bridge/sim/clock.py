"""Time for the simulated firmware: the real clock, or one a test advances by hand."""

from __future__ import annotations

import threading
import time


class Clock:
    """Monotonic seconds for the firmware model; wall nanoseconds for arrival records."""

    def now(self) -> float:
        return time.monotonic()

    def wall_ns(self) -> int:
        return time.time_ns()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class ManualClock(Clock):
    """A clock that moves only when told: deterministic firmware tests."""

    def __init__(self, start: float = 0.0, wall_ns: int = 1_800_000_000_000_000_000) -> None:
        self._now = start
        self._wall0 = wall_ns - int(start * 1e9)
        self._lock = threading.Lock()

    def now(self) -> float:
        return self._now

    def wall_ns(self) -> int:
        return self._wall0 + int(self._now * 1e9)

    def advance(self, seconds: float) -> None:
        with self._lock:
            self._now += seconds

    def sleep(self, seconds: float) -> None:
        self.advance(max(0.0, seconds))
