"""The one thread that owns a brick's link.

Work arrives as jobs in a priority queue: synchronized starts first, then motor
commands, then users' commands, then telemetry polls. A lost link is reopened
with backoff; while it is down, ``submit`` refuses work at once so that no
query waits for a link that is not there.
"""

from __future__ import annotations

import itertools
import logging
import queue
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

from ..link import Link, LinkError, LinkLost, open_link
from ..protocol import NxtError
from ..protocol.exchange import Exchange, Pause
from .clock import now_ns

log = logging.getLogger(__name__)

SYNC, MOTOR, USER, POLL = 0, 1, 2, 3
BACKOFF = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)  # s between reconnect attempts
SPIN_NS = 1_500_000  # the last 1.5 ms before a timed send are spun, not slept

T = TypeVar("T")
# done(reply or None, error or None, t_sent_ns, t_replied_ns)
Done = Callable[[bytes | None, Exception | None, int, int], None]


class Hold:
    """A timed job's last chance to be called off: ``cancel`` wins until the link thread
    ``take``s the job to send it (one or the other, never both); cancelling wakes the
    link thread at once, so what is queued behind (a stop) goes out now."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = "waiting"
        self.event = threading.Event()

    def cancel(self) -> bool:
        with self._lock:
            if self._state != "waiting":
                return False
            self._state = "cancelled"
        self.event.set()
        return True

    def take(self) -> bool:
        with self._lock:
            if self._state == "cancelled":
                return False
            self._state = "taken"
            return True


class Cancelled(Exception):
    """A timed job called off (its Hold cancelled) before it was sent."""


@dataclass(order=True)
class Job:
    priority: int
    seq: int
    telegram: bytes | tuple[bytes, ...] = field(compare=False)  # a tuple: sent back to back
    done: Done = field(compare=False)
    at_ns: int = field(default=0, compare=False)  # wall-clock time to send at (0 = now)
    max_late_ns: int = field(default=0, compare=False)  # later than at_ns + this: not sent
    hold: Hold | None = field(default=None, compare=False)  # lets a timed job be called off


def later(seconds: float, action: Callable[..., None], *args: object) -> None:
    """Run ``action(*args)`` on a timer thread (it only submits work to the link)."""
    timer = threading.Timer(seconds, action, args)
    timer.daemon = True
    timer.start()


class MissedDeadline(Exception):
    """A timed job reached the link too late and was not sent."""


class LinkOwner(threading.Thread):
    def __init__(self, url: str, on_up: Callable[[Link], None],
                 on_down: Callable[[Exception], None], timeout: float = 1.0) -> None:
        super().__init__(name=f"link {url}", daemon=True)
        self.url, self.timeout = url, timeout
        self.on_up, self.on_down = on_up, on_down
        self.link: Link | None = None
        self.jobs: queue.PriorityQueue[Job] = queue.PriorityQueue()
        self._seq = itertools.count()
        self._halt = threading.Event()
        self.up = threading.Event()
        self.rtts: deque[float] = deque(maxlen=1000)  # ms
        self.counts = {"sent": 0, "errors": 0, "timeouts": 0, "reconnects": 0}

    def submit(self, priority: int, telegram: bytes | tuple[bytes, ...], done: Done,
               at_ns: int = 0, max_late_ns: int = 0, hold: Hold | None = None) -> bool:
        """Queue a job; False (nothing queued) while the link is down.

        A tuple of no-reply telegrams goes out back to back; with ``at_ns`` the
        link thread waits for that wall-clock time (sleeping, then spinning the
        last SPIN_NS) before it sends, so submit such jobs shortly before; one
        that reaches the link more than ``max_late_ns`` after ``at_ns`` fails with
        MissedDeadline instead.
        """
        if not self.up.is_set():
            return False
        self.jobs.put(Job(priority, next(self._seq), telegram, done, at_ns, max_late_ns, hold))
        return True

    def run_exchange(self, priority: int, exchange: Exchange[T],
                     done: Callable[[T | None, Exception | None], None]) -> bool:
        """Run a step-wise exchange (protocol/exchange.py): each telegram is one job at
        ``priority``, so other jobs go between; each Pause a timer. ``done(result, None)``
        or ``done(None, error)`` once it ends, on the link or a timer thread. False
        (nothing runs, ``done`` is not called) while the link is down."""
        def step(reply: bytes | None = None, error: Exception | None = None) -> None:
            try:
                item = exchange.send(reply) if error is None else exchange.throw(error)
            except StopIteration as stop:
                done(stop.value, None)
                return
            except Exception as e:  # the exchange ended by raising: reported
                done(None, e)
                return
            if isinstance(item, Pause):
                later(item.seconds, step)
            elif not self.submit(priority, item, lambda r, e, t0, t1: step(r, e)):
                step(None, LinkLost(f"{self.url}: the link went down"))

        if not self.up.is_set():
            exchange.close()
            return False
        step()
        return True

    def link_type(self) -> str | None:
        """What the open link carries ("usb", "bluetooth"); None while it is down."""
        link = self.link
        return link.type if link is not None else None

    def one_way_ns(self) -> int:
        """The link's one-way latency: half the median round trip measured so far."""
        rtts = list(self.rtts)
        return int(statistics.median(rtts) * 1e6 / 2) if rtts else 0

    def depth(self) -> int:
        return self.jobs.qsize()

    def stop(self) -> None:
        self._halt.set()
        if self.is_alive():  # a bridge that refused to start never started its owner
            self.join(timeout=2)

    def stats(self) -> dict[str, float | int]:
        rtts = list(self.rtts)
        ordered = sorted(rtts)
        return {**self.counts, "queue": self.depth(),
                "rtt_ms_median": round(statistics.median(rtts), 3) if rtts else None,
                "rtt_ms_p99": round(ordered[int(0.99 * (len(ordered) - 1))], 3) if rtts
                else None}

    def run(self) -> None:
        attempt = 0
        while not self._halt.is_set():
            if self.link is None:
                if not self._connect(attempt):
                    self._halt.wait(BACKOFF[min(attempt, len(BACKOFF) - 1)])
                    attempt += 1
                    continue
                attempt = 0
            try:
                job = self.jobs.get(timeout=0.05)
            except queue.Empty:
                continue
            self._run(job)
        self._fail_queued(LinkLost(f"{self.url}: bridge stopping"))
        if self.link is not None:
            self.link.close()

    def _connect(self, attempt: int) -> bool:
        try:
            self.link = open_link(self.url, timeout=self.timeout)
            # up before on_up: whoever sees on_up's signs of life (the brick token) may
            # submit at once; the work waits on this thread until on_up is done
            self.up.set()
            self.on_up(self.link)
        except (NxtError, OSError) as e:  # a lost link, or a garbled or refused reply
            self.up.clear()
            self._fail_queued(LinkLost(f"{self.url}: link not ready: {e}"))
            if self.link is not None:
                self.link.close()
                self.link = None
            if attempt == 0:
                log.warning("%s: cannot open link: %s (retrying with backoff)", self.url, e)
            return False
        if self.counts["sent"]:
            self.counts["reconnects"] += 1
        log.info("%s: link up", self.url)
        return True

    def _run(self, job: Job) -> None:
        assert self.link is not None
        if job.at_ns:
            late = now_ns() - job.at_ns
            if job.max_late_ns and late > job.max_late_ns:
                job.done(None, MissedDeadline(f"reached the link {late / 1e6:.3f} ms after its "
                                              "deadline; not sent"), 0, 0)
                return
            wait_until(job.at_ns, job.hold.event if job.hold else None)
        if job.hold is not None and not job.hold.take():
            job.done(None, Cancelled("cancelled before it was sent"), 0, 0)
            return
        t0 = now_ns()
        try:
            if isinstance(job.telegram, tuple):
                for telegram in job.telegram:
                    self.link.transact(telegram)
                reply = None
            else:
                reply = self.link.transact(job.telegram)
        except LinkLost as e:
            self._lost(e)
            job.done(None, e, t0, now_ns())
            return
        except LinkError as e:
            self.counts["timeouts"] += 1
            job.done(None, e, t0, now_ns())
            return
        t1 = now_ns()
        self.counts["sent"] += len(job.telegram) if isinstance(job.telegram, tuple) else 1
        if reply is not None:
            self.rtts.append((t1 - t0) / 1e6)
        job.done(reply, None, t0, t1)

    def _lost(self, error: Exception) -> None:
        log.warning("%s: link lost: %s", self.url, error)
        self.up.clear()
        self.counts["errors"] += 1
        if self.link is not None:
            self.link.close()
        self.link = None
        self._fail_queued(error)
        self.on_down(error)

    def _fail_queued(self, error: Exception) -> None:
        while True:
            try:
                job = self.jobs.get_nowait()
            except queue.Empty:
                return
            job.done(None, error, 0, 0)


def wait_until(t_ns: int, called_off: threading.Event | None = None) -> None:
    """Sleep until SPIN_NS before the wall-clock time ``t_ns``, then spin to it; back at
    once when ``called_off`` is set."""
    while (left := t_ns - now_ns()) > SPIN_NS:
        if called_off is None:
            time.sleep((left - SPIN_NS) / 1e9)
        elif called_off.wait((left - SPIN_NS) / 1e9):
            return
    while now_ns() < t_ns and not (called_off is not None and called_off.is_set()):
        pass
