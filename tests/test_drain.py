"""The mailbox drain reads the response boxes a program uses every sweep and the quiet
ones in turn (bridge/service/drain.py), and loses nothing a program posts: checked
against what the simulated brick's journal says reached its firmware."""

from __future__ import annotations

import collections
import threading
import time
from pathlib import Path

import zenoh
from helpers import call, client_config, start_bridge, wait_for

from nxtfleet.bridge.protocol.codec import command
from nxtfleet.bridge.service.drain import COLD_PER_SWEEP

READ = command("message_read").opcode
OFF = ("--motor-rate", "0", "--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0")


def reads(journal: Path, since_ns: int) -> collections.Counter[int]:
    """MESSAGEREADs that reached the firmware since ``since_ns``, per remote box."""
    counts: collections.Counter[int] = collections.Counter()
    for line in journal.read_text().splitlines():
        t, telegram = line.split()
        data = bytes.fromhex(telegram)
        if int(t) >= since_ns and data[1] == READ:
            counts[data[2]] += 1
    return counts


def test_a_busy_box_is_read_every_sweep_the_quiet_ones_in_turn_and_nothing_is_lost(
        tmp_path: Path) -> None:
    journal = tmp_path / "journal"
    bridge = start_bridge("drn", f"sim:drn?journal={journal}", *OFF, "--drain-rate", "20")
    got: dict[int, list[bytes]] = collections.defaultdict(list)
    lock = threading.Lock()

    def on_message(sample: zenoh.Sample) -> None:
        with lock:
            got[int(str(sample.key_expr).rsplit("/", 1)[1])].append(sample.payload.to_bytes())

    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            sub = s.declare_subscriber("nxt/drn/mailbox/*", on_message)
            wait_for(lambda: call(s, "drn", "start_program", {"file_name": "echo.rxe"})[0],
                     timeout=20)
            wait_for(lambda: sum(reads(journal, 0).values()) >= 10)  # the drain runs
            mark = time.time_ns()
            sent = [f"m{i}".encode() for i in range(30)]
            for m in sent:  # echo.rxe: inbox 3 -> response box 13, a message every 40 ms
                assert call(s, "drn", "message_write", {"inbox": 3, "message": m.decode(),
                                                        "reply": True})[0]
                time.sleep(0.04)
            wait_for(lambda: len(got[13]) == len(sent), timeout=10)
            counted = reads(journal, mark)
            # a burst of five into a box that was quiet all along: all five arrive
            burst = [f"b{i}".encode() for i in range(5)]
            for m in burst:
                assert call(s, "drn", "message_write", {"inbox": 7, "message": m.decode(),
                                                        "reply": True})[0]
            wait_for(lambda: len(got[17]) == len(burst), timeout=10)
            sub.undeclare()
    finally:
        bridge.stop()
    quiet = [counted[b] for b in range(10, 20) if b != 13]
    print(f"reads per box while box 13 was busy: {dict(sorted(counted.items()))}")
    assert got[13] == sent  # in order, each once
    assert got[17] == burst
    assert min(quiet) >= 1  # every box is still read
    # box 13 every sweep, each quiet box about one in (9 / COLD_PER_SWEEP) sweeps
    assert counted[13] >= 2 * max(quiet), counted
    assert sum(quiet) <= COLD_PER_SWEEP * counted[13] + 9, counted
