"""Synchronized moves of 3 bricks while three CPU-bound processes load the 2-core machine.

Three ``nxtfleet bridge`` processes on simulated bricks (usb, bluetooth, usb: the default
fleet's profiles; ``--bricks N``: N, one in four bluetooth), telemetry at the default
rates, each brick journalling the instant every telegram reached its firmware. One client
session runs ``--moves`` moves of all of them (``Fleet.move``, default lead, max_late_ms 5
or ``--max-late``), one after another, in each condition:

- idle: nothing else of this bench running;
- loaded: three ``while True: pass`` processes;
- loaded, normal priority: the same, the bridges started without CAP_SYS_NICE
  (``setpriv --bounding-set -sys_nice``), so their firing thread cannot take SCHED_FIFO
  and only the earlier arming (bridge/service/timing.py) holds the moves.

Per condition: moves executed (the others refused by a bridge: which, how late), the
start skew at the firmware (spread across the 3 bricks of each move's first SETOUTPUTSTATE
arrival in the journals; median, p99, max), the latest brick's lateness against its fire
time (median, max), and what the bridges say their timed sends run at (``info``).

    python -m bench.busy [--moves 100] [--conditions idle,loaded,normal] [--max-late MS]
                         [--bricks N]
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

import zenoh

from nxtfleet.orchestrator.config import Move, MoveTarget
from nxtfleet.orchestrator.fleet import Fleet

from .harness import Child, client_config, cpu_hogs, free_port, nxtfleet_argv
from .skew import spreads

HOGS = 3
PROFILES = ("usb", "bluetooth", "usb", "usb")  # brick i's is PROFILES[i % 4]
NO_RT = ("setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice")


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def run(condition: str, moves: int, tmp: Path, max_late: float | None,
        bricks: int = 3) -> dict[str, object]:
    names = [f"busy{i}" for i in range(bricks)]
    profiles = [PROFILES[i % len(PROFILES)] for i in range(bricks)]
    journals = [tmp / f"{condition}-{n}.journal" for n in names]
    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in names]
    wrap = NO_RT if condition == "normal" else ()
    with contextlib.ExitStack() as stack:
        for name, profile, journal, endpoint in zip(names, profiles, journals, endpoints,
                                                    strict=True):
            argv = [*wrap, *nxtfleet_argv(
                "bridge", "--brick", name, "--link",
                f"sim:{name}?profile={profile}&journal={journal}", "-l", endpoint)]
            stack.enter_context(Child(argv=argv)).expect("bridge ")
        config = client_config(endpoints[0])
        config.insert_json5("connect/endpoints", json.dumps(endpoints))
        session = stack.enter_context(zenoh.open(config))
        fleet = Fleet(session, name="bench")
        stack.callback(fleet.close)
        if fleet.wait_alive(names, timeout=60):
            raise SystemExit("bench.busy: bricks did not come up")
        scheduling = {n: fleet[n].info().get("scheduling") for n in names}
        move = Move(move=[MoveTarget(brick=n, port="A", degrees=45, power=60) for n in names],
                    finish="coast", max_late_ms=max_late)
        if condition != "idle":
            stack.enter_context(cpu_hogs(HOGS))
        marks, late, refused = [], [], collections.Counter()
        for _ in range(moves):
            result = fleet.move(move)
            if result.ok:
                t_start = next(iter(result.starts.values()))["t_start_ns"]
                marks.append(t_start - 10**8)  # after the last move's telegrams, before this
                late.append(result.late_ms or 0.0)
            else:
                refused[(result.error or "?").split(":")[0]] += 1
                print(f"  {condition}: {result.error}", file=sys.stderr)
    skews = spreads(journals, marks)
    return {"condition": condition, "moves": moves, "ok": len(marks), "refused": refused,
            "skew": skews, "late": late, "scheduling": scheduling}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--moves", type=int, default=100)
    parser.add_argument("--conditions", default="idle,loaded,normal")
    parser.add_argument("--max-late", type=float, default=None, metavar="MS",
                        help="the moves' max_late_ms (default: the bridges', 5)")
    parser.add_argument("--bricks", type=int, default=3, help="bricks (one in four bluetooth)")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for condition in args.conditions.split(","):
            rows.append(run(condition, args.moves, Path(tmp), args.max_late, args.bricks))
    kinds = collections.Counter(PROFILES[i % len(PROFILES)] for i in range(args.bricks))
    mix = ", ".join(f"{n} {k}" for k, n in kinds.items())
    print(f"{args.bricks} bricks ({mix}), telemetry at default rates; {args.moves} moves "
          f"per condition, max_late_ms {args.max_late or 5:g}; loaded = {HOGS} CPU-bound "
          f"processes on this {len(os.sched_getaffinity(0))}-core machine")
    print(f"{'condition':10s} {'executed':>9s} {'skew median':>12s} {'p99':>9s} {'max':>9s} "
          f"{'late median':>12s} {'late max':>9s}  timed sends / refused by")
    for r in rows:
        skew, late = r["skew"], r["late"]
        sched = sorted(set(r["scheduling"].values()))
        print(f"{r['condition']:10s} {r['ok']:4d}/{r['moves']:<4d} "
              f"{statistics.median(skew):9.3f} ms {pct(skew, 0.99):6.3f} ms "
              f"{max(skew):6.3f} ms {statistics.median(late):9.3f} ms {max(late):6.3f} ms  "
              f"{'; '.join(sched)}" + (f" / {dict(r['refused'])}" if r["refused"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
