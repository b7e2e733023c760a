"""The link owner: priorities, a failed connect retried, a lost link failing its queue."""

from __future__ import annotations

import sys
import threading
import time

import pytest

from nxtfleet.bridge.link import LinkLost
from nxtfleet.bridge.protocol import StatusError, encode_request
from nxtfleet.bridge.service.owner import (
    MOTOR,
    POLL,
    SYNC,
    Cancelled,
    Hold,
    LinkOwner,
    sample_hold_ns,
)
from nxtfleet.bridge.sim.registry import wire_for

BATTERY = encode_request("get_battery_level")
STOP = encode_request("set_output_state", reply=True, port="A", power=0, mode=0, run_state=0)


def started(owner: LinkOwner) -> LinkOwner:
    owner.start()
    assert owner.up.wait(10), "link never came up"
    return owner


def test_refused_first_connect_is_retried(brick_name: str) -> None:
    attempts: list[int] = []

    def on_up(link) -> None:
        attempts.append(1)
        if len(attempts) == 1:  # e.g. a garbled GET_DEVICE_INFO reply
            raise StatusError(0xBF, "get_device_info")

    owner = LinkOwner(f"sim:{brick_name}", on_up, lambda e: None)
    owner.start()
    try:
        # the link is up (``up`` is set) before on_up runs, so wait for the second attempt
        deadline = time.monotonic() + 10
        while not (len(attempts) == 2 and owner.up.is_set()):
            assert time.monotonic() < deadline, f"{len(attempts)} attempts, up {owner.up}"
            time.sleep(0.01)
        assert owner.is_alive()
    finally:
        owner.stop()
    assert len(attempts) == 2


def test_motor_jobs_overtake_queued_polls(brick_name: str) -> None:
    wire_for(brick_name).delay(0.01)  # each exchange takes a while: a queue builds up
    owner = started(LinkOwner(f"sim:{brick_name}", lambda link: None, lambda e: None))
    order: list[str] = []
    finished = threading.Event()

    def record(tag: str):
        def done(reply, error, t0, t1) -> None:
            assert error is None and reply is not None
            order.append(tag)
            if len(order) == 7:
                finished.set()
        return done

    try:
        for i in range(6):
            assert owner.submit(POLL, BATTERY, record(f"poll{i}"))
        assert owner.submit(MOTOR, STOP, record("motor"))
        assert finished.wait(10)
        assert order.index("motor") <= 1, order  # at most the poll already on the link
    finally:
        owner.stop()


def test_lost_link_fails_queued_work_then_reconnects(brick_name: str) -> None:
    wire = wire_for(brick_name)
    downs: list[Exception] = []
    owner = started(LinkOwner(f"sim:{brick_name}", lambda link: None, downs.append,
                              timeout=0.3))
    results: list[Exception | None] = []
    all_done = threading.Event()

    def done(reply, error, t0, t1) -> None:
        results.append(error)
        if len(results) == 3:
            all_done.set()

    try:
        wire.drop()
        for _ in range(3):
            owner.submit(POLL, BATTERY, done)
        assert all_done.wait(10)
        assert all(isinstance(e, LinkLost) for e in results), results
        assert downs and not owner.up.is_set()
        assert not owner.submit(POLL, BATTERY, done)  # refused at once while down
        wire.restore()
        assert owner.up.wait(10)
        got = threading.Event()
        assert owner.submit(POLL, BATTERY, lambda r, e, t0, t1: got.set() if r else None)
        assert got.wait(5)
        assert owner.stats()["errors"] == 1
    finally:
        owner.stop()


def test_a_callback_that_raises_ends_neither_the_link_thread_nor_the_queue(
        brick_name: str, caplog) -> None:
    """A done callback that raises (a publisher on a closed session, say) is logged; the
    link thread lives on and serves the next job."""
    owner = started(LinkOwner(f"sim:{brick_name}", lambda link: None, lambda e: None))
    served = threading.Event()

    def broken(reply, error, t0, t1) -> None:
        raise RuntimeError("the session is closed")

    try:
        with caplog.at_level("ERROR", logger="nxtfleet.bridge.service.owner"):
            assert owner.submit(POLL, BATTERY, broken)
            assert owner.submit(POLL, BATTERY, lambda r, e, t0, t1: served.set())
            assert served.wait(10), "the job after the failed callback was not served"
        assert owner.is_alive()
        assert any("a job's callback failed" in r.getMessage() and r.exc_info
                   for r in caplog.records), caplog.text
    finally:
        owner.stop()


def test_a_timed_job_called_off_is_not_sent_and_what_is_queued_goes_now(
        brick_name: str) -> None:
    """The stop button against a sync already handed to the link: the stop queued after it
    goes out at once, the sync's Hold cancelled meanwhile keeps it from ever being sent
    (its done says Cancelled, at its deadline), and a taken Hold cannot be cancelled."""
    owner = started(LinkOwner(f"sim:{brick_name}", lambda link: None, lambda e: None))
    brick = wire_for(brick_name).brick
    timed = encode_request("play_tone", reply=False, frequency=880, duration=100)
    results: dict[str, tuple[object, float]] = {}
    done_both = threading.Event()

    def record(tag: str):
        def done(reply, error, t0, t1) -> None:
            results[tag] = (error, time.monotonic())
            if len(results) == 2:
                done_both.set()
        return done

    try:
        hold = Hold()
        at = time.time_ns() + 2_000_000_000
        assert owner.submit(SYNC, (timed,), record("sync"), at_ns=at, hold=hold)
        time.sleep(0.2)  # the link thread holds the timed job now
        t0 = time.monotonic()
        assert owner.submit(SYNC, (STOP,), record("stop"))
        assert hold.cancel() and not hold.cancel()  # once
        assert done_both.wait(10), results
        assert results["stop"][0] is None and results["stop"][1] - t0 < 1.0  # not held up
        assert isinstance(results["sync"][0], Cancelled)
        assert timed not in [t for _, t in brick.arrivals]  # never reached the brick
        late = Hold()  # a hold the link thread has taken can no longer be cancelled
        assert late.take() and not late.cancel()
    finally:
        owner.stop()


def test_the_switch_interval_is_raised_while_a_timed_send_is_due(brick_name: str) -> None:
    """From the hand-over to the send (timing.py HOLD_INTERVAL_S), so that no thread that
    was waiting for the GIL before asks for it at the send; back as it was after, also
    for a send that was cancelled."""
    from nxtfleet.bridge.service.clock import now_ns
    from nxtfleet.bridge.service.timing import HOLD_INTERVAL_S

    before = sys.getswitchinterval()
    owner = started(LinkOwner(f"sim:{brick_name}", lambda link: None, lambda e: None))
    try:
        done = [threading.Event(), threading.Event()]
        hold = Hold()
        for i, h in enumerate((None, hold)):
            assert owner.submit(SYNC, (STOP,), lambda *a, i=i: done[i].set(),
                                at_ns=now_ns() + 300_000_000, hold=h)
        during = sys.getswitchinterval()
        assert hold.cancel()
        assert done[0].wait(5) and done[1].wait(5)
        after = sys.getswitchinterval()
    finally:
        owner.stop()
    assert during == pytest.approx(max(before, HOLD_INTERVAL_S)) and after == before


def test_samples_wait_for_a_client_in_a_tight_loop_even_when_it_jitters() -> None:
    """Twice the median gap between its commands, or its slowest recent gap: a client on a
    loaded host (CI saw 14 queries in 39 find a sample on the link before this)."""
    ms = 1_000_000
    assert sample_hold_ns([], 60 * ms) == 0  # no client yet
    assert sample_hold_ns([50 * ms] * 8, 60 * ms) == 0  # not a tight loop: over GRACE_MAX_S
    assert sample_hold_ns([2 * ms] * 8, ms) == 0  # an exchange shorter than the gap: no sample
    # is in its way
    assert sample_hold_ns([2 * ms] * 8, 60 * ms) == 4 * ms
    assert sample_hold_ns([2 * ms] * 7 + [25 * ms], 60 * ms) == 25 * ms
    # a pause between bursts is not the loop's: it would hold telemetry back for it (a
    # move's polls and the next move's commands: CI saw a 269 ms gap in 50 Hz samples)
    assert sample_hold_ns([2 * ms] * 6 + [25 * ms, 900 * ms], 60 * ms) == 25 * ms
