"""Direct-command round trip through a real `nxtfleet bridge` and Zenoh, against the bare link.

For each kind of link, in one run and interleaved in chunks so that drift on the
host hits both sides alike:

- direct: the link used from this process (``nxtfleet.bridge.link.open_link``), the baseline;
- bridge: ``session.get("nxt/<brick>/@cmd/<command>", timeout=2)`` from a plain Zenoh
  session in this process to an ``nxtfleet bridge`` process on the same kind of link,
  telemetry off, so the link carries only the benchmark;
- bridge, raw: the same telegram through ``@cmd/raw`` (no JSON on either side);
- bridge, telemetry on: a second bridge with the default telemetry rates;
- sustained rate: commands/s with K client threads issuing gets back to back, against
  the bare link's commands/s.

Every link has its own simulated brick (latency profile off): ``sim:`` and ``usb:``
(simulated pyusb backend) live in the process that opens them; ``serial:`` (a pty with
Bluetooth framing) and ``tcp:`` (nxt-server) are served by ``nxtfleet sim`` processes.
Overhead is bridge minus direct; the targets are +0.3 ms median and +1 ms p99.

    python -m bench.latency [--n 2000] [--link sim|serial|tcp|usb ...] [--threads 1 4]
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Protocol

import zenoh

from bench.harness import Child, client_config, free_port
from bench.roundtrip import measure, percentile
from nxtfleet.bridge.contract import keys
from nxtfleet.bridge.link import open_link
from nxtfleet.bridge.protocol import encode_request

KINDS = ("sim", "serial", "tcp", "usb")
LABELS = {"sim": "sim:", "serial": "serial: (pty)", "tcp": "tcp:", "usb": "usb: (sim backend)"}
TARGET_MEDIAN_US, TARGET_P99_US = 300.0, 1000.0
GET_TIMEOUT = 2.0  # s, every get
START_TIMEOUT = 30.0  # s for a child process's ready line and the brick's liveliness
CHUNK = 100  # round trips per path before switching to the next one
QUIET = [arg for name in ("motor", "sensor", "battery", "link", "drain")
         for arg in (f"--{name}-rate", "0")]

Row = dict[str, Any]


class Transactor(Protocol):
    def transact(self, telegram: bytes) -> bytes | None: ...


class BridgedCommand:
    """A command behind a bridge, used as a link is: ``transact`` is one checked get."""

    def __init__(self, session: zenoh.Session, brick: str, command: str) -> None:
        self.session, self.key, self.raw = session, keys.cmd(brick, command), command == "raw"

    def transact(self, telegram: bytes) -> bytes:
        replies = list(self.session.get(self.key, payload=telegram if self.raw else None,
                                        timeout=GET_TIMEOUT))
        if len(replies) != 1 or replies[0].ok is None:
            got = [r.err.payload.to_string() if r.err is not None else "ok" for r in replies]
            raise RuntimeError(f"{self.key}: expected one ok reply, got {got}")
        return replies[0].ok.payload.to_bytes()


def link_urls(kind: str, tmp: Path, stack: contextlib.ExitStack,
              roles: list[str]) -> dict[str, str]:
    """A link URL per role, each to its own brick; sim processes for serial: and tcp:."""
    if kind == "sim":
        return {role: f"sim:sim-{role}" for role in roles}
    if kind == "usb":  # the simulated USB bus shows this process's sim bricks: other names
        return {role: f"usb:usb-{role}?backend=sim" for role in roles}
    tmp.mkdir(parents=True, exist_ok=True)
    urls = {}
    for role in roles:
        where = ["--pty", str(tmp / f"{role}.pty")] if kind == "serial" else [
            "--tcp", "127.0.0.1:0"]
        sim = stack.enter_context(Child("sim", "--name", f"{kind}-{role}", *where))
        lines = sim.expect("sim ")
        if kind == "serial":
            urls[role] = f"serial:{tmp / f'{role}.pty'}"
        else:
            urls[role] = "tcp:" + next(line.split(" ", 1)[1] for line in lines
                                       if line.startswith("tcp "))
    return urls


@contextlib.contextmanager
def bridged(brick: str, url: str, telemetry: bool) -> Iterator[zenoh.Session]:
    """An ``nxtfleet bridge`` process and a client session to it, once the brick is alive."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Child("bridge", "--brick", brick, "--link", url, "-l", endpoint,
               *([] if telemetry else QUIET)) as bridge:
        bridge.expect("bridge ")
        with zenoh.open(client_config(endpoint)) as session:
            deadline = time.monotonic() + START_TIMEOUT
            alive = keys.alive(brick, "brick")
            while not any(r.ok is not None
                          for r in session.liveliness().get(alive, timeout=1.0)):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{alive} not alive within {START_TIMEOUT:g} s")
                time.sleep(0.05)
            yield session


def interleaved(paths: dict[str, Transactor], telegram: bytes, n: int,
                warmup: int) -> dict[str, list[float]]:
    """``n`` round trips (µs) per path, taken in turns of CHUNK, after ``warmup`` each."""
    for target in paths.values():
        measure(target, telegram, 0, warmup)  # any Transactor, not only a Link
    samples: dict[str, list[float]] = {name: [] for name in paths}
    for start in range(0, n, CHUNK):
        for name, target in paths.items():
            samples[name] += measure(target, telegram, min(CHUNK, n - start), 0)
    return samples


def rate(target: Transactor, telegram: bytes, threads: int, seconds: float) -> float:
    """Commands/s with ``threads`` callers issuing ``telegram`` back to back for ``seconds``."""
    def caller(stop: float) -> tuple[int, float]:
        count = 0
        while time.perf_counter() < stop:
            target.transact(telegram)
            count += 1
        return count, time.perf_counter()

    with ThreadPoolExecutor(threads) as pool:
        t0 = time.perf_counter()
        done = [f.result() for f in [pool.submit(caller, t0 + seconds) for _ in range(threads)]]
    return sum(count for count, _ in done) / (max(end for _, end in done) - t0)


def latency_row(link: str, path: str, us: list[float], base: list[float] | None = None) -> Row:
    row: Row = {"kind": "latency", "link": link, "path": path, "n": len(us),
                "median_us": statistics.median(us), "p99_us": percentile(us, 99)}
    if base is not None:
        row["overhead_median_us"] = row["median_us"] - statistics.median(base)
        row["overhead_p99_us"] = row["p99_us"] - percentile(base, 99)
        row["ratio_median"] = row["median_us"] / statistics.median(base)
        row["target_met"] = (row["overhead_median_us"] <= TARGET_MEDIAN_US
                             and row["overhead_p99_us"] <= TARGET_P99_US)
    return row


def bench_link(kind: str, args: argparse.Namespace, telegram: bytes, tmp: Path) -> list[Row]:
    label = LABELS[kind]
    roles = ["direct", "quiet"] + (["busy"] if args.telemetry else [])
    with contextlib.ExitStack() as stack:
        urls = link_urls(kind, tmp, stack, roles)
        direct = stack.enter_context(open_link(urls["direct"], timeout=GET_TIMEOUT))
        brick = f"bench-{kind}-quiet"
        with bridged(brick, urls["quiet"], telemetry=False) as session:
            paths: dict[str, Transactor] = {
                "direct": direct, "bridge": BridgedCommand(session, brick, args.command),
                "bridge, raw": BridgedCommand(session, brick, "raw")}
            us = interleaved(paths, telegram, args.n, args.warmup)
            rates = [("direct", 1, rate(direct, telegram, 1, args.seconds))]
            rates += [("bridge", k, rate(paths["bridge"], telegram, k, args.seconds))
                      for k in args.threads]
        if args.telemetry:
            brick = f"bench-{kind}-busy"
            with bridged(brick, urls["busy"], telemetry=True) as session:
                busy = interleaved({"direct": direct, "bridge, telemetry on":
                                    BridgedCommand(session, brick, args.command)},
                                   telegram, args.n, args.warmup)
            us["direct"] += busy["direct"]  # one baseline, interleaved with both passes
            us["bridge, telemetry on"] = busy["bridge, telemetry on"]
    rows = [latency_row(label, "direct", us["direct"])]
    rows += [latency_row(label, path, samples, us["direct"])
             for path, samples in us.items() if path != "direct"]
    base = rates[0][2]
    rows += [{"kind": "rate", "link": label, "path": f"{path}, {k} thread{'s' * (k > 1)}",
              "threads": k, "cmds_per_s": cps, "ratio": cps / base} for path, k, cps in rates]
    return rows


def report(rows: list[Row], args: argparse.Namespace, telegram: bytes) -> None:
    print(f"round trip of {args.command} (0x{telegram[1]:02X}), latency profile off, "
          f"n={args.n} per path (direct: {args.n} per pass, pooled), interleaved in turns of "
          f"{CHUNK}; targets: overhead <= +{TARGET_MEDIAN_US:g}us median, "
          f"<= +{TARGET_P99_US:g}us p99")
    print(f"{'link':19s} {'path':21s} {'median':>9s} {'p99':>9s} {'+median':>9s} {'+p99':>9s} "
          f"{'ratio':>6s}  target")
    for r in (r for r in rows if r["kind"] == "latency"):
        line = f"{r['link']:19s} {r['path']:21s} {r['median_us']:7.1f}us {r['p99_us']:7.1f}us"
        if "target_met" in r:
            line += (f" {r['overhead_median_us']:+7.1f}us {r['overhead_p99_us']:+7.1f}us "
                     f"{r['ratio_median']:5.1f}x  {'met' if r['target_met'] else 'MISSED'}")
        print(line)
    print(f"\nsustained rate, {args.seconds:g} s per figure, gets back to back "
          f"(ratio: against the bare link)")
    print(f"{'link':19s} {'path':21s} {'cmds/s':>9s} {'ratio':>6s}")
    for r in (r for r in rows if r["kind"] == "rate"):
        print(f"{r['link']:19s} {r['path']:21s} {r['cmds_per_s']:9.0f} {r['ratio']:5.2f}x")


def main(argv: list[str] | None = None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2000, help="round trips per path")
    parser.add_argument("--warmup", type=int, default=200, help="round trips first, per path")
    parser.add_argument("--link", action="append", choices=KINDS,
                        help="link kind (repeatable; default: all of " + ", ".join(KINDS) + ")")
    parser.add_argument("--command", default="get_battery_level",
                        help="a direct command without request fields")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 4], metavar="K",
                        help="client threads for the sustained rate (default 1 4)")
    parser.add_argument("--seconds", type=float, default=3.0,
                        help="duration of each sustained-rate figure")
    parser.add_argument("--no-telemetry", dest="telemetry", action="store_false",
                        help="skip the pass with a bridge at its default telemetry rates")
    args = parser.parse_args(argv)
    telegram = encode_request(args.command, reply=True)
    zenoh.init_log_from_env_or("error")
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind in args.link or KINDS:
            print(f"bench.latency: {LABELS[kind]} ...", file=sys.stderr, flush=True)
            rows += bench_link(kind, args, telegram, Path(tmp) / kind)
    report(rows, args, telegram)
    return rows


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # unwind: children stopped
    main()
