"""Telemetry fitted to its link: a share of the link's time, divided among the streams.

The link carries one exchange at a time, so a sample on it delays whatever command comes
next. On USB an exchange takes ~2 ms and every stream gets its configured rate; on
Bluetooth it takes ~60 ms (a direction switch each way: sim/wire.py), so 7 ports at 10 Hz
would need 4 s of link per second. A command goes before any sample (priorities), so
what a sample costs it is the wait behind the one in flight: on a SLOW_MS link (Bluetooth)
that is a round trip's worth, and the samples may use SHARE of the link's time; on a
faster one (USB, where the mailbox drain of a running program alone takes 60 % of the
link) a few milliseconds, and they may use all that is left but FAST_HEADROOM. Either
way less what the drain and the keep-alives, which are never slowed, take, and at least
MIN_SHARE. Each stream's cost is measured (the link
time of its jobs per sample: ``LinkOwner.busy``); when the streams ask for more than the
budget, it is divided by weight (WEIGHTS: motors first), a stream that needs less than
its part getting what it needs and leaving the rest to the others (``fit``). Every
REFIT_S the costs (over the last WINDOW_S) and the targets are brought up to date; the
achieved rates are what was sampled in the same window.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from ..contract.payloads import StreamRate, TelemetryReport

log = logging.getLogger(__name__)
SHARE = 0.5  # the most of the link's time the samples may take
MIN_SHARE = 0.1  # ... and at least this, whatever the drain takes
SLOW_MS = 10.0  # a link whose median round trip is this long or longer gets SHARE
FAST_HEADROOM = 0.1  # a faster link: the samples may take all but this (and the drain)
WEIGHTS = {"motor": 4.0, "sensor": 2.0, "battery": 1.0, "display": 1.0}
REFIT_S = 1.0
WINDOW_S = 5.0
SHORT = 0.9  # a target below this part of the configured rate is said once, after a
# whole window measured (a start-up, when every process of a fleet starts at once, is not)
HISTORY = int(WINDOW_S / REFIT_S) + 1  # refits kept: the window


def fit(demands: dict[str, float], weights: dict[str, float], budget: float) -> dict[str, float]:
    """What each stream may use (link seconds per second) of ``budget``, given what it asks
    for: weighted water-filling. A stream asking less than its weighted part of what is
    left gets what it asks; the others share the rest by weight."""
    granted: dict[str, float] = {}
    left, open_ = budget, {s for s, d in demands.items() if d > 0}
    while open_:
        total = sum(weights[s] for s in open_)
        parts = {s: left * weights[s] / total for s in open_}
        content = {s for s in open_ if demands[s] <= parts[s]}
        if not content:
            granted.update(parts)
            break
        for s in content:
            granted[s] = demands[s]
            left -= demands[s]
        open_ -= content
    return {s: granted.get(s, 0.0) for s in demands}


@dataclass
class Stream:
    """A periodic sampling job: ``ports`` samples per cycle at ``rate`` cycles per second."""

    name: str
    rate: float
    ports: int = 1
    target: float = 0.0  # cycles per second the budget allows
    cost_s: float | None = None  # link time per sample, measured over the window
    samples: int = 0  # samples finished so far (the link thread counts)
    said: bool = False  # the shortfall was logged
    history: collections.deque[tuple[float, int]] = field(
        default_factory=lambda: collections.deque(maxlen=HISTORY))

    def achieved(self) -> float | None:
        """Cycles per second over the last WINDOW_S; None before the window spans two cycles
        at the configured rate: a slower stream (the battery at 0.2 Hz, one cycle in 5 s)
        counts 0, 1 or 2 cycles in a window by phase alone, and read 0 Hz just after a
        start, a shortfall that was not one. Its target says what it gets."""
        if len(self.history) < 2:
            return None
        (t0, n0), (t1, n1) = self.history[0], self.history[-1]
        if self.rate <= 0 or t1 - t0 < 2 / self.rate:
            return None
        return (n1 - n0) / self.ports / (t1 - t0)


class Budget:
    """The streams of one bridge and what the link allows them; ``refit`` from the ticker,
    ``sampled`` from the link thread, ``report`` from anywhere."""

    def __init__(self, brick: str, streams: list[Stream], busy: Mapping[str, int],
                 rtt_ms: Callable[[], float | None], link_type: Callable[[], str],
                 share: float = SHARE) -> None:
        self.brick, self.busy, self.share = brick, busy, share
        self.rtt_ms, self.link_type = rtt_ms, link_type  # the link's median round trip, type
        self.streams = {s.name: s for s in streams if s.rate > 0 and s.ports > 0}
        for s in self.streams.values():
            s.target = s.rate
        self.used = self.other = 0.0  # link fractions: the samples', the drain's and polls'
        self._lock = threading.Lock()
        self._busy: collections.deque[tuple[float, dict[str, int]]] = collections.deque(
            maxlen=HISTORY)  # (when, the link owner's busy) at each refit

    def sampled(self, name: str) -> None:
        stream = self.streams.get(name)
        if stream is not None:
            stream.samples += 1

    def target(self, name: str) -> float:
        return self.streams[name].target

    def refit(self, unbudgeted: tuple[str, ...]) -> None:
        """Measure each stream's cost over the last WINDOW_S and set the targets."""
        now = time.monotonic()
        with self._lock:
            self._busy.append((now, dict(self.busy)))
            for s in self.streams.values():
                s.history.append((now, s.samples))
            (t0, busy0), (t1, busy1) = self._busy[0], self._busy[-1]
            if t1 > t0:  # else (the first refit): the guess below
                spent = {k: (busy1.get(k, 0) - busy0.get(k, 0)) / 1e9 for k in busy1}
                for s in self.streams.values():
                    n = s.history[-1][1] - s.history[0][1]
                    if n > 0:
                        s.cost_s = spent.get(s.name, 0.0) / n
                self.used = sum(spent.get(s, 0.0) for s in self.streams) / (t1 - t0)
                self.other = sum(spent.get(k, 0.0) for k in unbudgeted) / (t1 - t0)
            rtt_ms = self.rtt_ms() or 1.0
            guess = rtt_ms / 1e3  # a sample not measured yet: one exchange
            costs = {s.name: (s.cost_s or guess) * s.ports for s in self.streams.values()}
            share = self.share if rtt_ms >= SLOW_MS else max(self.share, 1 - FAST_HEADROOM)
            budget = max(share - self.other, MIN_SHARE)
            granted = fit({n: self.streams[n].rate * c for n, c in costs.items()},
                          {n: WEIGHTS.get(n, 1.0) for n in costs}, budget)
            for name, s in self.streams.items():
                s.target = min(s.rate, granted[name] / costs[name]) if costs[name] else s.rate
                self._say(s, s.cost_s or guess)

    def _say(self, s: Stream, cost_s: float) -> None:
        """Warn once that ``s`` runs below its rate (``cost_s``: a sample's, or the guess
        while none is measured)."""
        if s.said or len(s.history) < HISTORY or s.target >= SHORT * s.rate:
            return
        s.said = True
        log.warning("%s: %s telemetry at %.2g Hz of %g Hz configured: a sample takes %.0f ms "
                    "of the %s link, and telemetry may use %d%% of its time (the rest is kept "
                    "for commands)", self.brick, s.name, s.target, s.rate, cost_s * 1e3,
                    self.link_type(), round(self.share * 100))

    def report(self) -> TelemetryReport:
        """``state/link``'s ``rates`` and ``budget`` (contract/payloads.py)."""
        with self._lock:
            rates: dict[str, StreamRate] = {}
            for s in self.streams.values():
                achieved = s.achieved()
                rates[s.name] = {"configured": s.rate, "target": round(s.target, 3),
                                 "achieved": None if achieved is None else round(achieved, 3)}
            return {"rates": rates, "budget": {"share": self.share, "used": round(self.used, 3),
                                               "other": round(self.other, 3)}}
