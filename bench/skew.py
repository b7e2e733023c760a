"""Start skew of a synchronized move across N bricks, against sending one by one.

N bridge processes, each on a simulated brick with a latency profile (usb and
bluetooth alternating), each brick writing the instant every telegram reached
its firmware to a journal. Per N, side by side in one run:

- sync: ``Fleet.move`` — one armed deadline, each bridge compensating its link;
- one by one: the same SETOUTPUTSTATE sent to each brick in turn as fast as
  the client can (no-reply), the way a script without sync would.

The figure is the spread of the firmware arrival instants (max - min) of each
move's first telegram on every brick: median and worst over the trials.

    python -m bench.skew [--sizes 2,4,8] [--trials 10]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import tempfile
import time
from pathlib import Path

import zenoh

from nxtfleet.bridge.sim.brick import read_journal
from nxtfleet.orchestrator.config import Move, MoveTarget
from nxtfleet.orchestrator.fleet import Fleet

from .harness import Child, client_config, free_port

QUIET = ("--motor-rate", "0", "--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0",
         "--drain-rate", "0")
RUN = dict(port="A", power=30, mode=["MOTORON", "REGULATED"], regulation_mode="MOTOR_SPEED",
           run_state="RUNNING", tacho_limit=30)


def spreads(journals: list[Path], marks: list[int]) -> list[float]:
    """Spread in ms of the first SETOUTPUTSTATE after each mark, across bricks."""
    arrivals = [read_journal(str(j), "set_output_state") for j in journals]
    out = []
    for mark in marks:
        firsts = [next(t for t in times if t >= mark) for times in arrivals]
        out.append((max(firsts) - min(firsts)) / 1e6)
    return out


def measure(n: int, trials: int, tmp: Path) -> dict[str, float]:
    names = [f"k{n}x{i}" for i in range(n)]
    journals = [tmp / f"{name}.journal" for name in names]
    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in names]
    with contextlib.ExitStack() as stack:
        for i, (name, journal, endpoint) in enumerate(zip(names, journals, endpoints,
                                                          strict=True)):
            profile = "usb" if i % 2 else "bluetooth"
            bridge = stack.enter_context(Child(
                "bridge", "--brick", name, "--link",
                f"sim:{name}?profile={profile}&seed={i}&journal={journal}", "-l", endpoint,
                *QUIET))
            bridge.expect("bridge ")
        config = client_config(endpoints[0])
        config.insert_json5("connect/endpoints", json.dumps(endpoints))
        with zenoh.open(config) as session:
            fleet = Fleet(session, name="bench")
            if fleet.wait_alive(names, timeout=60):
                raise SystemExit("bench.skew: bricks did not come up")
            for name in names:  # a few round trips: each bridge's latency figure
                for _ in range(3):
                    fleet[name].get_battery_level()
            move = Move(move=[MoveTarget(brick=name, port="A", degrees=30, power=30)
                              for name in names], finish="coast")
            sync_marks, serial_marks = [], []
            for _ in range(trials):
                sync_marks.append(time.time_ns())
                result = fleet.move(move)
                if not result.ok:
                    raise SystemExit(f"bench.skew: move failed: {result.error}")
                serial_marks.append(time.time_ns())
                for name in names:
                    fleet[name].set_output_state(**RUN, reply=False)
                time.sleep(0.3)
            fleet.close()
    sync, serial = spreads(journals, sync_marks), spreads(journals, serial_marks)
    return {"n": n, "sync_median": statistics.median(sync), "sync_max": max(sync),
            "serial_median": statistics.median(serial), "serial_max": max(serial)}


def main(argv: list[str] | None = None) -> list[dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="2,4,8", help="fleet sizes (default 2,4,8)")
    parser.add_argument("--trials", type=int, default=10, help="moves per size")
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(s) for s in args.sizes.split(",")):
            rows.append(measure(n, args.trials, Path(tmp)))
    print(f"start spread at the firmware (sim journals), usb/bluetooth profiles alternating, "
          f"{args.trials} moves per size")
    print(f"{'bricks':>6s} {'sync median':>12s} {'sync max':>10s} {'one by one median':>18s} "
          f"{'one by one max':>15s} {'ratio':>7s}")
    for r in rows:
        ratio = r["serial_median"] / r["sync_median"] if r["sync_median"] else float("inf")
        print(f"{r['n']:6d} {r['sync_median']:9.3f} ms {r['sync_max']:7.3f} ms "
              f"{r['serial_median']:15.3f} ms {r['serial_max']:12.3f} ms {ratio:6.1f}x")
    return rows


if __name__ == "__main__":
    main()
