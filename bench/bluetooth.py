"""A user's query on a Bluetooth brick with telemetry on, against the same query on an idle link.

Two ``nxtfleet bridge`` processes, each on its own simulated brick with the Bluetooth
latency profile (``sim:NAME?profile=bluetooth``: ~30 ms per direction switch, so ~60 ms
an exchange): one with telemetry off (the baseline), one at the default telemetry rates
(every port, as a bare bridge; ``--motors``/``--sensors`` narrow it as a fleet file
does). One client session asks both for ``get_battery_level``, in turns of CHUNK so that
drift on the host hits both alike, in two patterns:

- back to back: the next query as soon as the reply is in (a script in a tight loop);
- spaced: a random pause of 20..200 ms between queries (a person, or a slower loop).

Reported per pattern: median, mean and p90 of both, and busy / idle. Then the telemetry
rates of the busy bridge as ``state/link`` gives them: configured, the target the
link's budget allows, and achieved (samples per port per second over the bridge's own
window), with the budget's share and use.

    python -m bench.bluetooth [--n 200] [--motors A,B,C] [--sensors 1,2,3,4]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import random
import statistics
import sys
import time
from collections.abc import Iterator

import zenoh

from bench.latency import QUIET, START_TIMEOUT, BridgedCommand, Child, client_config, free_port
from bench.roundtrip import percentile
from nxtfleet.bridge.contract import keys
from nxtfleet.bridge.protocol import encode_request

CHUNK = 20
PATTERNS = {"back to back": (0.0, 0.0), "spaced": (0.02, 0.2)}  # pause between queries, s
TARGET_RATIO = 1.3


@contextlib.contextmanager
def bridges(args: argparse.Namespace) -> Iterator[tuple[zenoh.Session, str, str]]:
    """The idle and the busy bridge, and one session to both once both bricks are alive."""
    endpoints = {role: f"tcp/127.0.0.1:{free_port()}" for role in ("idle", "busy")}
    busy_args = ["--motors", args.motors, "--sensors", args.sensors]
    with contextlib.ExitStack() as stack:
        for role, extra in (("idle", QUIET), ("busy", busy_args)):
            brick = f"bt-{role}"
            child = stack.enter_context(Child(
                "bridge", "--brick", brick, "--link", f"sim:{brick}?profile=bluetooth&seed=1",
                "-l", endpoints[role], *extra))
            child.expect("bridge ")
        config = client_config(endpoints["idle"])
        config.insert_json5("connect/endpoints", json.dumps(list(endpoints.values())))
        with zenoh.open(config) as session:
            for brick in ("bt-idle", "bt-busy"):
                deadline = time.monotonic() + START_TIMEOUT
                while not any(r.ok is not None for r in session.liveliness().get(
                        keys.alive(brick, "brick"), timeout=1.0)):
                    if time.monotonic() > deadline:
                        raise SystemExit(f"bench.bluetooth: {brick} not alive")
                    time.sleep(0.05)
            yield session, "bt-idle", "bt-busy"


def queries(session: zenoh.Session, n: int, pause: tuple[float, float],
            rng: random.Random) -> dict[str, list[float]]:
    """``n`` round trips (ms) per bridge, interleaved in turns of CHUNK."""
    telegram = encode_request("get_battery_level")
    paths = {"idle": BridgedCommand(session, "bt-idle", "get_battery_level"),
             "busy": BridgedCommand(session, "bt-busy", "get_battery_level")}
    out: dict[str, list[float]] = {name: [] for name in paths}
    for _ in range(0, n, CHUNK):
        for name, path in paths.items():
            for _ in range(CHUNK):
                if pause[1]:
                    time.sleep(rng.uniform(*pause))
                t0 = time.perf_counter()
                path.transact(telegram)
                out[name].append((time.perf_counter() - t0) * 1e3)
    return out


def link_state(session: zenoh.Session, brick: str) -> dict:
    """The next ``state/link`` the bridge publishes."""
    sub = session.declare_subscriber(keys.link(brick), zenoh.handlers.FifoChannel(4))
    try:
        sample = sub.handler.recv()
    finally:
        sub.undeclare()
    return json.loads(sample.payload.to_bytes())


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200, help="queries per bridge and pattern")
    parser.add_argument("--motors", default="A,B,C", help="the busy bridge's motor ports")
    parser.add_argument("--sensors", default="1,2,3,4", help="the busy bridge's sensor ports")
    parser.add_argument("--settle", type=float, default=8.0,
                        help="seconds of telemetry before measuring (the budget settles)")
    args = parser.parse_args(argv)
    zenoh.init_log_from_env_or("error")
    rng = random.Random(1)
    rows = {}
    with bridges(args) as (session, _, busy):
        time.sleep(args.settle)
        for name, pause in PATTERNS.items():
            print(f"bench.bluetooth: {name} ...", file=sys.stderr, flush=True)
            rows[name] = queries(session, args.n, pause, rng)
        state = link_state(session, busy)
    print(f"get_battery_level on simulated Bluetooth links (profile bluetooth), n={args.n} per "
          f"bridge and pattern, interleaved in turns of {CHUNK}; the busy bridge samples "
          f"motors {args.motors}, sensors {args.sensors} at the default rates")
    print(f"{'pattern':13s} {'link':10s} {'median':>8s} {'mean':>8s} {'p90':>8s}  "
          f"{'busy/idle median':>16s} {'mean':>6s}")
    for name, ms in rows.items():
        for role in ("idle", "busy"):
            v = ms[role]
            line = (f"{name:13s} {role + (' (telemetry)' if role == 'busy' else ''):10s} "
                    f"{statistics.median(v):6.1f}ms {statistics.mean(v):6.1f}ms "
                    f"{percentile(v, 90):6.1f}ms")
            if role == "busy":
                idle = ms["idle"]
                median = statistics.median(v) / statistics.median(idle)
                mean = statistics.mean(v) / statistics.mean(idle)
                line += (f"  {median:15.2f}x {mean:5.2f}x  "
                         f"{'met' if median <= TARGET_RATIO else 'MISSED'}")
            print(line)
    budget = state.get("budget", {})
    print(f"\ntelemetry of the busy bridge (state/link): budget share {budget.get('share')}, "
          f"used {budget.get('used')}, drain and keep-alives {budget.get('other')}; "
          f"link rtt median {state.get('rtt_ms_median')} ms")
    print(f"{'stream':8s} {'configured':>11s} {'target':>9s} {'achieved':>9s}")
    for name, r in state.get("rates", {}).items():
        achieved = "-" if r["achieved"] is None else f"{r['achieved']:.2f}"
        print(f"{name:8s} {r['configured']:9.2f}Hz {r['target']:7.2f}Hz {achieved:>7s}Hz")
    return {"rows": rows, "state": state}


if __name__ == "__main__":
    main()
