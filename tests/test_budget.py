"""Telemetry fitted to its link (bridge/service/budget.py): the division of the budget, and
bridges on simulated Bluetooth and in-process links, checked against what a subscriber
receives and what the simulated brick's journal says reached its firmware."""

from __future__ import annotations

import itertools
import json
import time
from collections import Counter
from pathlib import Path

import pytest
import zenoh
from helpers import call, client_config, start_bridge, wait_for

from nxtfleet.bridge.protocol.codec import command
from nxtfleet.bridge.service.budget import HISTORY, SHARE, WEIGHTS, Budget, Stream, fit

pytestmark = pytest.mark.alone  # rates and link time: runs while no other test does

SETTLE_S = 6.0  # the first refit comes after a second; the achieved window is 5 s
WEIGHT = {n: WEIGHTS[n] for n in ("motor", "sensor", "battery")}


# --- the division ----------------------------------------------------------------------


def test_streams_that_fit_get_what_they_ask() -> None:
    demands = {"motor": 0.1, "sensor": 0.2, "battery": 0.01}
    assert fit(demands, WEIGHT, 0.5) == demands


def test_an_overloaded_link_is_shared_by_weight() -> None:
    granted = fit({"motor": 2.0, "sensor": 2.0, "battery": 2.0}, WEIGHT, 0.7)
    assert granted["motor"] == pytest.approx(0.4) and granted["sensor"] == pytest.approx(0.2)
    assert granted["battery"] == pytest.approx(0.1)


def test_what_a_small_stream_leaves_goes_to_the_others() -> None:
    granted = fit({"motor": 2.0, "sensor": 2.0, "battery": 0.01}, WEIGHT, 0.5)
    assert granted["battery"] == 0.01  # far below its part: all of it
    assert granted["motor"] + granted["sensor"] == pytest.approx(0.49)
    assert granted["motor"] == pytest.approx(2 * granted["sensor"])


def test_a_stream_asking_nothing_gets_nothing() -> None:
    assert fit({"motor": 0.0, "sensor": 1.0}, WEIGHT, 0.5) == {"motor": 0.0, "sensor": 0.5}


def test_a_stream_short_before_its_cost_is_measured_is_said_with_the_guess(
        caplog: pytest.LogCaptureFixture) -> None:
    """No sample done yet (a slow link): the cost is the round-trip guess, and the warning
    says it (it once multiplied the unmeasured None, killing the telemetry thread)."""
    budget = Budget("b", [Stream("sensor", 10.0)], {}, lambda: 66.0, lambda: "bluetooth")
    for _ in range(HISTORY):
        budget.refit(())
    assert budget.streams["sensor"].cost_s is None and budget.target("sensor") < 10
    assert [r.getMessage() for r in caplog.records] == [
        f"b: sensor telemetry at {budget.target('sensor'):.2g} Hz of 10 Hz configured: a "
        f"sample takes 66 ms of the bluetooth link, and telemetry may use {SHARE:.0%} of "
        "its time (the rest is kept for commands)"]


# --- bridges ----------------------------------------------------------------------------


def link_states(session: zenoh.Session, brick: str, n: int) -> list[dict]:
    sub = session.declare_subscriber(f"nxt/{brick}/state/link", zenoh.handlers.FifoChannel(16))
    try:
        return [json.loads(sub.handler.recv().payload.to_bytes()) for _ in range(n)]
    finally:
        sub.undeclare()


def test_bluetooth_telemetry_fits_its_budget_and_says_what_it_achieves(tmp_path: Path) -> None:
    """Every port at 10 Hz cannot fit a Bluetooth link: the targets come down, the samples
    take about the budget's share of the link, and the achieved rates the bridge reports
    are the rates a subscriber receives."""
    bridge = start_bridge("btb", f"sim:btb?profile=bluetooth&journal={tmp_path / 'j'}")
    received: Counter[str] = Counter()
    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            wait_for(lambda: call(s, "btb", "get_battery_level", {})[0], timeout=20)
            time.sleep(SETTLE_S)
            sub = s.declare_subscriber("nxt/btb/state/*/*", lambda x: received.update(
                [str(x.key_expr).split("/")[3]]))
            t0 = time.monotonic()
            state = link_states(s, "btb", 6)[-1]
            elapsed = time.monotonic() - t0
            sub.undeclare()
            reply = next(iter(s.get("nxt/btb/info", timeout=5)))
            info = json.loads(reply.ok.payload.to_bytes())
    finally:
        bridge.stop()
    rates, budget = state["rates"], state["budget"]
    print(f"targets: {rates}; budget {budget}")
    assert set(rates) == {"motor", "sensor", "battery"}  # display and drain: off / not sampled
    for name in ("motor", "sensor"):
        r = rates[name]
        assert r["configured"] == 10.0 and 0 < r["target"] < r["configured"], r
        got = received[name] / (3 if name == "motor" else 4) / elapsed  # per port
        assert r["achieved"] == pytest.approx(got, rel=0.5), (name, r, got)
    assert rates["motor"]["target"] > rates["sensor"]["target"]  # weighted first
    assert budget["share"] == SHARE and budget["used"] <= SHARE + 0.15, budget
    assert info["telemetry"]["rates"].keys() == rates.keys()  # status reads it from info


def test_a_fast_link_keeps_the_configured_rates() -> None:
    bridge = start_bridge("fastb", "sim:fastb", "--motor-rate", "20")
    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            wait_for(lambda: call(s, "fastb", "get_battery_level", {})[0], timeout=20)
            time.sleep(SETTLE_S)
            rates = link_states(s, "fastb", 2)[-1]["rates"]
    finally:
        bridge.stop()
    assert all(r["target"] == r["configured"] for r in rates.values()), rates
    assert rates["motor"]["achieved"] > 10, rates  # of 20 Hz: not held back


def test_a_usb_brick_running_a_program_keeps_the_configured_rates() -> None:
    """On USB the drain of a running program (20 sweeps a second: the boxes it uses and two
    quiet ones each) takes part of the link: a command, which goes before any sample,
    waits a few ms behind one at worst, so the samples are not cut to leave it room."""
    bridge = start_bridge("usbp", "sim:usbp?profile=usb", "--motors", "B,C",
                          "--sensors", "1,4")
    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            wait_for(lambda: call(s, "usbp", "get_battery_level", {})[0], timeout=20)
            assert call(s, "usbp", "start_program", {"file_name": "echo.rxe"})[0]
            time.sleep(SETTLE_S)
            state = link_states(s, "usbp", 2)[-1]
    finally:
        bridge.stop()
    rates, budget = state["rates"], state["budget"]
    print(f"rates {rates}; budget {budget}")
    assert budget["other"] > 0.05, budget  # the drain's share of the link
    for name in ("motor", "sensor"):
        assert rates[name]["target"] == rates[name]["configured"], rates
        assert rates[name]["achieved"] >= 0.8 * rates[name]["configured"], rates


def test_a_client_in_a_tight_loop_rarely_finds_a_sample_on_the_link(tmp_path: Path) -> None:
    """Queries sent back to back on a Bluetooth link with telemetry on: the bridge holds
    the samples for the next query, so most queries reach the brick right after the one
    before, with no sample between them (the simulated brick's journal says what reached
    its firmware, in order)."""
    journal = tmp_path / "journal"
    bridge = start_bridge("btl", f"sim:btl?profile=bluetooth&journal={journal}")
    n = 40
    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            wait_for(lambda: call(s, "btl", "get_battery_level", {})[0], timeout=20)
            time.sleep(2.0)  # telemetry at its targets
            mark = time.time_ns()
            for _ in range(n):
                assert call(s, "btl", "keep_alive", {})[0]
    finally:
        bridge.stop()
    query = command("keep_alive").opcode
    order = [bytes.fromhex(telegram)[1] for t, telegram in (
        line.split() for line in journal.read_text().splitlines()) if int(t) >= mark]
    queries = [i for i, opcode in enumerate(order) if opcode == query][:n]
    interrupted = sum(1 for a, b in itertools.pairwise(queries) if b - a > 1)
    print(f"{interrupted} of {n - 1} queries found samples before them")
    assert len(queries) == n
    assert interrupted <= (n - 1) // 3, order  # before the hold: nearly every one
