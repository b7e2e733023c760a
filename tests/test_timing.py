"""The wait before a timed send (bridge/service/timing.py): on time, and with the GIL kept
from the hold through the send, sleeping in SCHED_FIFO rather than taking a core."""

from __future__ import annotations

import resource
import sys
import threading
import time

import pytest

from nxtfleet.bridge.service.clock import now_ns
from nxtfleet.bridge.service.timing import SPIN_NS, Lateness, on_time, spin_ns

HOLD_NS = 80_000_000


class Runner(threading.Thread):
    """Another thread of the bridge (a callback, a poller): bursts of Python between waits,
    noting when it ran."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.times: list[int] = []
        self.stop = False

    def run(self) -> None:
        while not self.stop:
            end = time.perf_counter_ns() + 200_000
            while (now := time.perf_counter_ns()) < end:
                self.times.append(now)
            time.sleep(0.0005)


@pytest.mark.parametrize("realtime", [False, True])
def test_no_other_thread_runs_python_while_the_send_is_held(realtime: bool) -> None:
    """The whole wait is within the hold, and the switch interval was raised beyond it
    well before, as LinkOwner raises it at the hand-over (HOLD_INTERVAL_S, twice the
    longest hold): from the call to the send, the other thread never runs."""
    runner = Runner()
    runner.start()
    interval = sys.getswitchinterval()
    try:
        time.sleep(0.02)
        sys.setswitchinterval(2 * HOLD_NS / 1e9)
        time.sleep(0.02)  # a drop asked for with the old interval is served meanwhile
        cpu0 = resource.getrusage(resource.RUSAGE_THREAD).ru_utime
        called = time.perf_counter_ns()
        t = now_ns() + 3 * HOLD_NS // 4
        with on_time(t, HOLD_NS, realtime):
            late, sent = now_ns() - t, time.perf_counter_ns()
        cpu = resource.getrusage(resource.RUSAGE_THREAD).ru_utime - cpu0
        time.sleep(0.02)
    finally:
        sys.setswitchinterval(interval)
        runner.stop = True
        runner.join()
    ran = [r for r in runner.times if called < r < sent]
    assert late >= 0 and not ran, (late, len(ran))
    assert any(r > sent for r in runner.times)  # it does run whenever the GIL is free
    if realtime:  # it slept, but for the last SPIN_NS: it took no core meanwhile
        assert cpu < HOLD_NS / 4e9, cpu


def test_the_hold_grows_with_the_lateness_seen_and_is_bounded() -> None:
    lateness = Lateness(window_s=60)
    assert spin_ns(lateness.worst_ns()) == SPIN_NS
    lateness.observe(3_000_000)
    lateness.observe(1_000_000)
    assert lateness.worst_ns() == 3_000_000
    assert spin_ns(lateness.worst_ns()) == SPIN_NS + 6_000_000
    lateness.observe(10**9)
    assert spin_ns(lateness.worst_ns()) == 25_000_000
