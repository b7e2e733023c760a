"""Telemetry throughput into Rerun: fleets of N bricks at 20 Hz per port, recorded to a file.

Every brick publishes its 3 motor ports (GETOUTPUTSTATE) and 4 sensor ports
(GETINPUTVALUES), each at ``--rate`` Hz: 7 x 20 = 140 samples/s per brick, 4,480
samples/s for 32 bricks. This process plays the orchestrator: a Zenoh session in
router mode and an ``orchestrator.recorder.Recorder`` writing to a FileSink in a
temp dir; nothing else runs in it during the measured window, so its CPU time
(``time.process_time``, every thread, Zenoh's included) is the recorder's cost.
Two load sources, side by side in one run:

- synthetic: one publisher process (``--publish N RATE ENDPOINT``) putting the exact
  keys and payloads a bridge does, on an exact schedule; it counts what it published;
- bridges: N ``nxtfleet bridge`` processes on ``sim:`` links, clients of the router,
  with a separate counting subscriber process (``--count ENDPOINT``) as the reference
  for what was published. They share this machine's cores with the recorder, so
  their achieved rate is measured and reported (Hz/port); sizes past the first one
  they cannot sustain are skipped.

Per size, over ``--seconds``: offered samples/s (published, sample time in the
window); recorded samples/s (rows in the .rrd, read back with ``rerun.chunk.RrdReader``,
wall_time in the window, tacho and sensor entities: one row per sample); dropped
(published minus recorded) and the recorder's own drop count; recorder CPU as a
fraction of one core; latency from sampling (``t_ns``) to the sink from
``recorder.stats.latency_ms``. Target: 32 bricks x 7 ports x 20 Hz with no drops and
under half a core.

    python -m bench.telemetry [--sizes 8,16,32] [--seconds 10] [--rate 20]
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from rerun.chunk import RrdReader

from bench.harness import Child, free_port, stop_all
from bench.roundtrip import percentile
from nxtfleet.bridge import zconf
from nxtfleet.bridge.contract import keys
from nxtfleet.bridge.protocol.jsonio import dumps
from nxtfleet.orchestrator.recorder import Recorder

PORTS = len(keys.MOTOR_KEYS) + len(keys.SENSOR_KEYS)
TARGET_BRICKS, TARGET_RATE, TARGET_CORE = 32, 20.0, 0.5
TARGET_LOAD = TARGET_BRICKS * PORTS * TARGET_RATE  # 4480 samples/s
SUSTAINED = 0.9  # bridges below this share of the nominal rate: larger sizes are skipped
COUNTER_CAPACITY = 1 << 21  # samples; drained at every count request
START_TIMEOUT = 90.0  # s for children's ready lines and the bricks' liveliness
STOP_TIMEOUT = 10.0
QUERY_TIMEOUT = 1.0
RECORDED = ("tacho", "sensor")  # exactly one row per motor / sensor sample

Row = dict[str, Any]


# -- child processes --------------------------------------------------------------------

def python(*args: str) -> list[str]:
    return [sys.executable, "-m", *args]


def spawn(argv: list[str], stdin: bool = False) -> Child:
    """In a session of its own: a Ctrl-C reaches the bench, which stops us in order."""
    return Child(argv=argv, stdin=stdin, own_session=True)


# -- the synthetic publisher and the counting subscriber (child processes) --------------

def motor_state(port: int, i: int) -> dict[str, Any]:
    tacho = (i * 18) % 100_000  # 360 deg/s at 20 Hz
    return {"port": port, "power": 75, "mode": 7, "regulation_mode": 1, "turn_ratio": 0,
            "run_state": 0x20, "tacho_limit": 0, "tacho_count": tacho,
            "block_tacho_count": tacho, "rotation_count": tacho}


def sensor_values(port: int, i: int) -> dict[str, Any]:
    raw = 300 + (i * 7 + port * 100) % 700
    return {"port": port, "valid": True, "calibrated": False, "sensor_type": 0x05,
            "sensor_mode": 0x80, "raw_value": raw, "normalized_value": raw,
            "scaled_value": raw * 100 // 1023, "calibrated_value": raw}


def count_in(times: list[int], t0: int, t1: int) -> int:
    a = np.fromiter(times, dtype=np.int64, count=len(times))
    return int(((a >= t0) & (a < t1)).sum())


def publish(n: int, rate: float, endpoint: str) -> None:
    """Bricks s0..s<n-1>, each 7 ports at ``rate`` Hz, bricks evenly phased; stdin answers
    ``count T0 T1`` with how many samples had t_ns in [T0, T1). EOF or SIGTERM stops."""
    stop = threading.Event()
    times: list[int] = []
    with zenoh.open(zconf.make_config("client", connect=[endpoint])) as session:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        json_enc = zenoh.Encoding.APPLICATION_JSON
        bricks = []
        for b in range(n):
            brick = f"s{b}"
            motors = [(k, session.declare_publisher(keys.motor(brick, p), encoding=json_enc))
                      for k, p in enumerate(keys.MOTOR_KEYS)]
            sensors = [(k, session.declare_publisher(keys.sensor(brick, p), encoding=json_enc))
                       for k, p in enumerate(keys.SENSOR_KEYS)]
            bricks.append((motors, sensors))

        def answer() -> None:
            for line in sys.stdin:
                _, t0, t1 = line.split()
                got = count_in(times[:], int(t0), int(t1))  # evenly spread over the keys
                print(json.dumps({"n": got, "keys": n * PORTS, "min_key": got // (n * PORTS)}),
                      flush=True)
            stop.set()

        threading.Thread(target=answer, daemon=True).start()
        print(f"publishing {n} bricks x {PORTS} ports at {rate:g} Hz", flush=True)
        slot = 1.0 / (rate * n)  # one brick's 7 samples per slot, like a bridge's tick
        start = time.monotonic()
        k = 0
        while not stop.is_set():
            delay = start + k * slot - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            i, b = divmod(k, n)
            motors, sensors = bricks[b]
            for port, pub in motors:
                t = time.time_ns()
                pub.put(dumps({**motor_state(port, i), "t_ns": t}))
                times.append(t)
            for port, pub in sensors:
                t = time.time_ns()
                pub.put(dumps({**sensor_values(port, i), "t_ns": t}))
                times.append(t)
            k += 1


def count(endpoint: str) -> None:
    """Subscribe ``nxt/*/state/**`` and count: stdin ``count T0 T1`` -> samples per key
    whose t_ns is in [T0, T1). Samples wait in a Zenoh channel (no Python, no GIL on
    Zenoh's threads) until a request drains it."""
    times: dict[str, list[int]] = collections.defaultdict(list)
    with zenoh.open(zconf.make_config("client", connect=[endpoint])) as session:
        sub = session.declare_subscriber(f"{keys.ROOT}/*/state/**",
                                         zenoh.handlers.FifoChannel(COUNTER_CAPACITY))
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
        print("counting", flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            for line in sys.stdin:
                t0, t1 = (int(x) for x in line.split()[1:])
                while (sample := sub.try_recv()) is not None:
                    times[str(sample.key_expr)].append(json.loads(sample.payload.to_bytes())
                                                       ["t_ns"])
                per_key = [count_in(ts, t0, t1) for ts in times.values()]
                print(json.dumps({"n": sum(per_key), "keys": sum(1 for k in per_key if k),
                                  "min_key": min((k for k in per_key if k), default=0)}),
                      flush=True)
        sub.undeclare()


# -- one measurement ------------------------------------------------------------------

def recorded_rows(path: Path, t0: int, t1: int) -> dict[str, int]:
    """Rows per tacho/sensor entity of the recording whose wall_time is in [t0, t1)."""
    rows: dict[str, int] = collections.defaultdict(int)
    for chunk in RrdReader(str(path)).stream():
        entity = str(chunk.entity_path)
        parts = entity.strip("/").split("/")  # bricks/<b>/<what>/<port>
        if chunk.is_static or len(parts) != 4 or parts[2] not in RECORDED:
            continue
        rb = chunk.to_record_batch()
        t = rb.column("wall_time").to_numpy().astype("datetime64[ns]").astype(np.int64)
        rows[entity] += int(((t >= t0) & (t < t1)).sum())
    return rows


def wait_alive(session: zenoh.Session, names: list[str], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    want = {keys.alive(b, "brick") for b in names}
    seen: set[str] = set()
    while time.monotonic() < deadline:
        replies = session.liveliness().get(keys.alive("*", "brick"), timeout=QUERY_TIMEOUT)
        seen = {str(r.ok.key_expr) for r in replies if r.ok is not None}
        if want <= seen:
            return
        time.sleep(0.2)
    raise RuntimeError(f"bench.telemetry: bricks not alive after {timeout:g} s: "
                       f"{', '.join(sorted(want - seen))}")


class Load:
    """One source's load on the router at ``endpoint``, resized for each fleet size.

    synthetic: a fresh publisher process per size, which counts what it published;
    bridges: bridges k0..k<n-1> added as the size grows (started once, so a size
    reuses the smaller size's bridges), and one counting subscriber process.
    """

    def __init__(self, source: str, rate: float, endpoint: str, session: zenoh.Session) -> None:
        self.source, self.rate, self.endpoint, self.session = source, rate, endpoint, session
        self.publisher: Child | None = None
        self.counter: Child | None = None
        self.bridges: list[Child] = []

    def resize(self, n: int) -> Child:
        """Start what size ``n`` needs, wait until it publishes; the child to ask for counts."""
        deadline = time.monotonic() + START_TIMEOUT
        if self.source == "synthetic":
            if self.publisher is not None:
                stop_all([self.publisher])
            self.publisher = spawn(python("bench.telemetry", "--publish", str(n),
                                          str(self.rate), self.endpoint), stdin=True)
            self.publisher.line(START_TIMEOUT)
            return self.publisher
        if self.counter is None:
            self.counter = spawn(python("bench.telemetry", "--count", self.endpoint), stdin=True)
            self.counter.line(START_TIMEOUT)
        if n < len(self.bridges):
            stop_all(self.bridges[n:])
            del self.bridges[n:]
        new = [spawn(python("nxtfleet", "bridge", "--brick", b, "--link", f"sim:{b}",
                            "-m", "client", "-e", self.endpoint,
                            "--motor-rate", str(self.rate), "--sensor-rate", str(self.rate),
                            "--battery-rate", "0", "--link-rate", "0", "--drain-rate", "0",
                            "--on-exit", "leave", "--exit-with-parent"))
               for b in names("bridges", n)[len(self.bridges):]]
        self.bridges += new
        for child in new:  # each bridge's "bridge ..." line
            child.line(max(0.1, deadline - time.monotonic()))
        wait_alive(self.session, names("bridges", n), max(1.0, deadline - time.monotonic()))
        return self.counter

    def close(self) -> None:
        stop_all([c for c in (self.publisher, self.counter, *self.bridges) if c is not None])


def names(source: str, n: int) -> list[str]:
    return [f"{'s' if source == 'synthetic' else 'k'}{i}" for i in range(n)]


def host_cpu() -> tuple[int, int]:
    """(busy, total) jiffies of the whole machine, from /proc/stat (zeros elsewhere)."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


def measure(session: zenoh.Session, reference: Child, source: str, n: int,
            args: argparse.Namespace, path: Path) -> Row:
    """One window at size ``n``: a fresh Recorder on ``session`` writing ``path``."""
    recorder = Recorder(session, "bench", names(source, n), path, period=args.period)
    recorder.start()
    try:
        deadline = time.monotonic() + START_TIMEOUT
        while recorder.stats.received == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(args.warmup)
        # the window: this thread only sleeps; the recorder's flusher and Zenoh run
        recorder.stats.latency_ms = collections.deque()  # every sample, not the last 10,000
        host0 = host_cpu()
        t0, cpu0 = time.time_ns(), time.process_time()
        time.sleep(args.seconds)
        t1, cpu1 = time.time_ns(), time.process_time()
        host1 = host_cpu()
        latencies = list(recorder.stats.latency_ms)
        time.sleep(args.period + 1.0)  # the window's last samples reach the file
        published = reference.ask(f"count {t0} {t1}")
    finally:
        recorder.stop()
    rows = recorded_rows(path, t0, t1)
    span = (t1 - t0) / 1e9
    recorded = sum(rows.values())
    offered = published["n"] / span
    dropped = published["n"] - recorded
    cpu = (cpu1 - cpu0) / span
    busy, total = host1[0] - host0[0], host1[1] - host0[1]
    ok = dropped <= 0 and recorder.stats.dropped == 0 and cpu < TARGET_CORE
    return {"source": source, "bricks": n, "rate_hz": args.rate,
            "hz_per_port": offered / (n * PORTS),
            "min_hz_per_port": published["min_key"] / span,
            "offered_per_s": offered, "recorded_per_s": recorded / span,
            "published": published["n"], "recorded": recorded, "entities": len(rows),
            "dropped": dropped, "recorder_dropped": recorder.stats.dropped, "cpu_core": cpu,
            "host_busy_cores": (os.cpu_count() or 1) * busy / total if total else float("nan"),
            "latency_median_ms": percentile(latencies, 50) if latencies else float("nan"),
            "latency_p99_ms": percentile(latencies, 99) if latencies else float("nan"),
            "target_met": ok if offered >= 0.98 * TARGET_LOAD else None}


def run(source: str, sizes: list[int], args: argparse.Namespace, tmp: Path,
        rows: list[Row], skipped: list[tuple[str, int]]) -> None:
    """Every size of one source on one router session; rows appended as they come."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zconf.make_config("router", listen=[endpoint])) as session:
        load = Load(source, args.rate, endpoint, session)
        try:
            for n in sizes:
                last = rows[-1] if rows and rows[-1]["source"] == source else None
                if source == "bridges" and last and last["hz_per_port"] < SUSTAINED * args.rate:
                    skipped.append((source, n))
                    continue
                reference = load.resize(n)
                rows.append(measure(session, reference, source, n, args,
                                    tmp / f"{source}-{n}.rrd"))
        finally:
            load.close()


# -- the table --------------------------------------------------------------------------

def print_table(rows: list[Row], args: argparse.Namespace,
                skipped: list[tuple[str, int]]) -> None:
    print(f"telemetry into Rerun (FileSink), {PORTS} ports per brick at {args.rate:g} Hz, "
          f"{args.seconds:g} s window per size, recorder period {args.period:g} s, "
          f"{os.cpu_count()} CPUs")
    print(f"{'source':10s} {'bricks':>6s} {'Hz/port':>8s} {'offered/s':>10s} "
          f"{'recorded/s':>11s} {'dropped':>8s} {'rec.drop':>8s} {'rec CPU':>8s} "
          f"{'host':>5s} {'lat med':>9s} {'lat p99':>9s} {'target':>7s}")
    for r in rows:
        target = {None: "-", True: "yes", False: "NO"}[r["target_met"]]
        print(f"{r['source']:10s} {r['bricks']:6d} {r['hz_per_port']:8.1f} "
              f"{r['offered_per_s']:10.0f} {r['recorded_per_s']:11.0f} {r['dropped']:8d} "
              f"{r['recorder_dropped']:8d} {100 * r['cpu_core']:7.1f}% "
              f"{r['host_busy_cores']:5.2f} {r['latency_median_ms']:6.0f} ms "
              f"{r['latency_p99_ms']:6.0f} ms {target:>7s}")
    for source, n in skipped:
        print(f"{source:10s} {n:6d}  skipped: the size before did not sustain "
              f"{SUSTAINED:.0%} of {args.rate:g} Hz")
    print("Hz/port: achieved, per port and brick. offered: published with t_ns in the window "
          "(the publisher's own count; for bridges a separate counting subscriber). "
          "recorded: rows in the .rrd. dropped: offered - recorded; rec.drop: "
          "recorder.stats.dropped. rec CPU: the recorder process (Zenoh router + Recorder), "
          "% of one core. host: busy cores of the whole machine. lat: sample t_ns -> sink. "
          f"target (rows offering >= {0.98 * TARGET_LOAD:.0f}/s): no drops and "
          f"< {TARGET_CORE:.0%} of a core.")


def interrupted(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="8,16,32", help="fleet sizes (default 8,16,32)")
    parser.add_argument("--seconds", type=float, default=10.0, help="measured window per size")
    parser.add_argument("--rate", type=float, default=TARGET_RATE, help="Hz per port")
    parser.add_argument("--warmup", type=float, default=2.0, help="s of load before the window")
    parser.add_argument("--period", type=float, default=0.5, help="the recorder's flush period")
    parser.add_argument("--sources", default="synthetic,bridges",
                        help="load sources, in order (default synthetic,bridges)")
    parser.add_argument("--publish", nargs=3, metavar=("N", "RATE", "ENDPOINT"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--count", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.publish:
        publish(int(args.publish[0]), float(args.publish[1]), args.publish[2])
        return []
    if args.count:
        count(args.count)
        return []
    sizes = sorted({int(s) for s in args.sizes.split(",")})
    sources = args.sources.split(",")
    for source in sources:
        if source not in ("synthetic", "bridges"):
            parser.error(f"unknown source {source!r} (synthetic, bridges)")
    rows: list[Row] = []
    skipped: list[tuple[str, int]] = []
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, interrupted) if main_thread else None
    try:  # a SIGTERM unwinds like Ctrl-C: every child is stopped on the way out
        with tempfile.TemporaryDirectory() as tmp:
            for source in sources:
                run(source, sizes, args, Path(tmp), rows, skipped)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    print_table(rows, args, skipped)
    return rows


if __name__ == "__main__":
    main()
