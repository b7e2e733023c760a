"""The soak: a small fleet under steady load while faults come and go, then the books.

Three bridge processes (link profiles none, usb and bluetooth; echo.rxe on each) serve
at once: a Fleet client runs synchronized moves in a loop, a relay carries a steady
message stream s1/10 -> s2/0, a Recorder writes everything to an .rrd, and a
background client issues user commands to every brick. Every FAULT_EVERY seconds a
fault, alternately: s1's brick (a `nxtfleet sim --pty` process) is killed and
started again (its link drops and comes back), or s3's bridge is killed -9 and
restarted as the supervisor would (same arguments, same endpoint).

At the end every command must be accounted for (answered: ok or a specific error;
none hung), every move ok or failed with a reason, every message the source bridge
published delivered exactly once in order, the recording complete and readable, and
every link fault seen as a reconnect. ``SOAK_SECONDS`` sets the length (default 120, as in CI).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
import zenoh
from helpers import BridgeProcess, SimProcess, client_config, start_bridge, start_sim, wait_for
from rerun.chunk import RrdReader

from nxtfleet.orchestrator.config import Move, MoveTarget, Relay
from nxtfleet.orchestrator.fleet import Fleet
from nxtfleet.orchestrator.recorder import Recorder
from nxtfleet.orchestrator.relay import RelayWorker

SOAK_S = float(os.environ.get("SOAK_SECONDS", "120"))
FAULT_EVERY = 20.0  # s between faults
FAULTS = max(1, int((SOAK_S - 10) // FAULT_EVERY))  # the last has 10 s to settle
TIMEOUT = 10.0  # s, every query of the soak
WINDOW = 4  # relayed messages in flight end to end: no 5-deep box or inbox overflows
BRICKS = ("s1", "s2", "s3")
QUERIES = (("get_battery_level", {}), ("get_output_state", {"port": "C"}),
           ("get_input_values", {"port": "S2"}), ("get_current_program_name", {}))


# SHORT_MOVES: a move reported ok must have moved every motor (at least half way). Before
# 7555bfe the barrier's motor poll retried a vanished bridge for 5 s, so a poll straddling
# s3's restart read the fresh brick's idle motor and the move came back ok having moved
# s3.A 0 of 90 degrees; the 1 s poll timeout is shorter than this restart (>= 1.3 s).


def ask(s: zenoh.Session, key: str, body: Any, timeout: float = TIMEOUT) -> tuple[str, bytes]:
    """One query, sorted by what came back: ("ok", payload), (error name, payload),
    ("no_route", b"") when Zenoh knew at once that no bridge serves the key (one was
    being restarted), ("hang", …) when nothing or only Zenoh's timeout came, or
    ("extra", …) for more than one reply."""
    t0 = time.monotonic()
    replies = list(s.get(key, payload=json.dumps(body), timeout=timeout))
    if len(replies) > 1:
        return "extra", b""
    if not replies:
        return ("no_route" if time.monotonic() - t0 < timeout / 2 else "hang"), b""
    if replies[0].ok is not None:
        return "ok", replies[0].ok.payload.to_bytes()
    raw = replies[0].err.payload.to_bytes()
    if raw == b"Timeout":
        return "hang", raw
    try:
        return str(json.loads(raw).get("error")), raw
    except ValueError:
        return "unparsed", raw


def alive(s: zenoh.Session, brick: str) -> bool:
    return any(r.ok is not None for r in s.liveliness().get(f"nxt/{brick}/@alive/brick",
                                                            timeout=1.0))


def start_echo(s: zenoh.Session, brick: str) -> None:
    """STARTPROGRAM echo.rxe until it runs (a fresh brick has no program)."""
    def runs() -> bool:
        if ask(s, f"nxt/{brick}/@cmd/get_current_program_name", {})[0] == "ok":
            return True
        ask(s, f"nxt/{brick}/@cmd/start_program", {"file_name": "echo.rxe"})
        return False
    wait_for(runs, timeout=60, step=0.2)


class Soak:
    """The fleet's processes and the books every worker keeps."""

    def __init__(self, tmp_path: Path) -> None:
        self.link = str(tmp_path / "s1.pty")
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.flow = threading.Condition(self.lock)
        self.commands: Counter[str] = Counter()  # background client: outcome -> count
        self.sent = 0
        self.moves: Counter[str] = Counter()  # "ok" or the first words of the error
        self.move_errors: list[str] = []
        self.writes: Counter[str] = Counter()  # relay stream writes: outcome -> count
        self.written = self.lost = 0  # lost: written into a brick that was then killed
        self.rebased = 0  # window waits that gave up on messages a fault took
        self.published: list[bytes] = []  # s1/mailbox/10: what the source bridge published
        self.got: list[bytes] = []  # s2/mailbox/10: what came out of the target (echo)
        self.faults: Counter[str] = Counter()
        self.fault_s: list[float] = []  # s from each fault to the brick serving again
        self.failures: list[str] = []  # exceptions in worker threads
        self.sim: SimProcess = start_sim("s1", "--pty", self.link)
        self.bridges: dict[str, BridgeProcess] = {}
        self.args = {"s1": (f"serial:{self.link}",), "s2": ("sim:s2?profile=usb",),
                     "s3": ("sim:s3?profile=bluetooth",)}
        for brick in BRICKS:
            self.bridges[brick] = start_bridge(brick, *self.args[brick])

    # -- workers (each in its own thread until ``stop``) ----------------------------------

    def worker(self, body) -> threading.Thread:
        def run() -> None:
            try:
                body()
            except BaseException as e:  # reported at the end, never silently lost
                self.failures.append(f"{body.__name__}: {e!r}")
                raise
        thread = threading.Thread(target=run, name=body.__name__, daemon=True)
        thread.start()
        return thread

    def background(self, s: zenoh.Session) -> None:
        i = 0
        while not self.stop.is_set():
            name, body = QUERIES[i % len(QUERIES)]
            brick = BRICKS[i // len(QUERIES) % len(BRICKS)]
            outcome, _ = ask(s, f"nxt/{brick}/@cmd/{name}", body)
            with self.lock:
                self.sent += 1
                self.commands[outcome] += 1
            i += 1
            self.stop.wait(0.02)

    def mover(self, fleet: Fleet) -> None:
        i = 0
        while not self.stop.is_set():
            sign = 1 if i % 2 else -1
            move = Move(move=[
                MoveTarget(brick="s1", port="A", degrees=sign * 180, power=75),
                MoveTarget(brick="s2", port="A", degrees=-sign * 180, power=75),
                MoveTarget(brick="s3", port="A", degrees=sign * 90, power=50)], timeout=20)
            result = fleet.move(move)
            short = [f"{t.brick}.{t.port} {result.tachos.get(f'{t.brick}.{t.port}')}"
                     for t in move.targets if result.ok and result.tachos.get(
                         f"{t.brick}.{t.port}", 0) * (1 if t.degrees > 0 else -1)
                     < abs(t.degrees) // 2]
            with self.lock:
                if short:  # "ok", yet a motor did not get there: SHORT_MOVES
                    self.moves["ok_short"] += 1
                    self.move_errors.append(f"reported ok, but moved only {', '.join(short)}")
                elif result.ok:
                    self.moves["ok"] += 1
                else:
                    assert result.error, result  # a failed move says why
                    self.moves[" ".join(result.error.split()[:3])] += 1
                    self.move_errors.append(result.error)
            i += 1
            self.stop.wait(0.1 if result.ok else 0.5)

    def in_flight(self) -> int:  # under self.lock
        return self.written - self.lost - len(self.got)

    def writer(self, s: zenoh.Session) -> None:
        """A steady stream into s1's inbox 0 (echo: -> box 10 -> relay -> s2)."""
        n = 0
        while not self.stop.is_set():
            with self.flow:
                if not self.flow.wait_for(lambda: self.in_flight() < WINDOW, timeout=10):
                    self.rebased += 1  # taken by a fault: stop waiting for them
                    self.lost = self.written - len(self.published)
            outcome, _ = ask(s, "nxt/s1/@cmd/message_write",
                             {"inbox": 0, "message": f"m{n}", "reply": True})
            n += 1
            with self.lock:
                self.writes[outcome] += 1
                if outcome == "ok":
                    self.written += 1
            self.stop.wait(0.02 if outcome == "ok" else 0.2)

    def collector(self, into: list[bytes]):
        def callback(sample: zenoh.Sample) -> None:  # Zenoh callback: append, notify
            with self.flow:
                into.append(sample.payload.to_bytes())
                self.flow.notify_all()
        return callback

    # -- faults --------------------------------------------------------------------------

    def drop_link(self, s: zenoh.Session) -> None:
        """s1's brick goes away (its sim process killed) and a fresh one comes back."""
        t0 = time.monotonic()
        self.sim.proc.kill()
        self.sim.proc.wait()
        wait_for(lambda: not alive(s, "s1"), timeout=30)
        time.sleep(1.0)  # down for a while: queries meanwhile fail fast with link_down
        self.sim = start_sim("s1", "--pty", self.link)
        wait_for(lambda: alive(s, "s1"), timeout=60)
        with self.flow:  # the old brick is gone with whatever it held; the new one has no
            self.lost = self.written - len(self.published)  # program yet: nothing written
        start_echo(s, "s1")
        self.faults["link_drop"] += 1
        self.fault_s.append(time.monotonic() - t0)

    def kill_bridge(self, s: zenoh.Session, brick: str = "s3") -> None:
        """kill -9 a bridge, then start it again as the supervisor would."""
        t0 = time.monotonic()
        old = self.bridges[brick]
        old.proc.kill()
        old.proc.communicate()
        wait_for(lambda: not alive(s, brick), timeout=30)
        time.sleep(0.5)  # the supervisor's first backoff
        self.bridges[brick] = start_bridge(brick, *self.args[brick], endpoint=old.endpoint)
        wait_for(lambda: alive(s, brick), timeout=60)
        start_echo(s, brick)
        self.faults["bridge_kill"] += 1
        self.fault_s.append(time.monotonic() - t0)

    def close(self) -> None:
        for b in self.bridges.values():
            b.stop()
        self.sim.stop()


@pytest.mark.soak
@pytest.mark.timeout(int(SOAK_S) + 300)
def test_soak_load_faults_and_accounting(tmp_path: Path) -> None:
    t_start = time.monotonic()
    soak = Soak(tmp_path)
    rrd = tmp_path / "soak.rrd"
    recorder = relay = None
    threads: list[threading.Thread] = []
    try:
        config = client_config(soak.bridges["s1"].endpoint)
        config.insert_json5("connect/endpoints",
                            json.dumps([b.endpoint for b in soak.bridges.values()]))
        with zenoh.open(config) as s:
            fleet = Fleet(s, name="soak")
            assert fleet.wait_alive(BRICKS, timeout=60) == set()
            for brick in BRICKS:
                start_echo(s, brick)
            recorder = Recorder(s, "soak", list(BRICKS), rrd)
            recorder.start()
            subs = [s.declare_subscriber("nxt/s1/mailbox/10", soak.collector(soak.published)),
                    s.declare_subscriber("nxt/s2/mailbox/10", soak.collector(soak.got))]
            relay = RelayWorker(s, Relay(from_brick="s1", from_box=10, to_brick="s2",
                                         to_box=0), timeout=TIMEOUT)
            relay.start()
            threads = [soak.worker(lambda: soak.background(s)),
                       soak.worker(lambda: soak.mover(fleet)),
                       soak.worker(lambda: soak.writer(s))]
            t0 = time.monotonic()
            for k in range(FAULTS):
                time.sleep(max(0.0, t0 + (k + 1) * FAULT_EVERY - time.monotonic()))
                if k % 2 == 0:
                    soak.drop_link(s)
                else:
                    soak.kill_bridge(s)
            time.sleep(max(0.0, t0 + SOAK_S - time.monotonic()))
            soak.stop.set()
            for thread in threads:
                thread.join(timeout=TIMEOUT * 4)
            run_s = time.monotonic() - t0
            with soak.flow:  # what is on its way still arrives
                soak.flow.wait_for(lambda: len(soak.got) >= max(
                    len(soak.published), soak.written - soak.lost), timeout=60)
            time.sleep(0.5)  # and nothing more is on its way
            links = {b: json.loads(ask(s, f"nxt/{b}/info", None)[1])["link_stats"]
                     for b in BRICKS}
            relay.stop()
            for sub in subs:
                sub.undeclare()
            time.sleep(1.0)  # the last samples reach the recorder
            recorder.stop()
            fleet.close()
        stats, rec = relay.stats, recorder.stats
        chunks = list(RrdReader(str(rrd)).stream())
        entities = {str(c.entity_path) for c in chunks}
        c = soak.commands
        answered = sum(c.values()) - c["hang"] - c["extra"]
        print(f"\nsoak {run_s:.0f} s (setup and books {time.monotonic() - t_start - run_s:.0f} s)"
              f": faults {dict(soak.faults)} (back in service after "
              f"{', '.join(f'{t:.1f}' for t in soak.fault_s)} s); "
              f"commands sent {soak.sent} answered {answered} {dict(c)}; "
              f"moves {sum(soak.moves.values())} {dict(soak.moves)}; "
              f"messages written {soak.written} {dict(soak.writes)}, published "
              f"{len(soak.published)}, lost in killed bricks {soak.written - len(soak.published)}"
              f", delivered {len(soak.got)}; relay received {stats.received} delivered "
              f"{stats.delivered} gaps {stats.gaps} overflow {stats.overflow} held "
              f"{stats.held} errors {stats.errors}; window rebased {soak.rebased}; recorder "
              f"received {rec.received} logged {rec.logged} dropped {rec.dropped} in "
              f"{rec.batches} batches, {len(chunks)} chunks / {len(entities)} entities read "
              f"back; reconnects {({b: links[b]['reconnects'] for b in BRICKS})}, "
              f"link errors {({b: links[b]['errors'] for b in BRICKS})}")
        for error in sorted(set(soak.move_errors)):
            print(f"  move failed: {error}")
    finally:
        soak.stop.set()
        if relay is not None and relay.is_alive():
            relay.stop()
        soak.close()
    assert not soak.failures, soak.failures
    assert all(not t.is_alive() for t in threads)
    assert sum(soak.faults.values()) == FAULTS
    # commands: every one answered, by an ok or a specific error; none hung or doubled
    assert soak.sent == sum(c.values()) == answered and c["ok"] > 0
    assert c["hang"] == c["extra"] == c["unparsed"] == 0
    assert not {"error", "internal_error", "None"} & set(c), c  # each error is specific
    # moves: ok, or failed with a reason (counted); some went through
    assert soak.moves["ok"] > 0
    assert sum(soak.moves.values()) == soak.moves["ok"] + len(soak.move_errors)
    assert soak.moves["ok_short"] == 0, soak.move_errors  # SHORT_MOVES
    # messages: all the source published reached the target once, in order
    assert len(set(soak.published)) == len(soak.published) > 0
    assert len(soak.published) >= soak.written - soak.lost  # lost only inside killed bricks
    assert soak.got == soak.published
    assert stats.received == stats.delivered == len(soak.published)
    assert stats.gaps == 0 and stats.overflow == 0
    assert soak.writes["hang"] == soak.writes["extra"] == 0
    # samples: recorded without loss, and the file reads back
    assert rec.logged > 0 and rec.dropped == 0
    assert chunks and {"/bricks/s1/mailbox/10", "/bricks/s2/mailbox/10"} <= entities
    # every link fault was seen as a reconnect
    assert links["s1"]["reconnects"] >= soak.faults["link_drop"]
