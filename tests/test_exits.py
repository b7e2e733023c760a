"""Every exit is clean (issue 16): a bridge stopped by SIGTERM or SIGINT, alone, with its
fleet or all at once with everything else, brakes its motors (``--on-exit``), says so in
``event/stopped``, closes its session and exits 0, with no abort and nothing on stderr.

The abort this guards against (``FATAL: exception not rethrown``, 1 run in 2 at 32 bricks)
was a Zenoh callback thread still running when the interpreter finalized: the dead-man's
commander subscribers, declared from the daemon query thread, got daemon threads that
nothing joined. The oracle for the brake is each simulated brick's journal (what reached
its firmware, and when); for the exit, the process's own exit code and stderr, and the
supervisor's count of the bridges it stopped.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh
from helpers import call, client_config, free_port, nxtfleet, start_sim, wait_for

from bench.scale import BRIDGES_LINE, UNCLEAN, fleet_file
from nxtfleet.bridge import zconf
from nxtfleet.bridge.protocol import decode_request
from nxtfleet.bridge.protocol.vocab import MOTOR_PORTS, Mode
from nxtfleet.bridge.service import Bridge, Rates
from nxtfleet.orchestrator.fleet import Fleet

pytestmark = [pytest.mark.timeout(180), pytest.mark.long]  # long: handed out first
N = 8  # bricks of the fleet tests


def set_output_states(journal: Path) -> list[dict]:
    """The SETOUTPUTSTATE telegrams that reached a simulated brick, in order (its journal)."""
    rows = []
    for line in journal.read_text().splitlines():
        cmd, wire = decode_request(bytes.fromhex(line.split()[1]))
        if cmd is not None and cmd.name == "set_output_state":
            rows.append(wire)
    return rows


def braked_last(journal: Path) -> bool:
    """Every motor port's last SETOUTPUTSTATE was a brake (power 0, BRAKE, regulated)."""
    last = {w["port"]: w for w in set_output_states(journal)}
    return all(p in last and last[p]["power"] == 0 and Mode.BRAKE in Mode(last[p]["mode"])
               for p in range(len(MOTOR_PORTS)))


def test_a_stopped_bridge_leaves_no_thread_behind() -> None:
    """After Bridge.stop(), with its session still open, every thread the bridge made has
    ended: link, queries, telemetry, sync, dead-man, I2C poll timers, and the thread Zenoh
    runs for each commander's liveliness subscriber."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zconf.make_config("peer", listen=[endpoint])) as session, \
            zenoh.open(client_config(endpoint)) as client:
        commander = "nxtfleet/commander/test/exits"
        token = client.liveliness().declare_token(commander)
        before = set(threading.enumerate())
        bridge = Bridge(session, "t1", "sim:t1", Rates(motor=50, sensor=50, sensors=("4",)))
        try:
            bridge.start()
            assert bridge.owner.up.wait(10)
            wait_for(lambda: call(client, "t1", "get_battery_level", {})[0])
            assert call(client, "t1", "set_input_mode", {  # the ultrasonic: I2C, paused polls
                "port": "S4", "sensor_type": "LOWSPEED_9V", "sensor_mode": "RAWMODE",
                "reply": True})[0]
            ok, reply = call(client, "t1", "set_output_state", {
                "port": "A", "power": 50, "mode": ["MOTORON", "REGULATED"],
                "regulation_mode": "MOTOR_SPEED", "run_state": "RUNNING", "tacho_limit": 0,
                "commander": commander, "reply": True})
            assert ok, reply
            time.sleep(0.5)  # telemetry polls the ultrasonic meanwhile
            made = [t for t in threading.enumerate() if t not in before]
            # the commander's subscriber has a thread of Zenoh's, a daemon like the query
            # thread that declared it: nothing but its undeclare ends it
            assert any("pyo3" in t.name and t.daemon for t in made), made
        finally:
            bridge.stop()
        wait_for(lambda: not [t for t in made if t.is_alive()], timeout=5)
        token.undeclare()


@dataclass
class Running:
    proc: Any  # the `nxtfleet up` process
    fleet: Fleet
    journals: Path
    stopped: dict[str, dict]  # brick -> its event/stopped

    def bridge_pids(self) -> dict[str, int]:
        return {b: self.fleet[b].info()["pid"] for b in self.fleet.names()}

    def finish(self, timeout: float = 60) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, out, err


@contextlib.contextmanager
def running_fleet(tmp_path: Path, n: int = N) -> Iterator[Running]:
    """`nxtfleet up` with n bricks, prepared, after one synchronized move of all (each
    bridge then watches the mover's commander token); ``stopped`` fills as bridges stop."""
    journals = tmp_path / "journals"
    journals.mkdir()
    path = fleet_file(n, tmp_path, free_port(), journals)
    proc = nxtfleet("up", str(path), "--no-record", cwd=tmp_path)
    stopped: dict[str, dict] = {}
    try:
        with Fleet.connect(path, name="exits", reach=30) as fleet:  # up starts meanwhile
            sub = fleet.session.declare_subscriber(
                "nxt/*/event/stopped", lambda s: stopped.setdefault(
                    str(s.key_expr).split("/")[1], json.loads(s.payload.to_bytes())))
            assert fleet.wait_alive(timeout=90) == set()
            wait_for(lambda: any(r.ok is not None for r in fleet.session.liveliness().get(
                f"nxtfleet/fleet/scale{n}", timeout=1.0)), timeout=90)
            for _ in range(3):  # a loaded host can make a brick miss the start's 5 ms
                # tolerance: the move then fails cleanly (nothing moves) and is tried again
                result = fleet.move([f"b{i}.arm=90@60" for i in range(n)])
                if result.ok:
                    break
            assert result.ok, result.error
            yield Running(proc, fleet, journals, stopped)
            sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def assert_clean(code: int, out: str, err: str, n: int = N) -> None:
    assert code == 0, out + err
    assert not [line for line in err.splitlines() if any(u in line for u in UNCLEAN)], err
    m = BRIDGES_LINE.search(out)
    assert m is not None, out
    assert (int(m[1]), int(m[2])) == (n, 0), m[0]


def assert_braked_and_said_so(run: Running, bricks: list[str]) -> None:
    wait_for(lambda: set(bricks) <= set(run.stopped), timeout=10)
    for b in bricks:
        assert run.stopped[b]["on_exit"] == "brake" and run.stopped[b]["result"] == "sent", \
            run.stopped[b]
        assert braked_last(run.journals / b), b


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_up_stops_every_bridge_cleanly(tmp_path: Path, sig: signal.Signals) -> None:
    with running_fleet(tmp_path) as run:
        pids = run.bridge_pids()
        run.proc.send_signal(sig)
        code, out, err = run.finish()
        assert_clean(code, out, err)
        assert_braked_and_said_so(run, sorted(pids))
        for pid in pids.values():
            assert not Path(f"/proc/{pid}").exists()


def test_sigterm_to_one_bridge_then_to_every_process_at_once(tmp_path: Path) -> None:
    with running_fleet(tmp_path) as run:
        first = run.bridge_pids()
        os.kill(first["b2"], signal.SIGTERM)  # alone: it stops cleanly, and is restarted
        wait_for(lambda: "b2" in run.stopped, timeout=10)
        assert_braked_and_said_so(run, ["b2"])
        wait_for(lambda: run.fleet.wait_alive(["b2"], timeout=1) == set()
                 and run.fleet["b2"].info()["pid"] != first["b2"], timeout=30)
        run.stopped.clear()
        pids = run.bridge_pids()
        for pid in [run.proc.pid, *pids.values()]:  # as a host shutting down does
            os.kill(pid, signal.SIGTERM)
        code, out, err = run.finish()
        assert "bridge b2 exited (exit 0); restarting" in err
        assert_clean(code, out, err)
        assert "restarts: b2=1" in out  # and no other: those that ended now were not
        assert_braked_and_said_so(run, sorted(pids))


def test_a_sim_stopped_right_after_its_ready_line_exits_cleanly() -> None:
    """`nxtfleet sim` takes SIGTERM before it says it is ready (CI saw one killed by the
    signal's default action, exit -15, when the TERM came between the line and the handler)."""
    for _ in range(5):
        sim = start_sim("READY", "--tcp", "127.0.0.1:0")
        assert sim.stop() == 0
