"""The dead-man rule across every way contact is lost (DESIGN.md, safety rule): a bridge that
cannot see a commander's token brakes the motors that commander set running within the
lease + 0.5 s, and an orchestrator whose move aborted keeps braking until the brick answers.

Real processes on loopback only: ``nxtfleet router``, bridges as its clients, and a
commander that is a plain Zenoh program (no nxtfleet code) holding a token and starting
motor A at power 50 without a limit. The oracle is the simulated brick's journal: when
each SETOUTPUTSTATE reached the firmware. Faults are real: kill -9 and SIGSTOP.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from helpers import call, client_config, free_port, nxtfleet, start_bridge, start_sim, wait_for
from zenoh.ext import HistoryConfig, declare_advanced_subscriber

from nxtfleet.bridge.protocol import decode_request
from nxtfleet.bridge.zconf import LEASE_MS

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)

# Not alone: each bound waited for is the lease plus seconds, and the module mostly
# waits (47 s, 4 s of CPU), so it runs beside the other tests.
LEASE_S = LEASE_MS / 1000
QUIET = ("--motor-rate", "0", "--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0",
         "--drain-rate", "0")

COMMANDER = r"""
import json, os, sys, time, zenoh
endpoint, brick, lease = sys.argv[1:4]
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("transport/link/tx/lease", lease)
with zenoh.open(conf) as s:
    key = f"nxtfleet/commander/test-{os.getpid()}"
    token = s.liveliness().declare_token(key)
    run = {"port": "A", "power": 50, "mode": ["MOTORON", "REGULATED"],
           "regulation_mode": "MOTOR_SPEED", "run_state": "RUNNING", "tacho_limit": 0,
           "commander": key, "reply": True}
    for _ in range(100):  # until the route to the bridge and the token are known
        replies = list(s.get(f"nxt/{brick}/@cmd/set_output_state",
                             payload=json.dumps(run), timeout=5))
        if any(r.ok is not None for r in replies):
            print("running", key, flush=True)
            break
        time.sleep(0.1)
    else:
        print("failed", [r.err.payload.to_string() for r in replies if r.err], flush=True)
        sys.exit(1)
    time.sleep(3600)
"""


def router(endpoint: str) -> subprocess.Popen[str]:
    proc = nxtfleet("router", "-l", endpoint)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "router listening" in line, line + (proc.stderr.read() if proc.stderr else "")
    return proc


def client_bridge(brick: str, endpoint: str, journal: Path, *args: str) -> subprocess.Popen[str]:
    """A bridge in client mode behind the router at ``endpoint``; its sim writes ``journal``."""
    proc = nxtfleet("bridge", "--brick", brick, "--link", f"sim:{brick}?journal={journal}",
                    "-m", "client", "-e", endpoint, *QUIET, *args)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.startswith("bridge "), line + (proc.stderr.read() if proc.stderr else "")
    return proc


def commander(endpoint: str, brick: str) -> subprocess.Popen[str]:
    """A separate process holding a commander token; it starts motor A at 50, no limit."""
    proc = subprocess.Popen([sys.executable, "-c", COMMANDER, endpoint, brick, str(LEASE_MS)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.startswith("running"), line + (proc.stderr.read() if proc.stderr else "")
    return proc


def outputs(journal: Path) -> list[tuple[int, dict]]:
    """(arrival ns, wire fields) of every SETOUTPUTSTATE the brick received, in order."""
    rows = []
    if not journal.exists():  # the brick has received nothing yet
        return rows
    for line in journal.read_text().splitlines():
        parts = line.split()
        if len(parts) != 2:
            continue  # a line still being written
        cmd, wire = decode_request(bytes.fromhex(parts[1]))
        if cmd is not None and cmd.name == "set_output_state":
            rows.append((int(parts[0]), wire))
    return rows


def running_at(journal: Path, port: int = 0) -> int | None:
    """When ``port`` (0 = A) was last set running."""
    times = [t for t, w in outputs(journal) if w["port"] == port and w["power"] != 0]
    return times[-1] if times else None


def braked_at(journal: Path, after: int, port: int = 0) -> int | None:
    """When ``port`` was first set to power 0 after ``after`` (wall ns), if it was."""
    return next((t for t, w in outputs(journal) if t > after and w["power"] == 0
                 and w["port"] in (port, 0xFF)), None)


def ms(t_ns: int, since_ns: int) -> str:
    return f"{(t_ns - since_ns) / 1e6:.0f} ms"


def stop_all(*procs: subprocess.Popen[str] | None) -> None:
    for proc in procs:
        if proc is None or proc.poll() is not None:
            continue
        proc.send_signal(signal.SIGCONT)
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def motor_state(session: zenoh.Session, brick: str) -> dict:
    ok, payload = call(session, brick, "get_output_state", {"port": "A"})
    assert ok, payload
    return json.loads(payload)


def test_router_then_commander_killed_brakes_with_no_router(tmp_path: Path) -> None:
    """The issue's first hole: router -9, commander -9, router back 4 s later."""
    endpoint, journal = f"tcp/127.0.0.1:{free_port()}", tmp_path / "d1"
    first = second = bridge = boss = None
    try:
        first = router(endpoint)
        bridge = client_bridge("d1", endpoint, journal)
        boss = commander(endpoint, "d1")
        assert running_at(journal) is not None
        t_lost = time.time_ns()
        first.kill()  # the bridge's only contact goes: Zenoh sends it no DELETE for anything
        first.wait()
        boss.kill()
        boss.wait()
        time.sleep(4)
        braked = braked_at(journal, t_lost)
        assert braked is not None, "motor A still running with neither router nor commander"
        print(f"router killed -> brake at the brick after {ms(braked, t_lost)} "
              f"(lease {LEASE_MS} ms)")
        second = router(endpoint)
        with zenoh.open(client_config(endpoint)) as s:
            events = declare_advanced_subscriber(  # the event was held until contact was back
                s, "nxt/d1/event/dead_man", zenoh.handlers.FifoChannel(16),
                history=HistoryConfig(detect_late_publishers=True))
            sample = wait_for(events.handler.try_recv, timeout=30)
            event = json.loads(sample.payload.to_bytes())
            # no transport for the lease, or (if the closing router was still listed for
            # a moment) not found by the liveliness get at once
            assert event["ports"] == ["A"] and event["reason"] in ("no_contact", "unreachable")
            assert event["action"] == "brake" and event["commander"].startswith(
                "nxtfleet/commander/test-")
            state = wait_for(lambda: motor_state(s, "d1"), timeout=30)
            assert state["power"] == 0
            events.undeclare()
    finally:
        stop_all(boss, bridge, first, second)


def test_a_lost_router_is_noticed_though_another_transport_stays(tmp_path: Path) -> None:
    """A peer bridge behind a router keeps a direct link to an observer: when the router
    dies it still has contact, but the commander's token went with the router, silently;
    a liveliness get no longer finds it, so the bridge brakes at once."""
    hub_endpoint, journal = f"tcp/127.0.0.1:{free_port()}", tmp_path / "u1"
    hub = boss = None
    bridge = None
    try:
        hub = router(hub_endpoint)
        bridge = start_bridge("u1", f"sim:u1?journal={journal}", *QUIET, "-e", hub_endpoint)
        with zenoh.open(client_config(bridge.endpoint)) as s:
            events = s.declare_subscriber("nxt/u1/event/dead_man",
                                          zenoh.handlers.FifoChannel(16))
            boss = commander(hub_endpoint, "u1")
            t_lost = time.time_ns()
            hub.kill()
            hub.wait()
            braked = wait_for(lambda: braked_at(journal, t_lost), timeout=LEASE_S + 5)
            print(f"router killed, a peer still connected -> brake after {ms(braked, t_lost)}")
            event = json.loads(wait_for(events.try_recv, timeout=10).payload.to_bytes())
            assert event["reason"] == "unreachable" and event["ports"] == ["A"]
            assert boss.poll() is None  # alive, but out of the bridge's sight
            assert motor_state(s, "u1")["power"] == 0
            events.undeclare()
    finally:
        stop_all(boss, bridge.proc if bridge else None, hub)


def test_router_killed_mid_move_brakes_every_brick(tmp_path: Path) -> None:
    """``nxtfleet move x1.A=3600@50 x2.A=3600@50`` and the router killed 2 s in."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    journals = {b: tmp_path / b for b in ("x1", "x2")}
    first = second = mover = None
    bridges: list[subprocess.Popen[str]] = []
    try:
        first = router(endpoint)
        bridges = [client_bridge(b, endpoint, j) for b, j in journals.items()]
        mover = nxtfleet("move", "x1.A=3600@50", "x2.A=3600@50", "-e", endpoint,
                         "--move-timeout", "60", cwd=tmp_path)
        wait_for(lambda: all(running_at(j) for j in journals.values()), timeout=30)
        time.sleep(2)
        t_lost = time.time_ns()
        first.kill()
        first.wait()
        for brick, journal in journals.items():
            braked = wait_for(lambda j=journal: braked_at(j, t_lost), timeout=LEASE_S + 5)
            limit_at = running_at(journal) + 7.2e9  # 3600° at ~500°/s
            assert braked < limit_at, f"{brick} ran to its limit"
            print(f"{brick}: router killed -> brake at the brick after {ms(braked, t_lost)}")
        second = router(endpoint)
        # the aborted move keeps braking until its bricks answer, then the CLI ends
        assert mover.wait(timeout=30) == 1
        assert mover.stderr is not None
        err = mover.stderr.read()
        assert "Traceback" not in err and "nxtfleet move:" in err, err
        with zenoh.open(client_config(endpoint)) as s:
            for brick in journals:
                state = wait_for(lambda b=brick: motor_state(s, b), timeout=30)
                assert state["power"] == 0 and 0 < state["tacho_count"] < 3600 - 500, state
    finally:
        stop_all(mover, *bridges, first, second)


def test_a_frozen_bridge_brakes_right_after_it_thaws(tmp_path: Path) -> None:
    """SIGSTOP for longer than the lease, mid-run; the commander stays alive throughout."""
    endpoint, journal = f"tcp/127.0.0.1:{free_port()}", tmp_path / "f1"
    hub = bridge = boss = None
    try:
        hub = router(endpoint)
        bridge = client_bridge("f1", endpoint, journal)
        boss = commander(endpoint, "f1")
        bridge.send_signal(signal.SIGSTOP)
        t_stop = time.time_ns()
        time.sleep(LEASE_S + 2)
        t_cont = time.time_ns()
        bridge.send_signal(signal.SIGCONT)
        braked = wait_for(lambda: braked_at(journal, t_stop), timeout=10)
        assert braked > t_cont and boss.poll() is None  # the freeze itself, not a DELETE
        print(f"frozen {ms(t_cont, t_stop)} -> brake at the brick {ms(braked, t_cont)} "
              "after SIGCONT")
        with zenoh.open(client_config(endpoint)) as s:
            first = wait_for(lambda: motor_state(s, "f1"), timeout=30)
            time.sleep(0.3)
            assert first["power"] == 0 and motor_state(s, "f1")["tacho_count"] == first[
                "tacho_count"]  # braked: holding its position
    finally:
        stop_all(boss, bridge, hub)


def test_commander_dying_while_the_bridge_is_cut_off_is_braked(tmp_path: Path) -> None:
    """The router frozen (a partition: no TCP reset), the commander killed after the lease."""
    endpoint, journal = f"tcp/127.0.0.1:{free_port()}", tmp_path / "p1"
    hub = bridge = boss = None
    try:
        hub = router(endpoint)
        bridge = client_bridge("p1", endpoint, journal)
        boss = commander(endpoint, "p1")
        hub.send_signal(signal.SIGSTOP)
        t_cut = time.time_ns()
        time.sleep(LEASE_S + 1)  # the bridge's session has dropped the router by now
        boss.kill()
        boss.wait()
        braked = wait_for(lambda: braked_at(journal, t_cut), timeout=2 * LEASE_S + 5)
        assert hub.poll() is None  # still frozen: nothing told the bridge anything
        print(f"router frozen -> brake at the brick after {ms(braked, t_cut)} (the bridge "
              f"notices after the lease, {LEASE_MS} ms, and waits one more)")
    finally:  # the frozen router killed first: thawed, it takes 10 s and more to close,
        if hub is not None:  # and the bridge waits ~7 s to close towards it while frozen
            hub.kill()
        stop_all(boss, bridge, hub)


def test_an_aborted_move_keeps_braking_a_frozen_brick_until_it_answers(tmp_path: Path) -> None:
    """With the bridge's own dead-man off, only the orchestrator's retries can stop it."""
    bridge = start_bridge("r1", f"sim:r1?journal={tmp_path / 'r1'}", *QUIET,
                          "--dead-man", "off")
    mover = nxtfleet("move", "r1.A=3600@50", "-e", bridge.endpoint, "--move-timeout", "60",
                     cwd=tmp_path)
    journal = tmp_path / "r1"
    try:
        wait_for(lambda: running_at(journal), timeout=30)
        bridge.proc.send_signal(signal.SIGSTOP)
        t_stop = time.time_ns()
        time.sleep(10)  # the move aborts meanwhile, and its first brake times out (5 s)
        t_cont = time.time_ns()
        bridge.proc.send_signal(signal.SIGCONT)
        braked = wait_for(lambda: braked_at(journal, t_stop), timeout=20)
        assert braked > t_cont
        print(f"aborted move: brake at the brick {ms(braked, t_cont)} after the bridge thawed")
        assert mover.wait(timeout=20) == 1  # well before the retries' 30 s bound
        assert mover.stderr is not None and "Traceback" not in mover.stderr.read()
    finally:
        stop_all(mover)
        bridge.proc.send_signal(signal.SIGCONT)
        bridge.stop()


class Cable:
    """A TCP proxy standing in for a brick's cable: ``cut()`` drops every connection and
    hangs up on new ones until ``plug()``; the brick behind it keeps running meanwhile."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target, self.plugged = target, threading.Event()
        self.plugged.set()
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.conns: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.server.accept()
            except OSError:
                return
            if not self.plugged.is_set():
                conn.close()
                continue
            upstream = socket.create_connection(self.target)
            self.conns += [conn, upstream]
            for a, b in ((conn, upstream), (upstream, conn)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while data := src.recv(4096):
                dst.sendall(data)
        for sock in (src, dst):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        self.plugged.clear()
        for sock in self.conns:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        self.conns = []

    def plug(self) -> None:
        self.plugged.set()

    def close(self) -> None:
        self.cut()
        self.server.close()


def test_a_commander_lost_while_the_brick_is_unplugged_is_braked_when_it_is_back(
        tmp_path: Path) -> None:
    """The brick's link is down when the commander dies: the brake cannot go out then, and
    goes out as soon as the link is back (the brick kept running all along)."""
    journal = tmp_path / "c1"
    sim = start_sim("c1", "--tcp", "127.0.0.1:0", "--journal", str(journal))
    assert sim.tcp is not None
    host, port = sim.tcp.rsplit(":", 1)
    cable = Cable((host, int(port)))
    bridge = start_bridge("c1", f"tcp:127.0.0.1:{cable.port}", *QUIET)
    boss = None
    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            wait_for(lambda: call(s, "c1", "get_battery_level", {})[0], timeout=20)
            boss = commander(bridge.endpoint, "c1")
            cable.cut()
            wait_for(lambda: json.loads(call(s, "c1", "get_battery_level", {})[1]).get(
                "error") == "link_down", timeout=20)
            t_kill = time.time_ns()
            boss.kill()  # its token goes at once: the brake has nowhere to go
            boss.wait()
            time.sleep(1)
            assert braked_at(journal, t_kill) is None
            t_plug = time.time_ns()
            cable.plug()
            braked = wait_for(lambda: braked_at(journal, t_kill), timeout=20)
            print(f"link back -> brake at the brick after {ms(braked, t_plug)} (reconnect "
                  "backoff included)")
            state = wait_for(lambda: motor_state(s, "c1"), timeout=10)
            assert state["power"] == 0
    finally:
        stop_all(boss)
        bridge.stop()
        cable.close()
        sim.stop()
