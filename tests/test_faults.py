"""Faults that labs meet: skewed clocks, a frozen bridge, the orchestrator lost mid-move,
a router restart. Each ends in a defined, reported state with no motor left running."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
import zenoh
from helpers import (
    call,
    client_config,
    free_port,
    nxtfleet,
    start_bridge,
    wait_for,
)

from nxtfleet.bridge.sim.brick import read_journal
from nxtfleet.orchestrator.config import Move, MoveTarget
from nxtfleet.orchestrator.fleet import Fleet

pytestmark = pytest.mark.quiet  # timing-sensitive: no ordinary test meanwhile

QUIET = ("--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0")


def fleet_session(*endpoints: str) -> zenoh.Session:
    config = client_config(endpoints[0])
    config.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    return zenoh.open(config)


def move(*bricks: str, degrees: int = 90, max_late_ms: float | None = None) -> Move:
    return Move(move=[MoveTarget(brick=b, port="A", degrees=degrees, power=50) for b in bricks],
                max_late_ms=max_late_ms)


def test_a_bridge_with_a_skewed_clock_is_refused(tmp_path: Path) -> None:
    good = start_bridge("c1", f"sim:c1?journal={tmp_path / 'c1'}", *QUIET)
    ahead = start_bridge("c2", f"sim:c2?journal={tmp_path / 'c2'}", *QUIET,
                         env={"NXTFLEET_CLOCK_OFFSET_MS": "60"})
    behind = start_bridge("c3", f"sim:c3?journal={tmp_path / 'c3'}", *QUIET,
                          env={"NXTFLEET_CLOCK_OFFSET_MS": "-2000"})
    try:
        with fleet_session(good.endpoint, ahead.endpoint, behind.endpoint) as s:
            fleet = Fleet(s, name="test")
            assert fleet.wait_alive(["c1", "c2", "c3"], timeout=20) == set()
            result = fleet.move(move("c1", "c2"))
            assert not result.ok and "c2's clock is" in result.error and "ahead" in result.error
            result = fleet.move(move("c1", "c3"))
            assert not result.ok and "c3's clock is" in result.error and "behind" in result.error
            assert fleet.move(move("c1")).ok  # a good clock alone still moves
            fleet.close()
        for name in ("c2", "c3"):
            assert read_journal(str(tmp_path / name), "set_output_state") == []  # never moved
    finally:
        for b in (good, ahead, behind):
            b.stop()


def test_a_frozen_bridge_is_noticed_within_the_lease_and_refused(tmp_path: Path) -> None:
    one = start_bridge("f1", "sim:f1", *QUIET)
    two = start_bridge("f2", f"sim:f2?journal={tmp_path / 'f2'}", *QUIET)
    try:
        with fleet_session(one.endpoint, two.endpoint) as s:
            fleet = Fleet(s, name="test")
            assert fleet.wait_alive(["f1", "f2"], timeout=20) == set()
            two.proc.send_signal(signal.SIGSTOP)  # frozen, not dead: no TCP reset
            t0 = time.monotonic()
            wait_for(lambda: "f2" not in fleet.alive(), timeout=15)
            print(f"frozen bridge noticed after {time.monotonic() - t0:.1f} s (lease 3 s)")
            result = fleet.move(move("f1", "f2"))
            assert not result.ok and "not alive: f2" in result.error
            two.proc.send_signal(signal.SIGCONT)
            assert fleet.wait_alive(["f2"], timeout=20) == set()
            # back in service: it arms and executes a move (the thawed process is still
            # catching up with seconds of backlog, so its first send may be a few ms late:
            # skew is not what this test is about; CI saw 5.6 ms once)
            result = fleet.move(move("f1", "f2", max_late_ms=50))
            assert result.ok, result.error
            fleet.close()
    finally:
        two.proc.send_signal(signal.SIGCONT)
        one.stop()
        two.stop()


def test_the_orchestrator_lost_mid_move_leaves_no_motor_running(tmp_path: Path) -> None:
    bridge = start_bridge("o1", "sim:o1", *QUIET)
    mover = nxtfleet("move", "o1.A=5000@50", "-e", bridge.endpoint, "--move-timeout", "60",
                     cwd=tmp_path)
    try:
        with fleet_session(bridge.endpoint) as s:
            dead_man = s.declare_subscriber("nxt/o1/event/dead_man",
                                            zenoh.handlers.FifoChannel(8))
            wait_for(lambda: json.loads(call(s, "o1", "get_output_state", {"port": "A"})[1])
                     ["power"] == 50, timeout=30)
            mover.kill()  # the orchestrator's process dies mid-move
            event = json.loads(dead_man.recv().payload.to_bytes())
            assert event["ports"] == ["A"] and event["action"] == "brake"
            state = json.loads(call(s, "o1", "get_output_state", {"port": "A"})[1])
            assert state["power"] == 0 and state["tacho_count"] < 5000
    finally:
        mover.kill()
        mover.communicate()
        bridge.stop()


def test_bridges_come_back_after_a_router_restart() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def router():
        proc = nxtfleet("router", "-l", endpoint)
        assert proc.stdout is not None and "router listening" in proc.stdout.readline()
        return proc

    first = router()
    bridge = nxtfleet("bridge", "--brick", "r9", "--link", "sim:r9", "-m", "client", "-e",
                      endpoint, *QUIET)
    second = None
    try:
        assert bridge.stdout is not None and bridge.stdout.readline().startswith("bridge ")
        with fleet_session(endpoint) as s:
            fleet = Fleet(s, name="test")
            assert fleet.wait_alive(["r9"], timeout=20) == set()
            first.kill()  # the router goes away ...
            first.communicate()
            wait_for(lambda: "r9" not in fleet.alive(), timeout=15)
            second = router()  # ... and comes back on the same port
            assert fleet.wait_alive(["r9"], timeout=30) == set()
            assert fleet["r9"].get_battery_level()["voltage"] > 0
            fleet.close()
        bridge.send_signal(signal.SIGTERM)
        assert bridge.wait(timeout=15) == 0
    finally:
        for proc in (first, second, bridge):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.communicate()


def test_a_lab_host_whose_bridges_all_die_is_refused_then_back(tmp_path: Path) -> None:
    import yaml

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fleet_file = tmp_path / "fleet.yaml"
    fleet_file.write_text(yaml.safe_dump({
        "name": f"hd{free_port()}", "zenoh": {"listen": [endpoint]},
        "bricks": [{"name": "h1", "link": "sim:h1", "host": "lab1"},
                   {"name": "h2", "link": "sim:h2", "host": "lab1"},
                   {"name": "h0", "link": "sim:h0"}]}))
    orchestrator = nxtfleet("up", str(fleet_file), "--no-record", cwd=tmp_path)
    host = nxtfleet("up", str(fleet_file), "--host", "lab1", cwd=tmp_path)
    try:
        with Fleet.connect(fleet_file, name="test", reach=30) as fleet:  # up starts
            assert fleet.wait_alive(timeout=60) == set()
            pids = [fleet[b].info()["pid"] for b in ("h1", "h2")]
            host.kill()  # the whole lab host goes: its supervisor, router and bridges
            host.communicate()
            wait_for(lambda: not {"h1", "h2"} & fleet.alive(), timeout=20)
            result = fleet.move(move("h0", "h1"))
            assert not result.ok and "not alive: h1" in result.error
            assert fleet.move(move("h0")).ok  # the rest of the fleet carries on
            for pid in pids:  # no orphan: the bridges left with their supervisor
                wait_for(lambda pid=pid: not Path(f"/proc/{pid}").exists(), timeout=10)
            host = nxtfleet("up", str(fleet_file), "--host", "lab1", cwd=tmp_path)
            assert fleet.wait_alive(["h1", "h2"], timeout=60) == set()
            assert fleet.move(move("h0", "h1", "h2")).ok
    finally:
        for proc in (host, orchestrator):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
