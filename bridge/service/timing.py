"""On time on a busy host: how late this process wakes, a real-time class for the thread
that fires, the wait before a timed send.

A loaded host wakes a sleeping thread late, by tens of milliseconds with every core busy
(measured: 3 bridges beside 3 CPU-bound processes on 2 cores). ``Lateness`` keeps the worst
recent wake-up lateness so that work with a deadline is queued earlier (sync.py) and the
GIL is held longer before the send (``spin_ns``); ``enter_realtime()`` puts the threads
that must wake on time in SCHED_FIFO, where the host permits it (CAP_SYS_NICE or an
RLIMIT_RTPRIO of at least RT_PRIORITY), and says once why not where it does not.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import logging
import os
import threading
import time
from collections.abc import Iterator

from .clock import now_ns

log = logging.getLogger(__name__)
SPIN_NS = 1_500_000  # the last 1.5 ms before a timed send are spun, not slept
MAX_SPIN_NS = 25_000_000  # ... or more on a host that wakes late, up to this (spin_ns)
WINDOW_S = 30.0  # lateness older than this is forgotten
MAX_LATE_NS = 100_000_000  # lateness counts up to this: a longer stall (a frozen process)
# is not load that an earlier start could cover
RT_PRIORITY = 10  # SCHED_FIFO priority of a firing thread (1..99; low: above every normal one)
# Python's switch interval while a timed send is due (owner.py): longer than any hold, and
# set well before the hold, so that a thread that began waiting for the GIL before it
# (it asks for a forced switch after the interval it read then) is served before the hold
HOLD_INTERVAL_S = 2 * MAX_SPIN_NS / 1e9


class Lateness:
    """The worst lateness of timed wake-ups seen in the last WINDOW_S (thread-safe)."""

    def __init__(self, window_s: float = WINDOW_S) -> None:
        self.window_s = window_s
        self._seen: collections.deque[tuple[float, int]] = collections.deque()
        self._lock = threading.Lock()

    def observe(self, late_ns: int) -> None:
        """A wake-up meant for some time came ``late_ns`` after it (negative: early)."""
        if late_ns <= 0:
            return
        late_ns = min(late_ns, MAX_LATE_NS)
        now = time.monotonic()
        with self._lock:
            while self._seen and self._seen[-1][1] <= late_ns:  # keep a falling staircase
                self._seen.pop()
            self._seen.append((now, late_ns))
            self._expire(now)

    def worst_ns(self) -> int:
        with self._lock:
            self._expire(time.monotonic())
            return self._seen[0][1] if self._seen else 0

    def _expire(self, now: float) -> None:
        while self._seen and self._seen[0][0] < now - self.window_s:
            self._seen.popleft()


def spin_ns(worst_late_ns: int) -> int:
    """How long before a timed send to take the GIL and keep it: SPIN_NS, and on a host
    seen waking late twice that lateness more, at most MAX_SPIN_NS. In SCHED_FIFO too: a
    thread woken on time still waits for the GIL, which another thread of the bridge may
    hold while the loaded host has it preempted (on_time)."""
    return min(MAX_SPIN_NS, SPIN_NS + 2 * worst_late_ns)


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _gil_sleep() -> ctypes._CFuncPtr | None:
    """libc's nanosleep called through PyDLL, which keeps the GIL (None where absent)."""
    try:
        f = ctypes.PyDLL(None).nanosleep
    except (OSError, AttributeError):
        return None
    f.argtypes = [ctypes.POINTER(_Timespec), ctypes.c_void_p]
    return f


_NANOSLEEP = _gil_sleep()


def sleep_holding_gil(ns: int) -> None:
    """Sleep ``ns`` without letting another thread of this process run Python meanwhile."""
    if _NANOSLEEP is None:
        end = time.perf_counter_ns() + ns
        while time.perf_counter_ns() < end:
            pass
        return
    _NANOSLEEP(ctypes.byref(_Timespec(ns // 1_000_000_000, ns % 1_000_000_000)), None)


@contextlib.contextmanager
def on_time(t_ns: int, hold: int = SPIN_NS, realtime: bool = False) -> Iterator[None]:
    """Sleep until ``hold`` ns before the wall-clock time ``t_ns``, then keep the GIL to it
    and through the block (the send). The caller has the switch interval at
    HOLD_INTERVAL_S from well before (LinkOwner, from the hand-over), so no other thread
    of this process takes the GIL (and is then preempted holding it) before the send is
    out. A thread at normal priority spins all of ``hold`` (asleep it would be woken late
    again); one in SCHED_FIFO is woken on time, so it sleeps with the GIL held and spins
    only the last SPIN_NS: spinning, each bridge's firing thread would take a core for up
    to MAX_SPIN_NS before every synchronized move, and with more bridges than cores the
    last ones, and every normal thread, waited behind them."""
    while (left := t_ns - now_ns()) > hold:
        time.sleep((left - hold) / 1e9)
    if realtime and (left := t_ns - now_ns()) > SPIN_NS:
        sleep_holding_gil(left - SPIN_NS)
    while now_ns() < t_ns:
        pass
    yield


class _Scheduling:
    """Whether SCHED_FIFO is permitted here (tried once), and why not."""

    def __init__(self) -> None:
        self.checked = False
        self.refused: str | None = None  # why the host refused it; None: permitted

    def describe(self) -> str:
        if not self.checked:
            return "not tried yet"
        if self.refused is None:
            return (f"SCHED_FIFO {RT_PRIORITY} (sync thread; link thread while a timed send "
                    "is due)")
        return f"normal ({self.refused})"


SCHEDULING = _Scheduling()


def set_realtime(tid: int, on: bool) -> bool:
    """Thread ``tid`` (a native id) into SCHED_FIFO RT_PRIORITY, or back to the normal class;
    False where the host refuses."""
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO if on else os.SCHED_OTHER,
                              os.sched_param(RT_PRIORITY if on else 0))
    except OSError:
        return False
    return True


def enter_realtime() -> bool:
    """Put the calling thread in SCHED_FIFO for good, where the host permits it (True);
    otherwise it stays as it was (False) and the first refusal is logged once. For the
    threads that must wake on time and then do little: the link thread (it mostly waits
    for the brick, and fires) and the sync scheduler (it sleeps, and hands a sync to it);
    the kernel's RT throttling (sched_rt_runtime_us) still bounds them."""
    if SCHEDULING.refused is not None:
        return False
    if not hasattr(os, "sched_setscheduler"):
        refused = "no sched_setscheduler on this OS"
    else:
        try:
            os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO,
                                  os.sched_param(RT_PRIORITY))
            SCHEDULING.checked = True
            return True
        except OSError as e:
            refused = (f"SCHED_FIFO not permitted: {e.strerror}; grant CAP_SYS_NICE or an "
                       f"RLIMIT_RTPRIO of at least {RT_PRIORITY}")
    SCHEDULING.checked, SCHEDULING.refused = True, refused
    log.warning("timed sends at normal priority: %s", refused)
    return False
