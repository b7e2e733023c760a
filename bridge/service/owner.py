"""The one thread that owns a brick's link.

Work arrives as jobs in a priority queue: synchronized starts first, then motor
commands, then users' commands, then the mailbox drain and keep-alives (POLL), then
telemetry samples (SAMPLE). A timed job (a synchronized
start) waits beside the queue for its moment while shorter jobs still run, as long as
each can end before it (the slowest recent exchange is the measure). A client that sends
its commands back to back (the median gap between one's end and the next one's arrival
under GRACE_MAX_S, and shorter than an exchange) would find a sample on the link each
time (on Bluetooth an exchange takes ~60 ms): after each command, samples then wait
twice that gap (or the loop's slowest recent one: sample_hold_ns), for the next one, but
never longer than HOLD_S since the last sample. A lost link is reopened with backoff;
while it is down, ``submit`` refuses work at once so that no query waits for a link that
is not there. The link time of each job is added to its
``account`` (``busy``), so telemetry can see what its streams cost (budget.py).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import queue
import statistics
import sys
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

from ..link import Link, LinkError, LinkLost, open_link
from ..protocol import NxtError
from ..protocol.exchange import Exchange, Pause
from .clock import now_ns
from .timing import (
    HOLD_INTERVAL_S,
    SCHEDULING,
    Lateness,
    enter_realtime,
    on_time,
    set_realtime,
    spin_ns,
)

log = logging.getLogger(__name__)

SYNC, MOTOR, USER, POLL, SAMPLE = 0, 1, 2, 3, 4
BACKOFF = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)  # s between reconnect attempts
WAIT_S = 0.05  # the longest the link thread waits for work before it looks again
GRACE_MAX_S = 0.03  # commands this close after each other are a client's tight loop
HOLD_S = 0.5  # samples are held at most this long since the last one ran
FIRE_MARGIN_NS = 2_000_000  # a timed job is taken up this long before its time (plus the
# slowest recent exchange and the recent lateness): nothing else starts then

T = TypeVar("T")
# done(reply or None, error or None, t_sent_ns, t_replied_ns)
Done = Callable[[bytes | None, Exception | None, int, int], None]


class Hold:
    """A timed job's last chance to be called off: ``cancel`` wins until the link thread
    ``take``s the job to send it (one or the other, never both)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = "waiting"

    def cancel(self) -> bool:
        with self._lock:
            if self._state != "waiting":
                return False
            self._state = "cancelled"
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
    account: str = field(default="", compare=False)  # whose link time it is (``busy``)
    hold: Hold | None = field(default=None, compare=False)  # lets a timed job be called off


class MissedDeadline(Exception):
    """A timed job reached the link, or its moment to send, too late and was not sent."""

    @classmethod
    def of(cls, what: str, late_ns: int, job: Job) -> MissedDeadline:
        return cls(f"{what} {late_ns / 1e6:.1f} ms after its deadline, more than its "
                   f"max_late_ms {job.max_late_ns / 1e6:g}; not sent")


def sample_hold_ns(gaps: Sequence[int], job_ns: int) -> int:
    """How long samples wait after a command (0: not at all). Only for a client in a
    tight loop: the median gap between its commands under GRACE_MAX_S and shorter than an
    exchange (a sample would be in its way). Then twice that gap, or the longest recent
    gap under GRACE_MAX_S where longer: a client on a loaded host sends with jitter, and a
    sample fitted to its usual gap found the link busy under its slow ones (a longer gap,
    a pause between bursts, is not the loop's and would hold telemetry back for it)."""
    grace = GRACE_MAX_S * 1e9
    if not gaps or (gap := statistics.median(gaps)) >= min(grace, job_ns):
        return 0
    return int(max(2 * gap, max(g for g in gaps if g < grace)))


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
        self.busy: defaultdict[str, int] = defaultdict(int)  # link time (ns) per account
        self.lateness = Lateness()  # this process's late wake-ups (timing.py)
        self.scheduling = "not started"  # what timed sends run at (timing.py)
        self.realtime = False  # timed sends run in SCHED_FIFO (permitted here)
        self._tid = 0  # the link thread's native id
        self._rt_lock = threading.Lock()
        self._timed_due = 0  # timed jobs handed to this thread and not done: while there is
        # one it runs in SCHED_FIFO (the rest of its work, samples and the simulated
        # firmware, would otherwise take real-time CPU from every other bridge's) and the
        # process's switch interval is HOLD_INTERVAL_S (timing.py)
        self._interval = sys.getswitchinterval()
        self._timed: list[tuple[int, int, Job]] = []  # (at_ns, seq, job): waiting to fire
        self._deferred: list[Job] = []  # taken from the queue, put back when their turn is
        self._samples_after = 0  # ns (monotonic): no sample starts before, after a command
        self._last_sample = 0  # ns (monotonic): when the last sample started
        self._command_end = 0  # ns (monotonic): when the last command ended
        self._gaps: deque[int] = deque(maxlen=8)  # ns from a command's end to the next one
        self._lock = threading.Lock()
        self._timers: dict[threading.Timer, Callable[[], None]] = {}  # pending
        self._firing: set[threading.Timer] = set()
        self._stopped = False

    def submit(self, priority: int, telegram: bytes | tuple[bytes, ...], done: Done,
               at_ns: int = 0, max_late_ns: int = 0, account: str = "",
               hold: Hold | None = None) -> bool:
        """Queue a job; False (nothing queued) while the link is down.

        A tuple of no-reply telegrams goes out back to back; with ``at_ns`` the
        link thread waits for that wall-clock time (sleeping, then spinning the
        last ms, in a real-time class where permitted: timing.py) before it sends, running
        shorter jobs meanwhile; one that reaches the link, or would go out, more than
        ``max_late_ns`` after ``at_ns`` fails with MissedDeadline instead; one whose
        ``hold`` was cancelled before it went out fails with Cancelled (a stop).
        """
        if not self.up.is_set() or self._stopped:
            return False
        if priority < POLL and not at_ns and self._command_end:
            self._gaps.append(time.monotonic_ns() - self._command_end)
        if at_ns:
            with self._rt_lock:
                if not self._timed_due:
                    self._interval = sys.getswitchinterval()
                    sys.setswitchinterval(max(self._interval, HOLD_INTERVAL_S))
                    if self.realtime:  # woken for it at once, and fired on time
                        set_realtime(self._tid, True)
                self._timed_due += 1
        self.jobs.put(Job(priority, next(self._seq), telegram, done, at_ns, max_late_ns,
                          account, hold))
        return True

    def run_exchange(self, priority: int, exchange: Exchange[T],
                     done: Callable[[T | None, Exception | None], None],
                     account: str = "") -> bool:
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
                self.later(item.seconds, step)
            elif not self.submit(priority, item, lambda r, e, t0, t1: step(r, e),
                                 account=account):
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
        """Jobs waiting for the link (queued, held back, or timed)."""
        return self.jobs.qsize() + len(self._deferred) + len(self._timed)

    def job_ns(self) -> int:
        """What the next exchange may take: the slowest of the last 50 round trips."""
        return int(max(list(self.rtts)[-50:], default=0) * 1e6)

    def need_ns(self) -> int:
        """How long before its time a timed job must be here to be sent on time: the link
        thread takes it up FIRE_MARGIN_NS plus twice the recent lateness before, and may be
        in the slowest recent exchange when it comes."""
        return FIRE_MARGIN_NS + 2 * self.lateness.worst_ns() + self.job_ns()

    def later(self, seconds: float, action: Callable[[], None]) -> None:
        """Run ``action()`` after ``seconds`` on a timer thread (it only submits work to the
        link). stop() runs the pending ones at once, where the stopped link refuses their
        work, and waits for those running: no timer outlives the owner."""
        timer = threading.Timer(seconds, lambda: self._fire(timer))
        timer.daemon = True
        with self._lock:
            if not self._stopped:
                self._timers[timer] = action
                timer.start()
                return
        action()

    def _fire(self, timer: threading.Timer) -> None:
        with self._lock:
            action = self._timers.pop(timer, None)
            if action is None:  # stop() took it
                return
            self._firing.add(timer)
        try:
            action()
        finally:
            with self._lock:
                self._firing.discard(timer)

    def stop(self, timeout: float = 2.0) -> None:
        """End the link thread and every timer, within ``timeout``; from then on ``submit``
        refuses work and what was queued has failed (LinkLost)."""
        deadline = time.monotonic() + timeout
        self._halt.set()
        if self.is_alive():  # a bridge that refused to start never started its owner
            self.join(timeout)
        self.up.clear()
        with self._lock:
            self._stopped = True
            pending, self._timers = self._timers, {}
            firing = list(self._firing)
        for timer, action in pending.items():
            timer.cancel()
            action()
        for timer in firing:
            timer.join(max(0.0, deadline - time.monotonic()))
        if not self.is_alive():  # else the link thread still owns the queue
            self._fail_queued(LinkLost(f"{self.url}: bridge stopping"))  # queued meanwhile

    def stats(self) -> dict[str, float | int]:
        rtts = list(self.rtts)
        ordered = sorted(rtts)
        return {**self.counts, "queue": self.depth(),
                "rtt_ms_median": round(statistics.median(rtts), 3) if rtts else None,
                "rtt_ms_p99": round(ordered[int(0.99 * (len(ordered) - 1))], 3) if rtts
                else None}

    def run(self) -> None:
        self._tid = threading.get_native_id()
        self.realtime = enter_realtime() and set_realtime(self._tid, False)  # permitted?
        self.scheduling = SCHEDULING.describe()
        attempt = 0
        while not self._halt.is_set():
            if self.link is None:
                if not self._connect(attempt):
                    self._halt.wait(BACKOFF[min(attempt, len(BACKOFF) - 1)])
                    attempt += 1
                    continue
                attempt = 0
            job = self._next()
            if job is not None:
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

    def _next(self) -> Job | None:
        """The job to run now, or None after waiting at most WAIT_S.

        A timed job is taken up early enough that this thread, waking as late as it has
        lately, still finds it in time (FIRE_MARGIN_NS plus twice the worst lateness); the
        last job before it must end by then (the slowest recent exchange). A sample within
        grace of a command is held back and queued again in its turn.
        """
        now, mono = now_ns(), time.monotonic_ns()
        take = None
        if self._timed:
            take = self._timed[0][0] - self.need_ns()
            if now >= take:
                return heapq.heappop(self._timed)[2]
        held = mono < self._samples_after and mono - self._last_sample < HOLD_S * 1e9
        if self._deferred and not held:
            self._requeue()
        wait = WAIT_S * 1e9
        if take is not None:
            wait = min(wait, take - now)
        if held:
            wait = min(wait, self._samples_after - mono)
        try:
            job = self.jobs.get(timeout=max(wait, 0) / 1e9)
        except queue.Empty:
            return None
        if job.at_ns:
            late = now_ns() - job.at_ns
            self.lateness.observe(late)
            if job.max_late_ns and late > job.max_late_ns:
                self._done(job, None, MissedDeadline.of("reached the link", late, job), 0, 0)
            else:
                heapq.heappush(self._timed, (job.at_ns, job.seq, job))
            return None
        if held and job.priority == SAMPLE:
            self._deferred.append(job)
            return None
        return job

    def _requeue(self) -> None:
        for job in self._deferred:
            self.jobs.put(job)
        self._deferred.clear()

    def _run(self, job: Job) -> None:
        assert self.link is not None
        if job.priority == SAMPLE:
            self._last_sample = time.monotonic_ns()
        if job.at_ns:
            with on_time(job.at_ns, spin_ns(self.lateness.worst_ns()), self.realtime):
                late = now_ns() - job.at_ns
                called_off = job.hold is not None and not job.hold.take()
                if not called_off and (not job.max_late_ns or late <= job.max_late_ns):
                    self._transact(job)
            self.lateness.observe(late)
            if called_off:
                self._done(job, None, Cancelled("cancelled before it was sent"), 0, 0)
                return
            if job.max_late_ns and late > job.max_late_ns:
                self._done(job, None, MissedDeadline.of("woke to send", late, job), 0, 0)
            return
        self._transact(job)
        if job.priority < POLL:
            self._command_end = end = time.monotonic_ns()
            if hold := sample_hold_ns(self._gaps, self.job_ns()):
                self._samples_after = end + hold

    def _transact(self, job: Job) -> None:
        assert self.link is not None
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
            self._done(job, None, e, t0, now_ns())
            return
        except LinkError as e:
            self.counts["timeouts"] += 1
            self._done(job, None, e, t0, now_ns())
            return
        t1 = now_ns()
        self.busy[job.account] += t1 - t0
        self.counts["sent"] += len(job.telegram) if isinstance(job.telegram, tuple) else 1
        if reply is not None:
            self.rtts.append((t1 - t0) / 1e6)
        self._done(job, reply, None, t0, t1)

    def _done(self, job: Job, reply: bytes | None, error: Exception | None, t0: int,
              t1: int) -> None:
        """``job.done(…)``. A callback that raises is logged and ends neither the link
        thread nor the work queued behind it. While stopping, one may find the session
        closed already (a loaded host can keep the link thread past the stop's budget):
        expected then, and logged at debug only."""
        if job.at_ns:
            with self._rt_lock:
                self._timed_due -= 1
                if not self._timed_due:
                    sys.setswitchinterval(self._interval)
                    if self.realtime:
                        set_realtime(self._tid, False)
        try:
            job.done(reply, error, t0, t1)
        except Exception:
            stopping = self._halt.is_set()
            log.log(logging.DEBUG if stopping else logging.ERROR,
                    "%s: a job's callback failed%s", self.url,
                    " while stopping" if stopping else "", exc_info=True)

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
        held = self._deferred + [job for _, _, job in self._timed]
        self._deferred.clear()
        self._timed.clear()
        for job in held:
            self._done(job, None, error, 0, 0)
        while True:
            try:
                job = self.jobs.get_nowait()
            except queue.Empty:
                return
            self._done(job, None, error, 0, 0)

