"""Sustained load on bridge processes: many clients at once, telemetry at full rate
during moves, thousands of relayed messages while the source's link comes and goes.

Nothing here is a speed threshold: the flood compares motor commands with the user
commands they overtake in the same run, and everything else is accounting (every
query answered exactly once, queues bounded, no message lost or doubled).
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import textwrap
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

import pytest
import zenoh
from helpers import ROOT, call, client_config, start_bridge, start_sim, wait_for

from nxtfleet.bridge.service import MAX_QUEUED
from nxtfleet.orchestrator.config import Move, MoveTarget, Relay
from nxtfleet.orchestrator.fleet import Fleet
from nxtfleet.orchestrator.relay import RelayWorker

pytestmark = pytest.mark.alone  # timing-sensitive: runs while no other test does

QUIET = ("--motor-rate", "0", "--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0")
GET_TIMEOUT = 20.0  # s: every query of these tests has one; none is allowed to run into it

# A flooding client: its own process and plain Zenoh session. It keeps DEPTH queries
# outstanding (callbacks only record and release a slot), reissues each as soon as it is
# answered, and sorts every query by what came back: one ok, one `busy`, one other
# error, or a hang (no reply at all, or Zenoh's own "Timeout").
FLOODER = textwrap.dedent("""
    import json, sys, threading, time, zenoh
    endpoint, brick, seconds, depth, timeout = sys.argv[1:6]
    seconds, depth, timeout = float(seconds), int(depth), float(timeout)
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    QUERIES = [("get_battery_level", {}), ("get_output_state", {"port": "B"})]
    with zenoh.open(c) as s:
        while not list(s.get(f"nxt/{brick}/@cmd/get_battery_level", payload="{}",
                             timeout=timeout)):
            time.sleep(0.05)  # no route yet
        print("ready", flush=True)
        sys.stdin.readline()
        slots = threading.Semaphore(depth)
        finished = []  # (t_sent, [(t_reply, reply)]) of every query, appended once each

        def issue(i):
            name, body = QUERIES[i % 2]
            replies = []
            t0 = time.monotonic()

            def on_reply(reply):
                replies.append((time.monotonic(), reply))

            def on_done():
                finished.append((t0, replies))
                slots.release()

            s.get(f"nxt/{brick}/@cmd/{name}", payload=json.dumps(body), timeout=timeout,
                  handler=zenoh.handlers.Callback(on_reply, on_done, indirect=False))

        sent, end = 0, time.monotonic() + seconds
        while time.monotonic() < end:
            if slots.acquire(timeout=0.1):
                issue(sent)
                sent += 1
        for _ in range(depth):  # every outstanding query ends (answered or timed out)
            slots.acquire(timeout=timeout + 10)
        counts = {"sent": sent, "finished": len(finished), "ok": 0, "busy": 0, "other": 0,
                  "hang": 0, "extra": 0, "ok_latency_s": 0.0}
        others = {}
        for t0, replies in finished:
            if len(replies) > 1:
                counts["extra"] += 1
            if not replies:
                counts["hang"] += 1
                continue
            t1, reply = replies[0]
            if reply.ok is not None:
                counts["ok"] += 1
                counts["ok_latency_s"] += t1 - t0
                continue
            raw = reply.err.payload.to_bytes()
            try:
                error = json.loads(raw).get("error")
            except ValueError:
                error = None
            if error == "busy":
                counts["busy"] += 1
            elif raw == b"Timeout":
                counts["hang"] += 1
            else:
                counts["other"] += 1
                others[str(error or raw[:60])] = others.get(str(error or raw[:60]), 0) + 1
        counts["others"] = others
        print(json.dumps(counts), flush=True)
""")
CLIENTS, DEPTH, FLOOD_S = 4, 200, 5.0  # 800 outstanding: more than MAX_QUEUED may wait
MOTOR = {"port": "A", "mode": ["MOTORON", "REGULATED"], "regulation_mode": "MOTOR_SPEED",
         "run_state": "RUNNING", "tacho_limit": 0, "reply": True}


def info(s: zenoh.Session, brick: str) -> dict:
    replies = list(s.get(f"nxt/{brick}/info", timeout=GET_TIMEOUT))
    assert len(replies) == 1 and replies[0].ok is not None, replies
    return json.loads(replies[0].ok.payload.to_bytes())


def alive(s: zenoh.Session, brick: str) -> bool:
    return any(r.ok is not None for r in s.liveliness().get(f"nxt/{brick}/@alive/brick",
                                                            timeout=1.0))


def test_four_clients_flood_one_bridge_motors_first_queue_bounded() -> None:
    bridge = start_bridge("flood", "sim:flood?profile=usb")
    clients: list[subprocess.Popen[str]] = []
    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            wait_for(lambda: alive(s, "flood"), timeout=30)
            clients = [subprocess.Popen(
                [sys.executable, "-c", FLOODER, bridge.endpoint, "flood", str(FLOOD_S),
                 str(DEPTH), str(GET_TIMEOUT)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                text=True, cwd=ROOT) for _ in range(CLIENTS)]
            for c in clients:
                assert c.stdout is not None and c.stdout.readline().strip() == "ready"
            for c in clients:
                assert c.stdin is not None
                c.stdin.write("go\n")
                c.stdin.flush()

            depths: list[int] = []
            sampling = threading.Event()

            def sample_queue() -> None:  # the bridge's link queue, from its info
                while not sampling.is_set():
                    depths.append(info(s, "flood")["link_stats"]["queue"])
                    sampling.wait(0.1)

            sampler = threading.Thread(target=sample_queue, daemon=True)
            sampler.start()
            motor_s: list[float] = []
            time.sleep(0.5)  # the flood has filled the link queue
            while all(c.poll() is None for c in clients) and len(motor_s) < 200:
                t0 = time.monotonic()
                ok, out = call(s, "flood", "set_output_state",
                               {**MOTOR, "power": 10 + len(motor_s) % 50}, timeout=GET_TIMEOUT)
                motor_s.append(time.monotonic() - t0)
                assert ok, out  # answered, not refused: motors never see `busy`
                time.sleep(0.05)
            results = []
            for c in clients:
                out, _ = c.communicate(timeout=GET_TIMEOUT + 60)
                assert c.returncode == 0, out
                results.append(json.loads(out.strip().splitlines()[-1]))
            sampling.set()
            sampler.join(timeout=GET_TIMEOUT)

            total = Counter()
            for r in results:
                total.update({k: v for k, v in r.items() if k != "others"})
            user_mean = total["ok_latency_s"] / max(1, total["ok"])
            motor_mean = sum(motor_s) / len(motor_s)
            polls = 16  # telemetry polls (one per stream at most) and motor commands
            print(f"flood: {total['sent']} queries from {CLIENTS} clients in {FLOOD_S:g} s: "
                  f"{total['ok']} ok, {total['busy']} busy, {total['other']} other errors "
                  f"{[r['others'] for r in results]}, {total['hang']} hangs, "
                  f"{total['extra']} extra replies; link queue max {max(depths)} over "
                  f"{len(depths)} samples (limit {MAX_QUEUED}); {len(motor_s)} motor commands "
                  f"mean {motor_mean * 1e3:.1f} ms (max {max(motor_s) * 1e3:.1f} ms), user "
                  f"commands mean {user_mean * 1e3:.1f} ms")
            assert total["finished"] == total["sent"]  # every query ended ...
            assert total["hang"] == total["extra"] == total["other"] == 0  # ... answered once
            assert total["ok"] + total["busy"] == total["sent"]
            assert total["busy"] > 0  # more than MAX_QUEUED waited: the limit turned some away
            assert depths and max(depths) <= MAX_QUEUED + polls
            assert len(motor_s) >= 5
            assert motor_mean < user_mean  # MOTOR goes before the USER commands queued earlier

            ok, out = call(s, "flood", "get_battery_level", {}, timeout=GET_TIMEOUT)
            assert ok, out  # still serving
            wait_for(lambda: info(s, "flood")["link_stats"]["queue"] <= polls, timeout=30)
            body = info(s, "flood")
            assert body["alive"] and body["link_stats"]["errors"] == 0
            assert call(s, "flood", "set_output_state", {**MOTOR, "power": 0})[0]
        assert bridge.stop() == 0
    finally:
        for c in clients:
            if c.poll() is None:
                c.kill()
                c.communicate()
        bridge.stop()


RATE = 50.0  # Hz, motor and sensor telemetry


def test_full_rate_telemetry_during_synchronized_moves() -> None:
    bridge = start_bridge("tele", "sim:tele", "--motor-rate", str(RATE), "--sensor-rate",
                          str(RATE), "--battery-rate", "0", "--link-rate", "0")
    samples: list[tuple[str, bytes]] = []
    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            fleet = Fleet(s, name="load")
            assert fleet.wait_alive(["tele"], timeout=30) == set()
            sub = s.declare_subscriber(  # a callback that only appends
                "nxt/tele/state/**", lambda x: samples.append((str(x.key_expr),
                                                               x.payload.to_bytes())))
            wait_for(lambda: len(samples) > 10, timeout=30)
            samples.clear()
            t0 = time.monotonic()
            results = [fleet.move(Move(move=[
                MoveTarget(brick="tele", port="A", degrees=(1 if i % 2 else -1) * 360, power=75),
                MoveTarget(brick="tele", port="B", degrees=180, power=50)], timeout=30))
                for i in range(5)]
            elapsed = time.monotonic() - t0
            sub.undeclare()
            fleet.close()
        assert bridge.stop() == 0
    finally:
        bridge.stop()
    assert all(r.ok for r in results), [r.error for r in results]
    stamps: dict[str, list[int]] = defaultdict(list)
    for key, payload in samples:
        stamps[key.removeprefix("nxt/tele/state/")].append(json.loads(payload)["t_ns"])
    expected = RATE * elapsed
    streams = [f"motor/{p}" for p in "ABC"] + [f"sensor/{p}" for p in "1234"]
    worst = {}
    for stream in streams:
        t = sorted(stamps[stream])
        worst[stream] = max((b - a for a, b in itertools.pairwise(t)), default=0) / 1e6
    print(f"5 moves in {elapsed:.1f} s; samples per stream (expected ~{expected:.0f}): "
          + ", ".join(f"{k} {len(stamps[k])} (max gap {worst[k]:.0f} ms)" for k in streams))
    for stream in streams:
        assert len(stamps[stream]) >= 0.5 * expected, (stream, len(stamps[stream]), expected)
        assert worst[stream] <= 10 * 1000 / RATE, (stream, worst[stream])


N_RELAYED = 1000
WINDOW = 4  # messages in flight end to end: no 5-deep box or inbox can overflow
LINK_FAULTS = 3


def test_relayed_messages_survive_the_source_link_dropping(tmp_path: Path) -> None:
    """The source brick (a `nxtfleet sim` process behind a pty) is killed and started
    again a few times while ~1000 messages flow source/10 -> target/0. A fresh brick has
    lost whatever it held, so the accounting is of what the source bridge published:
    all of it reaches the target's box 10 exactly once, in order."""
    link = str(tmp_path / "src.pty")
    sim = start_sim("src", "--pty", link)
    source = start_bridge("src", f"serial:{link}", *QUIET, "--drain-rate", "200")
    target = start_bridge("dst", "sim:dst", *QUIET, "--drain-rate", "200")
    published: list[bytes] = []
    got: list[bytes] = []
    flow = threading.Condition()

    def on(into: list[bytes]):
        def callback(sample: zenoh.Sample) -> None:  # Zenoh callback: append, notify
            with flow:
                into.append(sample.payload.to_bytes())
                flow.notify_all()
        return callback

    config = client_config(source.endpoint)
    config.insert_json5("connect/endpoints", json.dumps([source.endpoint, target.endpoint]))
    relay = None
    try:
        with zenoh.open(config) as s:
            for brick in ("src", "dst"):
                wait_for(lambda b=brick: alive(s, b), timeout=30)
                start_echo(s, brick)
            subs = [s.declare_subscriber("nxt/src/mailbox/10", on(published)),
                    s.declare_subscriber("nxt/dst/mailbox/10", on(got))]
            relay = RelayWorker(s, Relay(from_brick="src", from_box=10, to_brick="dst",
                                         to_box=0), timeout=GET_TIMEOUT)
            relay.start()
            written = lost = failed = 0  # lost: written to a brick that was then killed
            faults_at = {N_RELAYED * (k + 1) // (LINK_FAULTS + 1) for k in range(LINK_FAULTS)}
            t0 = time.monotonic()
            attempt = 0
            while written < N_RELAYED:
                with flow:  # at most WINDOW written and not yet at the target
                    room = written - lost + 1 - WINDOW  # got must reach this
                    assert flow.wait_for(lambda n=room: len(got) >= n, timeout=30), (
                        written, lost, len(published), len(got))
                ok, out = call(s, "src", "message_write",
                               {"inbox": 0, "message": f"m{attempt}", "reply": True},
                               timeout=GET_TIMEOUT)
                attempt += 1
                if not ok:
                    failed += 1
                    time.sleep(0.05)
                    continue
                written += 1
                if written in faults_at:  # messages still in the brick die with it
                    sim.proc.kill()
                    sim.proc.wait()
                    wait_for(lambda: not alive(s, "src"), timeout=30)
                    for _ in range(3):  # while the brick is gone: refused at once
                        ok, out = call(s, "src", "message_write",
                                       {"inbox": 0, "message": "never", "reply": True})
                        assert not ok and json.loads(out)["error"] == "link_down", out
                    sim = start_sim("src", "--pty", link)
                    wait_for(lambda: alive(s, "src"), timeout=30)
                    start_echo(s, "src")
                    with flow:
                        lost = written - len(published)
            with flow:  # all that was written and not lost comes out of the target
                assert flow.wait_for(lambda: len(got) >= written - lost, timeout=60), (
                    written, lost, len(published), len(got))
            time.sleep(0.5)  # nothing more is on its way
            elapsed = time.monotonic() - t0
            reconnects = info(s, "src")["link_stats"]["reconnects"]
            relay.stop()
            for sub in subs:
                sub.undeclare()
    finally:
        if relay is not None and relay.is_alive():
            relay.stop()
        for b in (source, target):
            b.stop()
        sim.stop()
    stats = relay.stats
    print(f"relay: {written} written ({failed} writes refused), {len(published)} published "
          f"by the source, {lost} lost in {LINK_FAULTS} killed bricks, "
          f"{len(got)} at the target in {elapsed:.1f} s; relay received {stats.received} "
          f"delivered {stats.delivered} overflow {stats.overflow} gaps {stats.gaps} errors "
          f"{stats.errors}; source reconnects {reconnects}")
    assert len(set(published)) == len(published) == written - lost  # each published once
    assert got == published  # every published message at the target, once, in order
    assert stats.received == stats.delivered == len(published)
    assert stats.gaps == 0 and stats.overflow == 0
    assert reconnects >= LINK_FAULTS
    assert len(published) >= N_RELAYED - LINK_FAULTS * WINDOW  # at most a window per fault


def start_echo(s: zenoh.Session, brick: str) -> None:
    """STARTPROGRAM echo.rxe, then wait until it runs (a fresh brick needs it again)."""
    ok, out = call(s, brick, "start_program", {"file_name": "echo.rxe"}, timeout=GET_TIMEOUT)
    assert ok, out
    wait_for(lambda: call(s, brick, "get_current_program_name", {}, timeout=GET_TIMEOUT)[0],
             timeout=30)
