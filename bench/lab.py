"""A secured lab and a lab across hosts: what TLS + ACL cost, how far apart bricks start.

Two measurements, each side by side in one run:

1. **TLS + ACL on the direct-command round trip.** Three setups of the same shape, all
   up at once: an ``nxtfleet router`` process, an ``nxtfleet bridge`` on ``sim:x``
   (telemetry off) as its client, and a client session in this process:

   - plain tcp: ``nxtfleet router -l tcp/…``, bridge ``-m client -e tcp/…``;
   - tcp + usrpwd + ACL: the lab of a fleet with ``security: {tls: false}``
     (``orchestrator.lab.init_lab``), so the ACL's share shows on its own;
   - TLS + mTLS + usrpwd + ACL: the lab of ``security: {dir: …}``: router.json5,
     ``bridge -c bridge-x.json5``, the client with orchestrator.json5.

   ``get nxt/x/@cmd/get_battery_level`` round trips interleaved in turns of 100 across
   the setups (median, p99, overhead and ratio against plain tcp), then the time
   ``zenoh.open`` takes with each client config (TCP connect, TLS handshake with
   certificates both ways, the usrpwd challenge), interleaved too.

2. **Synchronized-move skew across namespace hosts** (root; a "skipped" row otherwise).
   An orchestrator namespace with a bridge br0 and two lab-host namespaces on veths, two
   simulated bricks per lab host (usb and bluetooth latency profiles), each brick writing
   the instant every telegram reached its firmware to a journal on the shared filesystem.
   ``nxtfleet up FLEET --host labN`` in each lab namespace, ``nxtfleet up FLEET
   --no-record`` in the orchestrator's; a script in the orchestrator namespace does
   ``--trials`` synchronized moves of all four bricks (``Fleet.move``) and, after each,
   the same SETOUTPUTSTATE sent to each brick in turn (no-reply). The figure is the spread
   of the firmware arrival instants per trial (from the journals), sync against one by
   one, and the spread the bridges reported (``MoveResult.skew_ms``). Where ``tc`` netem
   works, a second pass with 2 ms added each way on lab1's link.

    python -m bench.lab [--n 1000] [--trials 10] [--opens 10] [--no-hosts] [--no-netem]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
import zenoh

from bench.harness import Child, free_port, in_ns, namespaces, namespaces_possible, sh, stop
from bench.latency import CHUNK, QUIET, BridgedCommand, interleaved
from bench.roundtrip import percentile
from bench.skew import RUN, spreads
from nxtfleet.bridge import zconf
from nxtfleet.bridge.contract import keys
from nxtfleet.bridge.protocol import encode_request
from nxtfleet.orchestrator import lab
from nxtfleet.orchestrator.config import load_fleet

Row = dict[str, Any]
BRICK = "x"
COMMAND = "get_battery_level"
PLAIN = "plain tcp"
ACL = "tcp + usrpwd + ACL"
TLS = "TLS + mTLS + usrpwd + ACL"
START_TIMEOUT = 30.0  # s: a child's ready line, the brick's liveliness
NETEM_MS = 2.0  # added each way on lab1's link in the second pass
SUBNET = "10.78.0"  # the namespace lab's addresses (the namespaces have their own stacks)


# --- 1. TLS + ACL ---------------------------------------------------------------------------


def write_fleet(path: Path, data: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def wait_brick(session: zenoh.Session, brick: str, timeout: float = START_TIMEOUT) -> None:
    alive, deadline = keys.alive(brick, "brick"), time.monotonic() + timeout
    while not any(r.ok is not None for r in session.liveliness().get(alive, timeout=1.0)):
        if time.monotonic() > deadline:
            raise RuntimeError(f"{alive} not alive within {timeout:g} s")
        time.sleep(0.05)


def plain_setup(stack: contextlib.ExitStack) -> Callable[[], zenoh.Config]:
    """Router and bridge processes on plain tcp; the client config (a factory: zenoh.open
    takes a fresh one each time)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack.enter_context(Child("router", "-l", endpoint)).expect("router ")
    stack.enter_context(Child("bridge", "--brick", BRICK, "--link", f"sim:{BRICK}",
                              "-m", "client", "-e", endpoint, *QUIET)).expect("bridge ")
    return lambda: zconf.make_config("client", [endpoint])


def lab_setup(stack: contextlib.ExitStack, tmp: Path, tls: bool) -> Callable[[], zenoh.Config]:
    """The same with the lab files of a secured fleet (``init_lab``): router.json5, the
    bridge's and the orchestrator's config."""
    security: dict[str, Any] = {"dir": str(tmp / "lab")}
    if not tls:
        security["tls"] = False
    fleet = load_fleet(write_fleet(tmp / "fleet.yaml", {
        "name": f"benchlab{'tls' if tls else 'acl'}",
        "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]},
        "bricks": [{"name": BRICK, "link": f"sim:{BRICK}"}],
        "security": security}))
    files = lab.init_lab(fleet)
    stack.enter_context(Child("router", "-c", str(files.config(lab.ROUTER)))).expect("router ")
    stack.enter_context(Child(
        "bridge", "--brick", BRICK, "--link", f"sim:{BRICK}", "-c",
        str(files.config(lab.Principal.bridge(BRICK))), *QUIET)).expect("bridge ")
    client = files.config(lab.ORCHESTRATOR)
    return lambda: zconf.make_config(config_file=client)


def open_times(factories: dict[str, Callable[[], zenoh.Config]],
               count: int) -> dict[str, list[float]]:
    """ms per ``zenoh.open`` with each client config, interleaved, after one warm-up each."""
    out: dict[str, list[float]] = {name: [] for name in factories}
    for i in range(count + 1):
        for name, factory in factories.items():
            config = factory()
            t0 = time.perf_counter()
            session = zenoh.open(config)
            dt = (time.perf_counter() - t0) * 1e3
            session.close()
            if i:
                out[name].append(dt)
            time.sleep(0.02)
    return out


def bench_tls(args: argparse.Namespace, tmp: Path) -> list[Row]:
    telegram = encode_request(COMMAND, reply=True)
    with contextlib.ExitStack() as stack:
        factories = {PLAIN: plain_setup(stack),
                     ACL: lab_setup(stack, tmp / "acl", tls=False),
                     TLS: lab_setup(stack, tmp / "tls", tls=True)}
        sessions = {name: stack.enter_context(zenoh.open(f())) for name, f in factories.items()}
        for session in sessions.values():
            wait_brick(session, BRICK)
        us = interleaved({name: BridgedCommand(s, BRICK, COMMAND)
                          for name, s in sessions.items()}, telegram, args.n, args.warmup)
        opens = open_times(factories, args.opens)
    rows: list[Row] = []
    for kind, samples, unit in (("round trip", us, "us"), ("session open", opens, "ms")):
        base = samples[PLAIN]
        for name, values in samples.items():
            median, p99 = statistics.median(values), percentile(values, 99)
            rows.append({"kind": kind, "setup": name, "n": len(values), "unit": unit,
                         "median": median, "p99": p99,
                         "overhead_median": median - statistics.median(base),
                         "overhead_p99": p99 - percentile(base, 99),
                         "ratio_median": median / statistics.median(base)})
    return rows


def report_tls(rows: list[Row], args: argparse.Namespace) -> None:
    print(f"\nTLS + ACL cost: get nxt/{BRICK}/@cmd/{COMMAND} through a router process to a "
          f"bridge on sim:{BRICK} (telemetry off), n={args.n} per setup interleaved in turns "
          f"of {CHUNK}; zenoh.open: {args.opens} per setup, interleaved")
    print(f"{'measure':13s} {'setup':26s} {'median':>10s} {'p99':>10s} {'+median':>10s} "
          f"{'+p99':>10s} {'ratio':>6s}")
    for r in rows:
        u, digits = r["unit"], 1 if r["unit"] == "us" else 2
        line = (f"{r['kind']:13s} {r['setup']:26s} {r['median']:8.{digits}f}{u} "
                f"{r['p99']:8.{digits}f}{u}")
        if r["setup"] != PLAIN:
            line += (f" {r['overhead_median']:+8.{digits}f}{u} {r['overhead_p99']:+8.{digits}f}{u}"
                     f" {r['ratio_median']:5.2f}x")
        print(line)


# --- 2. skew across namespace hosts ---------------------------------------------------------


def add_delay(ns: dict[str, str], ms: float) -> str | None:
    """netem ``ms`` on both ends of lab1's veth (so each way); None, or why not."""
    if shutil.which("tc") is None:
        return "tc is not installed"
    done = []
    try:
        for where, dev in ((ns["orch"], ns["lab1_outer"]), (ns["lab1"], ns["lab1_inner"])):
            sh("ip", "netns", "exec", where, "tc", "qdisc", "add", "dev", dev, "root", "netem",
               "delay", f"{ms:g}ms")
            done.append((where, dev))
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as e:
        for where, dev in done:
            subprocess.run(["ip", "netns", "exec", where, "tc", "qdisc", "del", "dev", dev,
                            "root"], capture_output=True, timeout=30)
        return f"tc netem does not work here: {str(e).rsplit(': ', 1)[-1]}"
    return None


def ping_ms(ns: dict[str, str]) -> float | None:
    """Median round trip orchestrator -> lab1 by ping, when ping exists."""
    if shutil.which("ping") is None:
        return None
    done = subprocess.run(["ip", "netns", "exec", ns["orch"], "ping", "-c", "5", "-i", "0.2",
                           "-q", f"{SUBNET}.11"], capture_output=True, text=True, timeout=30)
    for line in done.stdout.splitlines():  # rtt min/avg/max/mdev = a/b/c/d ms
        if "min/avg/max" in line:
            return float(line.split("=")[1].split("/")[1])
    return None


def orchestrate(path: str, trials: str) -> None:
    """Inside the orchestrator namespace: the moves; one JSON line of marks and reports."""
    from nxtfleet.orchestrator.config import Move, MoveTarget
    from nxtfleet.orchestrator.fleet import Fleet

    with Fleet.connect(path, name="bench-lab", timeout=5, reach=30) as fleet:
        names = fleet.names()
        missing = fleet.wait_alive(timeout=90)
        if missing:
            raise SystemExit(f"not alive: {', '.join(sorted(missing))}")
        deadline = time.monotonic() + 60
        token = keys.fleet(fleet.config.name)  # `up` is done preparing the bricks
        while not any(r.ok is not None for r in fleet.session.liveliness().get(token,
                                                                               timeout=1.0)):
            if time.monotonic() > deadline:
                raise SystemExit("the fleet never came up")
            time.sleep(0.1)
        for name in names:  # a few round trips: each bridge's latency figure
            for _ in range(3):
                fleet[name].get_battery_level()
        move = Move(move=[MoveTarget(brick=n, port="A", degrees=30, power=30) for n in names],
                    finish="coast")
        out: dict[str, list[Any]] = {"sync": [], "serial": [], "skew_ms": [], "late_ms": []}
        for _ in range(int(trials)):
            out["sync"].append(time.time_ns())
            result = fleet.move(move)
            if not result.ok:
                raise SystemExit(f"move failed: {result.error}")
            out["skew_ms"].append(result.skew_ms)
            out["late_ms"].append(result.late_ms)
            out["serial"].append(time.time_ns())
            for name in names:
                fleet[name].set_output_state(**RUN, reply=False)
            time.sleep(0.3)
    print(json.dumps(out), flush=True)


def run_pass(ns: dict[str, str], path: Path, trials: int, tmp: Path,
             logs: dict[str, Path]) -> dict[str, list[Any]]:
    script = in_ns(ns["orch"], ["-c", "import sys; from bench.lab import orchestrate; "
                                "orchestrate(*sys.argv[1:])", str(path), str(trials)],
                   cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        out, err = script.communicate(timeout=120 + 5 * trials)
    finally:
        stop(script, timeout=20)
    if script.returncode != 0:
        tails = "\n".join(f"--- {n}\n{p.read_text()[-1500:]}" for n, p in logs.items())
        raise RuntimeError(f"the move script failed ({script.returncode}): "
                           f"{err.strip()[-1500:]}\n{tails}")
    return json.loads(out.strip().splitlines()[-1])


def skew_row(label: str, seen: dict[str, list[Any]], journals: list[Path],
             ping: float | None) -> Row:
    sync, serial = spreads(journals, seen["sync"]), spreads(journals, seen["serial"])
    reported = [s for s in seen["skew_ms"] if s is not None]
    return {"kind": "skew", "network": label, "trials": len(sync), "ping_ms": ping,
            "sync_median_ms": statistics.median(sync), "sync_max_ms": max(sync),
            "serial_median_ms": statistics.median(serial), "serial_max_ms": max(serial),
            "reported_median_ms": statistics.median(reported) if reported else None,
            "reported_max_ms": max(reported) if reported else None,
            "late_max_ms": max(seen["late_ms"])}


def bench_hosts(args: argparse.Namespace, tmp: Path) -> list[Row]:
    reason = namespaces_possible()
    if reason:
        return [{"kind": "skew", "skipped": reason}]
    tag = uuid.uuid4().hex[:4]
    name = f"bl{tag}"
    bricks = [("l1usb", "lab1", "usb"), ("l1bt", "lab1", "bluetooth"),
              ("l2usb", "lab2", "usb"), ("l2bt", "lab2", "bluetooth")]
    journals = [tmp / f"{b}.journal" for b, _, _ in bricks]
    off = {k: 0 for k in ("motor", "sensor", "battery", "link", "drain")}
    path = write_fleet(tmp / "fleet.yaml", {
        "name": name, "zenoh": {"listen": [f"tcp/{SUBNET}.1:7447"]},
        "bricks": [{"name": b, "link": f"sim:{b}?profile={p}&seed={i}&journal={j}",
                    "host": h, "rates": off}
                   for i, ((b, h, p), j) in enumerate(zip(bricks, journals, strict=True))]})
    logs = {n: tmp / f"{n}.log" for n in ("orch", "lab1", "lab2")}
    rows: list[Row] = []
    with contextlib.ExitStack() as stack:
        ns = stack.enter_context(namespaces(tag, SUBNET))
        for host in ("lab1", "lab2"):  # the lab hosts' router sockets live in /tmp
            stack.callback(Path(f"/tmp/nxtfleet-{name}-{host}.sock").unlink, missing_ok=True)
        files = {n: stack.enter_context(p.open("w")) for n, p in logs.items()}
        for host in ("orch", "lab1", "lab2"):
            where = ["--no-record", "--timeout", "90"] if host == "orch" else ["--host", host]
            proc = in_ns(ns[host], ["-m", "nxtfleet", "up", str(path), *where],
                         cwd=tmp, stdout=files[host], stderr=subprocess.STDOUT)
            stack.callback(stop, proc, 20)  # before the namespaces go (LIFO)
        rows.append(skew_row("veth, no delay", run_pass(ns, path, args.trials, tmp, logs),
                             journals, ping_ms(ns)))
        if args.netem:
            why = add_delay(ns, NETEM_MS)
            label = f"lab1 link +{NETEM_MS:g} ms each way (netem)"
            if why:
                rows.append({"kind": "skew", "network": label, "skipped": why})
            else:
                rows.append(skew_row(label, run_pass(ns, path, args.trials, tmp, logs),
                                     journals, ping_ms(ns)))
    return rows


def report_hosts(rows: list[Row], args: argparse.Namespace) -> None:
    print(f"\nstart spread across namespace hosts: 2 lab hosts x 2 sim bricks (usb, "
          f"bluetooth), {args.trials} moves of all 4; arrival at the firmware (journals)")
    print(f"{'network':34s} {'ping':>8s} {'sync med':>9s} {'sync max':>9s} {'1by1 med':>9s} "
          f"{'1by1 max':>9s} {'ratio':>6s} {'reported med':>12s} {'reported max':>12s} "
          f"{'late max':>9s}")
    for r in rows:
        if "skipped" in r:
            print(f"{r.get('network', '-'):34s} skipped: {r['skipped']}")
            continue
        ping = f"{r['ping_ms']:6.3f}ms" if r["ping_ms"] is not None else "       -"
        ratio = r["serial_median_ms"] / r["sync_median_ms"] if r["sync_median_ms"] else \
            float("inf")
        rep = (f"{r['reported_median_ms']:10.3f}ms {r['reported_max_ms']:10.3f}ms"
               if r["reported_median_ms"] is not None else f"{'-':>12s} {'-':>12s}")
        print(f"{r['network']:34s} {ping} {r['sync_median_ms']:7.3f}ms {r['sync_max_ms']:7.3f}ms "
              f"{r['serial_median_ms']:7.3f}ms {r['serial_max_ms']:7.3f}ms {ratio:5.1f}x {rep} "
              f"{r['late_max_ms']:7.3f}ms")


def main(argv: list[str] | None = None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="round trips per setup")
    parser.add_argument("--warmup", type=int, default=100, help="round trips first, per setup")
    parser.add_argument("--opens", type=int, default=10, help="session opens per setup")
    parser.add_argument("--trials", type=int, default=10, help="moves per pass (hosts)")
    parser.add_argument("--no-tls", dest="tls", action="store_false",
                        help="skip the TLS + ACL measurement")
    parser.add_argument("--no-hosts", dest="hosts", action="store_false",
                        help="skip the measurement across namespace hosts")
    parser.add_argument("--no-netem", dest="netem", action="store_false",
                        help="no second pass with tc netem delay on lab1's link")
    args = parser.parse_args(argv)
    zenoh.init_log_from_env_or("error")
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench-lab-") as tmp:
        if args.tls:
            print("bench.lab: TLS + ACL ...", file=sys.stderr, flush=True)
            rows += bench_tls(args, Path(tmp) / "tls")
        if args.hosts:
            print("bench.lab: namespace hosts ...", file=sys.stderr, flush=True)
            (Path(tmp) / "hosts").mkdir()
            rows += bench_hosts(args, Path(tmp) / "hosts")
    if args.tls:
        report_tls([r for r in rows if r["kind"] != "skew"], args)
    if args.hosts:
        report_hosts([r for r in rows if r["kind"] == "skew"], args)
    return rows


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # unwind: children, namespaces
    main()
