"""Mailbox relays between bridge processes: complete, in order, once; overflow counted."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator

import pytest
import zenoh
from helpers import BridgeProcess, call, client_config, start_bridge, wait_for

from nxtfleet.orchestrator.config import Relay
from nxtfleet.orchestrator.relay import RelayWorker

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)

QUIET = ("--motor-rate", "0", "--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0",
         "--drain-rate", "200")
N = 2000
WINDOW = 4  # messages in flight end to end: no response box (5 deep) can overflow


@pytest.fixture
def bricks() -> Iterator[tuple[zenoh.Session, dict[str, BridgeProcess]]]:
    bridges = {n: start_bridge(n, f"sim:{n}", *QUIET) for n in ("r1", "r2", "r3")}
    config = client_config(bridges["r1"].endpoint)
    config.insert_json5("connect/endpoints",
                        json.dumps([b.endpoint for b in bridges.values()]))
    with zenoh.open(config) as s:
        for name, program in (("r1", "echo.rxe"), ("r2", "echo.rxe"), ("r3", "idle.rxe")):
            wait_for(lambda n=name: any(r.ok is not None for r in s.liveliness().get(
                f"nxt/{n}/@alive/brick", timeout=1.0)))
            assert call(s, name, "start_program", {"file_name": program})[0]
        yield s, bridges
    for b in bridges.values():
        b.stop()


def test_thousands_of_messages_arrive_complete_in_order(bricks) -> None:
    s, _ = bricks
    relay = RelayWorker(s, Relay(from_brick="r1", from_box=10, to_brick="r2", to_box=0))
    relay.start()
    got: list[bytes] = []
    arrived = threading.Condition()

    def on_message(sample: zenoh.Sample) -> None:
        with arrived:
            got.append(sample.payload.to_bytes())
            arrived.notify_all()

    sub = s.declare_subscriber("nxt/r2/mailbox/10", on_message)
    try:
        wait_for(lambda: program_runs(s, "r1") and program_runs(s, "r2"))
        for i in range(N):
            with arrived:
                assert arrived.wait_for(lambda i=i: len(got) > i - WINDOW, timeout=20), len(got)
            ok, out = call(s, "r1", "message_write", {"inbox": 0, "message": f"m{i}",
                                                      "reply": True})
            assert ok, out
        with arrived:
            assert arrived.wait_for(lambda: len(got) >= N, timeout=30), len(got)
    finally:
        sub.undeclare()
        relay.stop()
    assert got == [f"m{i}".encode() for i in range(N)]  # complete, in order, once
    assert relay.stats.received == relay.stats.delivered == N
    assert relay.stats.gaps == relay.stats.overflow == 0


def program_runs(s: zenoh.Session, brick: str) -> bool:
    return call(s, brick, "get_current_program_name", {})[0]


def test_a_target_that_never_reads_counts_overflow_and_loses_nothing(bricks) -> None:
    s, _ = bricks
    relay = RelayWorker(s, Relay(from_brick="r1", from_box=11, to_brick="r3", to_box=1))
    relay.start()
    try:
        wait_for(lambda: program_runs(s, "r1") and program_runs(s, "r3"))
        for i in range(12):
            wait_for(lambda i=i: relay.stats.received >= i - 2)  # r1's box 11 never overflows
            assert call(s, "r1", "message_write", {"inbox": 1, "message": f"x{i}",
                                                   "reply": True})[0]
        wait_for(lambda: relay.stats.received == 12 and relay.stats.overflow >= 1)
        assert relay.stats.delivered == 5  # r3's inbox 1 holds five; idle.rxe never reads
        assert relay.stats.backlog() == 7  # the rest wait in the relay, not lost
        # the five in r3's inbox are the first five, in order
        heads = []
        for _ in range(5):
            ok, out = call(s, "r3", "message_read", {"remote_inbox": 1, "local_inbox": 1,
                                                     "remove": True})
            assert ok, out
            heads.append(json.loads(out)["message"])
        assert heads == [f"x{i}" for i in range(5)]
        wait_for(lambda: relay.stats.delivered == 10)  # room again: the next five go
    finally:
        relay.stop()
