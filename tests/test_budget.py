"""Telemetry fitted to its link (bridge/service/budget.py): the division of the budget, and
bridges on simulated Bluetooth and in-process links, checked against what a subscriber
receives and what the simulated brick's journal says reached its firmware."""

from __future__ import annotations

import itertools
import json
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from helpers import BridgeProcess, call, client_config, start_bridge, wait_for

from nxtfleet.bridge.protocol.codec import command
from nxtfleet.bridge.service.budget import HISTORY, SHARE, WEIGHTS, Budget, Stream, fit

pytestmark = pytest.mark.quiet  # rates and link time: no ordinary test meanwhile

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


def test_a_stream_slower_than_two_cycles_a_window_reports_no_achieved_rate() -> None:
    """The battery at 0.2 Hz: a 5 s window holds none of its cycles just after the start,
    which is no shortfall (status once warned of one); a 10 Hz stream is measured."""
    battery, motor = Stream("battery", 0.2), Stream("motor", 10.0, ports=3)
    for t in range(HISTORY):  # a refit a second, no battery sample yet, motors at 10 Hz
        battery.history.append((float(t), 0))
        motor.history.append((float(t), 30 * t))
    assert battery.achieved() is None
    assert motor.achieved() == pytest.approx(10.0)


# --- bridges ----------------------------------------------------------------------------
# Four bridges started together for the module and settled together: each test waits only
# for what is left of its bridge's settling time.

LINKS = {
    "btb": ("sim:btb?profile=bluetooth&journal={dir}/btb.journal",),
    "fastb": ("sim:fastb", "--motor-rate", "20"),
    "usbp": ("sim:usbp?profile=usb", "--motors", "B,C", "--sensors", "1,4"),
    "btl": ("sim:btl?profile=bluetooth&journal={dir}/btl.journal",),
}


@dataclass
class Settling:
    bridge: BridgeProcess
    journal: Path
    since: float  # monotonic: when its brick first answered (and echo.rxe ran, on usbp)

    def settled(self, seconds: float = SETTLE_S) -> None:
        time.sleep(max(0.0, self.since + seconds - time.monotonic()))


@pytest.fixture(scope="module")
def bridges(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Settling]]:
    where = tmp_path_factory.mktemp("budget")
    started = {name: start_bridge(name, link.format(dir=where), *args, wait=False)
               for name, (link, *args) in LINKS.items()}
    made: dict[str, Settling] = {}
    try:
        for name, bridge in started.items():
            assert bridge.proc.stdout is not None
            line = bridge.proc.stdout.readline()
            assert line.startswith("bridge "), line
            with zenoh.open(client_config(bridge.endpoint)) as s:
                wait_for(lambda n=name: call(s, n, "get_battery_level", {})[0], timeout=20)
                if name == "usbp":
                    assert call(s, name, "start_program", {"file_name": "echo.rxe"})[0]
            made[name] = Settling(bridge, where / f"{name}.journal", time.monotonic())
        yield made
    finally:
        for bridge in started.values():
            bridge.stop()


def link_states(session: zenoh.Session, brick: str, n: int) -> list[dict]:
    sub = session.declare_subscriber(f"nxt/{brick}/state/link", zenoh.handlers.FifoChannel(16))
    try:
        return [json.loads(sub.handler.recv().payload.to_bytes()) for _ in range(n)]
    finally:
        sub.undeclare()


def test_a_fast_link_keeps_the_configured_rates(bridges: dict[str, Settling]) -> None:
    bridges["fastb"].settled()
    with zenoh.open(client_config(bridges["fastb"].bridge.endpoint)) as s:
        rates = link_states(s, "fastb", 2)[-1]["rates"]
    assert all(r["target"] == r["configured"] for r in rates.values()), rates
    assert rates["motor"]["achieved"] > 10, rates  # of 20 Hz: not held back


def test_a_usb_brick_running_a_program_keeps_the_configured_rates(
        bridges: dict[str, Settling]) -> None:
    """On USB the drain of a running program (20 sweeps a second: the boxes it uses and two
    quiet ones each) takes part of the link: a command, which goes before any sample,
    waits a few ms behind one at worst, so the samples are not cut to leave it room."""
    bridges["usbp"].settled()
    with zenoh.open(client_config(bridges["usbp"].bridge.endpoint)) as s:
        state = link_states(s, "usbp", 2)[-1]
    rates, budget = state["rates"], state["budget"]
    print(f"rates {rates}; budget {budget}")
    assert budget["other"] > 0.05, budget  # the drain's share of the link
    for name in ("motor", "sensor"):
        assert rates[name]["target"] == rates[name]["configured"], rates
        assert rates[name]["achieved"] >= 0.8 * rates[name]["configured"], rates


def test_a_client_in_a_tight_loop_rarely_finds_a_sample_on_the_link(
        bridges: dict[str, Settling]) -> None:
    """Queries sent back to back on a Bluetooth link with telemetry on: the bridge holds
    the samples for the next query, so most queries reach the brick right after the one
    before, with no sample between them (the simulated brick's journal says what reached
    its firmware, in order)."""
    journal = bridges["btl"].journal
    n = 40
    bridges["btl"].settled(2.0)  # telemetry at its targets
    with zenoh.open(client_config(bridges["btl"].bridge.endpoint)) as s:
        mark = time.time_ns()
        for _ in range(n):
            assert call(s, "btl", "keep_alive", {})[0]
    query = command("keep_alive").opcode
    order = [bytes.fromhex(telegram)[1] for t, telegram in (
        line.split() for line in journal.read_text().splitlines()) if int(t) >= mark]
    queries = [i for i, opcode in enumerate(order) if opcode == query][:n]
    interrupted = sum(1 for a, b in itertools.pairwise(queries) if b - a > 1)
    print(f"{interrupted} of {n - 1} queries found samples before them")
    assert len(queries) == n
    assert interrupted <= (n - 1) // 3, order  # before the hold: nearly every one


def test_bluetooth_telemetry_fits_its_budget_and_says_what_it_achieves(
        bridges: dict[str, Settling]) -> None:
    """Every port at 10 Hz cannot fit a Bluetooth link: the targets come down, the samples
    take about the budget's share of the link, and the achieved rates the bridge reports
    are the rates a subscriber receives."""
    bridges["btb"].settled()
    received: Counter[str] = Counter()
    with zenoh.open(client_config(bridges["btb"].bridge.endpoint)) as s:
        sub = s.declare_subscriber("nxt/btb/state/*/*", lambda x: received.update(
            [str(x.key_expr).split("/")[3]]))
        t0 = time.monotonic()
        state = link_states(s, "btb", 6)[-1]
        elapsed = time.monotonic() - t0
        sub.undeclare()
        reply = next(iter(s.get("nxt/btb/info", timeout=5)))
        info = json.loads(reply.ok.payload.to_bytes())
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
