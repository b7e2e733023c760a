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

from .link import Link, LinkError, LinkLost, open_link
from .protocol import NxtError

log = logging.getLogger(__name__)

SYNC, MOTOR, USER, POLL = 0, 1, 2, 3
BACKOFF = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)  # s between reconnect attempts

# done(reply or None, error or None, t_sent_ns, t_replied_ns)
Done = Callable[[bytes | None, Exception | None, int, int], None]


@dataclass(order=True)
class Job:
    priority: int
    seq: int
    telegram: bytes = field(compare=False)
    done: Done = field(compare=False)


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

    def submit(self, priority: int, telegram: bytes, done: Done) -> bool:
        if not self.up.is_set():
            return False
        self.jobs.put(Job(priority, next(self._seq), telegram, done))
        return True

    def depth(self) -> int:
        return self.jobs.qsize()

    def stop(self) -> None:
        self._halt.set()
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
            self.on_up(self.link)
        except (NxtError, OSError) as e:  # a lost link, or a garbled or refused reply
            if self.link is not None:
                self.link.close()
                self.link = None
            if attempt == 0:
                log.warning("%s: cannot open link: %s (retrying with backoff)", self.url, e)
            return False
        if self.counts["sent"]:
            self.counts["reconnects"] += 1
        self.up.set()
        log.info("%s: link up", self.url)
        return True

    def _run(self, job: Job) -> None:
        assert self.link is not None
        t0 = time.time_ns()
        try:
            reply = self.link.transact(job.telegram)
        except LinkLost as e:
            self._lost(e)
            job.done(None, e, t0, time.time_ns())
            return
        except LinkError as e:
            self.counts["timeouts"] += 1
            job.done(None, e, t0, time.time_ns())
            return
        t1 = time.time_ns()
        self.counts["sent"] += 1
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
