"""Synchronized start (@cmd/sync), dead-man and motors on exit, against bridge processes.

The simulated bricks write each telegram's arrival at the firmware to a journal
(``sim:NAME?journal=FILE``), so the tests see when the brick really got it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from helpers import ROOT, call, client_config, start_bridge, start_sim, wait_for

from bench.harness import child_env, free_port, nxtfleet_argv, stop
from nxtfleet.bridge.link import open_link
from nxtfleet.bridge.protocol import encode_request
from nxtfleet.bridge.protocol.codec import command, decode_reply
from nxtfleet.bridge.sim.brick import read_journal

pytestmark = pytest.mark.quiet  # timing-sensitive: no ordinary test meanwhile

FIELDS = {"port": "A", "power": 75, "mode": ["MOTORON", "REGULATED"],
          "regulation_mode": "MOTOR_SPEED", "run_state": "RUNNING", "tacho_limit": 0}
RUN = {"command": "set_output_state", **FIELDS}
QUIET = ("--motor-rate", "0", "--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0")


@pytest.fixture
def bridges(tmp_path: Path) -> Iterator[list[tuple[str, str, Path]]]:
    """Three bridges on in-process simulated bricks with different latency profiles."""
    made, procs = [], []
    for name, profile in (("s1", "none"), ("s2", "usb"), ("s3", "bluetooth")):
        journal = tmp_path / f"{name}.journal"
        b = start_bridge(name, f"sim:{name}?profile={profile}&journal={journal}", *QUIET)
        procs.append(b)
        made.append((name, b.endpoint, journal))
    yield made
    for b in procs:
        b.stop()


def session_for(endpoints: list[str]) -> zenoh.Session:
    config = client_config(endpoints[0])
    config.insert_json5("connect/endpoints", json.dumps(endpoints))
    return zenoh.open(config)


def wait_alive(session: zenoh.Session, brick: str) -> None:
    wait_for(lambda: any(r.ok is not None for r in session.liveliness().get(
        f"nxt/{brick}/@alive/brick", timeout=1.0)))


def test_sync_fires_at_the_deadline_on_every_brick(bridges) -> None:
    with session_for([e for _, e, _ in bridges]) as s:
        events = s.declare_subscriber("nxt/*/event/sync", zenoh.handlers.FifoChannel(16))
        for name, _, _ in bridges:
            wait_alive(s, name)
            call(s, name, "get_battery_level", {})  # a first round trip: a latency figure
        t_start = time.time_ns() + 400_000_000
        body = {"t_start_ns": t_start, "commands": [RUN, {**RUN, "port": "B"}], "id": "m1"}
        replies = list(s.get("nxt/*/@cmd/sync", payload=json.dumps(body), timeout=5,
                             target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE))
        acks = {str(r.ok.key_expr).split("/")[1]: json.loads(r.ok.payload.to_bytes())
                for r in replies if r.ok is not None}
        assert sorted(acks) == ["s1", "s2", "s3"], replies
        for ack in acks.values():
            assert ack["id"] == "m1" and ack["armed"] == 2 and ack["t_start_ns"] == t_start
            assert ack["fire_ns"] == t_start - ack["latency_ns"]
        assert acks["s3"]["latency_ns"] > acks["s1"]["latency_ns"]  # bluetooth is slower
        fired = {}
        while len(fired) < 3:
            sample = events.recv()
            fired[str(sample.key_expr).split("/")[1]] = json.loads(sample.payload.to_bytes())
    starts = []
    for name, _, journal in bridges:
        event = fired[name]
        assert event["result"] == "sent" and event["id"] == "m1", event
        assert event["t_sent_ns"] >= acks[name]["fire_ns"]  # never early
        arrivals = read_journal(str(journal), "set_output_state")
        assert len(arrivals) == 2
        assert arrivals[0] >= event["t_sent_ns"]
        starts.append(arrivals[0])
    print(f"start spread across 3 bricks: {(max(starts) - min(starts)) / 1e6:.3f} ms")


def test_sync_refuses_a_past_deadline_and_bad_requests(bridges) -> None:
    name, endpoint, journal = bridges[0]
    past = {"t_start_ns": time.time_ns() - 1_000_000, "commands": [RUN]}
    bad = [
        (b"{nope", "invalid_request", "not JSON"),
        (json.dumps([1]).encode(), "invalid_request", "t_start_ns"),
        (json.dumps(past).encode(), "deadline_passed", "in the past"),
        (json.dumps({"t_start_ns": "soon", "commands": [RUN]}).encode(), "invalid_request",
         "t_start_ns"),
        (json.dumps({"t_start_ns": time.time_ns() + 10**9, "commands": []}).encode(),
         "invalid_request", "commands"),
        (json.dumps({"t_start_ns": time.time_ns() + 10**9,
                     "commands": [{"command": "fly"}]}).encode(), "invalid_request", "'fly'"),
        (json.dumps({"t_start_ns": time.time_ns() + 10**9,
                     "commands": [{**RUN, "power": 101}]}).encode(), "invalid_request", "power"),
        (json.dumps({"t_start_ns": time.time_ns() + 10**9,
                     "commands": [{**RUN, "reply": True}]}).encode(), "invalid_request", "reply"),
        (json.dumps({"t_start_ns": time.time_ns() + 10**9, "commands": [RUN],
                     "when": 1}).encode(), "invalid_request", "when"),
        (json.dumps({"t_start_ns": time.time_ns() + 10**18, "commands": [RUN]}).encode(),
         "invalid_request", "nanoseconds"),
        (json.dumps({"t_start_ns": time.time_ns() + 10**9, "commands": [RUN],
                     "lead_ms": -1}).encode(), "invalid_request", "lead_ms"),
        (json.dumps({"t_start_ns": time.time_ns() + 10**9, "commands": [RUN],
                     "max_late_ms": True}).encode(), "invalid_request", "max_late_ms"),
        (json.dumps({"t_start_ns": time.time_ns() + 10**9, "commands": [RUN],
                     "lead_ms": 1e9}).encode(), "invalid_request", "lead_ms"),
    ]
    with session_for([endpoint]) as s:
        wait_alive(s, name)
        for payload, error, text in bad:
            ok, out = call(s, name, "sync", payload)
            body = json.loads(out)
            assert not ok and body["error"] == error and text in body["message"], (payload, body)
        ok, out = call(s, name, "get_battery_level", {})
        assert ok  # still serving
    assert read_journal(str(journal), "set_output_state") == []  # nothing was executed


def test_a_cancelled_sync_never_fires(bridges) -> None:
    name, endpoint, journal = bridges[0]
    with session_for([endpoint]) as s:
        events = s.declare_subscriber(f"nxt/{name}/event/sync", zenoh.handlers.FifoChannel(16))
        wait_alive(s, name)
        t_start = time.time_ns() + 800_000_000
        ok, out = call(s, name, "sync", {"t_start_ns": t_start, "commands": [RUN], "id": "c1"})
        assert ok, out
        ok, out = call(s, name, "sync", {"cancel": "c1"})
        assert ok and json.loads(out) == {"id": "c1", "cancelled": True}
        ok, out = call(s, name, "sync", {"cancel": "c1"})
        assert json.loads(out)["cancelled"] is False
        # a later sync on the same bridge still fires: the cancelled one left nothing behind
        ok, out = call(s, name, "sync", {"t_start_ns": t_start + 200_000_000,
                                         "commands": [{**RUN, "port": "C"}], "id": "c2"})
        assert ok, out
        event = json.loads(events.recv().payload.to_bytes())
        assert event["id"] == "c2" and event["result"] == "sent"
    arrivals = read_journal(str(journal), "set_output_state")
    assert len(arrivals) == 1 and arrivals[0] >= t_start + 200_000_000 - 10**6


def test_commands_are_served_while_a_sync_waits_for_its_moment(bridges) -> None:
    """A sync queued long before its moment (lead_ms) does not hold the link: queries in
    the lead are answered before it fires, and it still fires at its time."""
    name, endpoint, journal = bridges[2]  # bluetooth: every exchange takes ~60 ms
    with session_for([endpoint]) as s:
        events = s.declare_subscriber(f"nxt/{name}/event/sync", zenoh.handlers.FifoChannel(4))
        wait_alive(s, name)
        t_start = time.time_ns() + 1_500_000_000
        ok, out = call(s, name, "sync", {"t_start_ns": t_start, "commands": [RUN],
                                         "id": "held", "lead_ms": 1000})
        assert ok, out
        fire_ns = json.loads(out)["fire_ns"]
        wait_for(lambda: time.time_ns() > fire_ns - 900_000_000)  # it is on the link thread
        answered = []
        for _ in range(3):
            ok, out = call(s, name, "get_battery_level", {})
            assert ok, out
            answered.append(time.time_ns())
        event = json.loads(events.recv().payload.to_bytes())
    assert event["result"] == "sent", event
    assert event["lead_ns"] > 900_000_000  # queued the lead asked for (less its wake-up)
    assert answered[-1] < event["t_sent_ns"]  # the queries did not wait for the sync
    assert event["t_sent_ns"] >= fire_ns
    assert read_journal(str(journal), "set_output_state")[0] >= t_start - 10**6


def test_a_host_seen_waking_late_queues_syncs_earlier() -> None:
    """Frozen for a moment now and then (SIGSTOP: what a loaded host does to a process), the
    bridge sees its timed wake-ups come late and queues the next sync earlier than it did
    before."""
    bridge = start_bridge("late1", "sim:late1", *QUIET)  # the drain's sweeps tick at 20 Hz

    def lead() -> int:
        ok, out = call(s, "late1", "sync", {"t_start_ns": time.time_ns() + 600_000_000,
                                            "commands": [RUN]})
        assert ok, out
        event = json.loads(events.recv().payload.to_bytes())
        assert event["result"] == "sent", event
        return event["lead_ns"]

    try:
        with session_for([bridge.endpoint]) as s:
            events = s.declare_subscriber("nxt/late1/event/sync", zenoh.handlers.FifoChannel(4))
            wait_alive(s, "late1")
            before = lead()
            for _ in range(3):
                bridge.proc.send_signal(signal.SIGSTOP)
                time.sleep(0.15)
                bridge.proc.send_signal(signal.SIGCONT)
                time.sleep(0.2)
            after = lead()
            # twice that lateness: a deadline 100 ms away is now too near for this link
            ok, near = call(s, "late1", "sync", {"t_start_ns": time.time_ns() + 100_000_000,
                                                 "commands": [RUN]})
    finally:
        bridge.stop()
    print(f"lead before {before / 1e6:.1f} ms, after the stalls {after / 1e6:.1f} ms")
    assert after >= before + 100_000_000, (before, after)  # twice the lateness, and more
    refusal = json.loads(near)
    assert not ok and refusal["error"] == "deadline_passed", refusal
    assert "this link needs" in refusal["message"], refusal


COMMANDER = textwrap.dedent("""
    import json, sys, time, zenoh
    endpoint, brick, key, mode, port = sys.argv[1:6]
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    with zenoh.open(c) as s:
        token = s.liveliness().declare_token(key)
        run = {"port": port, "power": 50, "mode": ["MOTORON", "REGULATED"],
               "regulation_mode": "MOTOR_SPEED", "run_state": "RUNNING", "tacho_limit": 0,
               "commander": key, "reply": True}
        if mode == "run":
            r = list(s.get(f"nxt/{brick}/@cmd/set_output_state", payload=json.dumps(run),
                           timeout=5))
        else:
            body = {"t_start_ns": time.time_ns() + 30 * 10**9, "commander": key, "id": "far",
                    "commands": [{"command": "set_output_state", **{k: v for k, v in run.items()
                                  if k not in ("commander", "reply")}}]}
            r = list(s.get(f"nxt/{brick}/@cmd/sync", payload=json.dumps(body), timeout=5))
        print("ok" if r and r[0].ok is not None else r[0].err.payload.to_string(), flush=True)
        time.sleep(60)
""")


def commander(endpoint: str, brick: str, key: str, mode: str = "run",
              port: str = "A") -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-c", COMMANDER, endpoint, brick, key, mode, port],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "ok"
    return proc


def kill(proc: subprocess.Popen[str], events: zenoh.Subscriber) -> dict:
    """SIGKILL a commander; the bridge's dead_man event."""
    proc.kill()
    proc.wait()
    return json.loads(events.recv().payload.to_bytes())


def motor_a(s: zenoh.Session, brick: str) -> dict:
    ok, out = call(s, brick, "get_output_state", {"port": "A"})
    assert ok, out
    return json.loads(out)


def test_dead_man_brakes_the_motors_of_a_killed_commander(bridges) -> None:
    name, endpoint, _ = bridges[0]
    with session_for([endpoint]) as s:
        events = s.declare_subscriber(f"nxt/{name}/event/dead_man",
                                      zenoh.handlers.FifoChannel(16))
        wait_alive(s, name)
        proc = commander(endpoint, name, "tests/commander/1")
        assert motor_a(s, name)["power"] == 50
        event = kill(proc, events)
        assert event["commander"] == "tests/commander/1" and event["ports"] == ["A"]
        assert event["action"] == "brake"
        state = wait_for(lambda: (m := motor_a(s, name))["power"] == 0 and m)
        assert state["mode"] & 0x02 and state["run_state"] == 0x20  # MOTORON|BRAKE, held


def test_dead_man_leaves_motors_someone_else_took_over(bridges) -> None:
    name, endpoint, _ = bridges[0]
    with session_for([endpoint]) as s:
        events = s.declare_subscriber(f"nxt/{name}/event/dead_man",
                                      zenoh.handlers.FifoChannel(16))
        wait_alive(s, name)
        proc = commander(endpoint, name, "tests/commander/2")
        ok, out = call(s, name, "set_output_state", {**FIELDS, "power": 30, "reply": True})
        assert ok, out  # no commander: the port is no longer under dead-man control
        other = commander(endpoint, name, "tests/commander/2b", port="B")
        proc.kill()
        proc.wait()
        time.sleep(1.0)  # its loss is handled (at once: its transport closes) before the next
        event = kill(other, events)  # the first event: none for a commander with nothing braked
        assert (event["commander"], event["ports"]) == ("tests/commander/2b", ["B"])
        assert motor_a(s, name)["power"] == 30


def test_dead_man_cancels_an_armed_sync(bridges) -> None:
    name, endpoint, journal = bridges[0]
    with session_for([endpoint]) as s:
        events = s.declare_subscriber(f"nxt/{name}/event/dead_man",
                                      zenoh.handlers.FifoChannel(16))
        wait_alive(s, name)
        proc = commander(endpoint, name, "tests/commander/3", mode="sync")
        event = kill(proc, events)
        assert event["cancelled_syncs"] == ["far"]
        _, out = call(s, name, "sync", {"cancel": "far"})
        assert json.loads(out)["cancelled"] is False  # already gone
    assert read_journal(str(journal), "set_output_state") == []


def test_a_commander_must_be_alive(bridges) -> None:
    name, endpoint, journal = bridges[0]
    with session_for([endpoint]) as s:
        wait_alive(s, name)
        for cmd, body in (("set_output_state", {**FIELDS, "commander": "nobody/here"}),
                          ("sync", {"t_start_ns": time.time_ns() + 10**9, "commands": [RUN],
                                    "commander": "nobody/here"})):
            ok, out = call(s, name, cmd, body)
            err = json.loads(out)
            assert not ok and err["error"] == "commander_not_alive", err
        ok, out = call(s, name, "set_output_state", {**FIELDS, "commander": "a/*"})
        assert not ok and "wildcards" in json.loads(out)["message"]
    assert read_journal(str(journal), "set_output_state") == []


@pytest.mark.parametrize("on_exit, power, mode", [("brake", 0, 0x07), ("float", 0, 0x00),
                                                  ("leave", 75, 0x05)])
def test_motors_on_bridge_exit(tmp_path: Path, on_exit: str, power: int, mode: int) -> None:
    sim = start_sim("exit1", "--tcp", "127.0.0.1:0")
    bridge = start_bridge("exit1", f"tcp:{sim.tcp}", *QUIET, "--on-exit", on_exit)
    try:
        with session_for([bridge.endpoint]) as s:
            wait_alive(s, "exit1")
            assert call(s, "exit1", "set_output_state", {**FIELDS, "reply": True})[0]
        assert bridge.stop() == 0
        with open_link(f"tcp:{sim.tcp}") as link:
            state = decode_reply(command("get_output_state"), link.transact(
                encode_request("get_output_state", port=0)))
        assert (state["power"], state["mode"]) == (power, mode)
    finally:
        bridge.stop()
        sim.stop()


def fifo_threads(pid: int) -> int:
    """How many threads of process ``pid`` the kernel runs in SCHED_FIFO."""
    tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    return sum(os.sched_getscheduler(t) == os.SCHED_FIFO for t in tids)


FIFO_PROBE = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))"


@pytest.mark.parametrize("permitted", [True, False])
def test_the_firing_threads_run_real_time_where_permitted(permitted: bool) -> None:
    """The kernel is the oracle: where SCHED_FIFO is permitted the sync scheduler runs in
    it, and the link thread too from when a timed send is handed to it until it is out
    (one thread, then two, then one; info says so); a bridge without CAP_SYS_NICE
    (setpriv) has none, says why once on stderr and in info, and still fires on time."""
    name = f"rt{int(permitted)}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    wrap = [] if permitted else ["setpriv", "--bounding-set", "-sys_nice", "--inh-caps",
                                 "-sys_nice"]
    if permitted and subprocess.run([sys.executable, "-c", FIFO_PROBE]).returncode != 0:
        pytest.skip("this host permits no SCHED_FIFO")
    if not permitted and shutil.which("setpriv") is None:
        pytest.skip("no setpriv to drop CAP_SYS_NICE")
    proc = subprocess.Popen([*wrap, *nxtfleet_argv("bridge", "--brick", name, "--link",
                                                   f"sim:{name}", "-l", endpoint, *QUIET)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=child_env())
    try:
        assert proc.stdout is not None and proc.stdout.readline().startswith("bridge ")
        with session_for([endpoint]) as s:
            wait_alive(s, name)
            info = json.loads(next(iter(s.get(f"nxt/{name}/info", timeout=5))).ok
                              .payload.to_bytes())
            threads = [fifo_threads(proc.pid)]
            events = s.declare_subscriber(f"nxt/{name}/event/sync",
                                          zenoh.handlers.FifoChannel(4))
            fire = time.time_ns() + 1_500_000_000
            ok, out = call(s, name, "sync", {"t_start_ns": fire, "lead_ms": 1000,
                                             "commands": [RUN], "max_late_ms": 50})
            assert ok, out
            while time.time_ns() < fire - 700_000_000:  # handed to the link thread by now
                time.sleep(0.05)
            threads.append(fifo_threads(proc.pid))
            event = json.loads(events.recv().payload.to_bytes())
            time.sleep(0.2)
            threads.append(fifo_threads(proc.pid))
    finally:
        stop(proc)
    err = proc.stderr.read() if proc.stderr else ""
    assert event["result"] == "sent", event
    if permitted:
        assert threads == [1, 2, 1] and info["scheduling"].startswith("SCHED_FIFO"), (
            threads, info)
        assert "normal priority" not in err
    else:
        assert threads == [0, 0, 0] and info["scheduling"].startswith("normal (SCHED_FIFO not "
                                                              "permitted"), info
        assert err.count("timed sends at normal priority: SCHED_FIFO not permitted") == 1, err
