"""Synchronized moves across bridge processes, through the Fleet client API."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from helpers import BridgeProcess, client_config, start_bridge, wait_for

from nxtfleet.bridge.sim.brick import read_journal
from nxtfleet.orchestrator import moves
from nxtfleet.orchestrator.config import Move, MoveTarget
from nxtfleet.orchestrator.fleet import Fleet

pytestmark = pytest.mark.quiet  # timing-sensitive: no ordinary test meanwhile

QUIET = ("--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0")
BRICKS = (("m1", "none"), ("m2", "usb"), ("m3", "bluetooth"))


@pytest.fixture(scope="module")
def journals(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("journals")


@pytest.fixture(scope="module")
def fleet(journals: Path) -> Iterator[tuple[Fleet, dict[str, BridgeProcess]]]:
    """Three bridges for the whole module (the last test kills one)."""
    tmp_path = journals
    bridges = {name: start_bridge(name, f"sim:{name}?profile={profile}"
                                  f"&journal={tmp_path / name}", *QUIET)
               for name, profile in BRICKS}
    config = client_config(bridges["m1"].endpoint)
    config.insert_json5("connect/endpoints",
                        str([b.endpoint for b in bridges.values()]).replace("'", '"'))
    with zenoh.open(config) as session:
        f = Fleet(session, name="test")
        assert f.wait_alive([n for n, _ in BRICKS], timeout=20) == set()
        yield f, bridges
        f.close()
    for b in bridges.values():
        b.stop()


def move(*targets: tuple[str, str, int, int], **options) -> Move:
    return Move(move=[MoveTarget(brick=b, port=p, degrees=d, power=w) for b, p, d, w in targets],
                **options)


def test_a_move_on_three_bricks_completes_with_measured_skew(fleet, journals: Path) -> None:
    f, _ = fleet
    tmp_path = journals
    result = f.move(move(("m1", "A", 360, 75), ("m2", "B", -180, 50), ("m3", "A", 90, 40)))
    assert result.ok, result.error
    assert set(result.starts) == {"m1", "m2", "m3"}
    assert result.skew_ms is not None and result.skew_ms >= 0
    assert result.tachos["m1.A"] >= 360 and result.tachos["m2.B"] <= -180
    assert result.tachos["m3.A"] >= 90
    arrivals = {n: read_journal(str(tmp_path / n), "set_output_state") for n, _ in BRICKS}
    arrivals = {n: [t for t in times if t >= result.starts[n]["fire_ns"]]
                for n, times in arrivals.items()}  # this move's, not earlier ones
    firsts = []
    for name, times in arrivals.items():
        start = result.starts[name]
        assert times and times[0] >= start["t_sent_ns"] >= start["fire_ns"]
        firsts.append(times[0])
    print(f"skew reported {result.skew_ms:.3f} ms, "
          f"at the firmware {(max(firsts) - min(firsts)) / 1e6:.3f} ms")
    for name, port in (("m1", "A"), ("m2", "B"), ("m3", "A")):  # braked at the end
        assert f[name].get_output_state(port=port)["power"] == 0


def test_two_motor_sync_on_one_brick(fleet) -> None:
    f, _ = fleet
    result = f.move(move(("m1", "B", 180, 60), ("m1", "C", 180, 60), sync=True))
    assert result.ok, result.error
    assert f["m1"].get_output_state(port="B")["tacho_count"] >= 180


def test_a_move_with_a_dead_brick_aborts_before_anything_moves(fleet, journals: Path) -> None:
    f, _ = fleet
    before = len(read_journal(str(journals / "m1"), "set_output_state"))
    result = f.move(move(("m1", "A", 360, 75), ("ghost", "A", 90, 40)))
    assert not result.ok and "ghost" in result.error and "nothing moved" in result.error
    assert len(read_journal(str(journals / "m1"), "set_output_state")) == before


@pytest.mark.parametrize("finish", ["ramp", "coast"])
def test_a_move_counts_from_where_the_motor_is(fleet, finish: str) -> None:
    """The firmware's limits count from the previous target, which a coasting motor has
    passed; the move re-bases it first, so a short move after an overshoot still turns
    its degrees (and RAMPDOWN, which from rest would never move, ends on the target)."""
    f, _ = fleet
    first = f.move(move(("m1", "C", 360, 80), finish="coast"))
    assert first.ok, first.error
    time.sleep(0.3)  # coasting on past the old target
    before = f["m1"].get_output_state(port="C")["tacho_count"]
    result = f.move(move(("m1", "C", 30, 40), finish=finish))
    assert result.ok, result.error
    assert 30 <= result.tachos["m1.C"] <= 45
    if finish == "ramp":  # stopped dead on the target: it stays there
        time.sleep(0.3)
        assert f["m1"].get_output_state(port="C")["tacho_count"] - before <= 45


def test_a_synchronized_ramp(fleet) -> None:
    f, _ = fleet
    result = f.move(move(("m3", "B", 180, 60), ("m3", "C", 180, 60), sync=True,
                         finish="ramp"))
    assert result.ok, result.error
    b, c = result.tachos["m3.B"], result.tachos["m3.C"]
    assert 180 <= b <= 195 and 180 <= c <= 195


@pytest.mark.parametrize("max_late_ms", [None, 1000.0])
def test_a_late_brick_is_named_and_max_late_decides(fleet, monkeypatch, max_late_ms) -> None:
    """m2's bridge is frozen (SIGSTOP) from the moment every bridge has armed until after the
    start: it reaches its deadline late. With the default max_late_ms it sends nothing and
    the move aborts naming it and how late; allowed 1 s, it starts late and the result says
    that m2 was the latest and by how much."""
    f, bridges = fleet
    real = moves.collect_starts

    def frozen(events, move_id, bricks, t_start, result):
        bridges["m2"].proc.send_signal(signal.SIGSTOP)
        try:
            time.sleep(max(0.0, (t_start - time.time_ns()) / 1e9 + 0.06))
        finally:
            bridges["m2"].proc.send_signal(signal.SIGCONT)
        return real(events, move_id, bricks, t_start, result)

    monkeypatch.setattr(moves, "collect_starts", frozen)
    result = f.move(move(("m1", "A", 90, 40), ("m2", "A", 90, 40), finish="coast",
                         max_late_ms=max_late_ms))
    if max_late_ms is None:
        assert not result.ok
        assert result.error.startswith("m2: ") and "after its deadline" in result.error
        assert "max_late_ms 5" in result.error, result.error
        late = float(result.error.split(" ms after")[0].split()[-1])
        assert late >= 40, result.error  # frozen until 60 ms after the start
    else:
        assert result.ok, result.error
        assert result.latest == "m2" and result.late_ms >= 40, result.late()
        assert result.late()["m1"] < result.late_ms


@pytest.mark.parametrize("retries", [0, 10])
def test_a_deadline_too_near_for_the_fan_out_is_tried_again(fleet, monkeypatch, retries) -> None:
    """1 ms to the deadline: every bridge finds it past when the sync reaches it, nothing
    moves; the move is armed again with twice as long each time (ARM_RETRIES), until one
    holds. Without retries it fails, saying why."""
    f, _ = fleet
    monkeypatch.setattr(moves, "ARM_RETRIES", retries)
    result = moves.run_move(f, move(("m1", "A", 90, 40), ("m2", "A", 90, 40), finish="coast"),
                            margin=0.001)
    if retries:
        assert result.ok and result.retries >= 1, (result.error, result.retries)
    else:
        assert not result.ok and result.retries == 0
        assert "in the past" in result.error and result.error.endswith("nothing moved")


def test_a_bridge_killed_mid_move_stops_the_others(fleet, monkeypatch) -> None:
    # the rescue that keeps braking the killed m2 (test_deadman follows one through) gives
    # up after 3 s, not 30: the module's Fleet waits for it when it closes
    monkeypatch.setattr(moves, "RESCUE_S", 3.0)
    f, bridges = fleet
    outcome = {}
    runner = threading.Thread(target=lambda: outcome.setdefault("r", f.move(
        move(("m1", "A", 3000, 50), ("m2", "A", 3000, 50)))))
    runner.start()
    wait_for(lambda: f["m1"].get_output_state(port="A")["power"] == 50, timeout=10)
    bridges["m2"].proc.kill()
    runner.join(30)
    result = outcome["r"]
    assert not result.ok and "m2" in result.error
    assert {b for r in f.rescues for b in r.bricks} == {"m2"}  # still trying to brake it
    state = f["m1"].get_output_state(port="A")
    assert state["power"] == 0 and state["tacho_count"] < 3000  # braked short of the target
