"""What a bridge process costs and how fast the CLI starts, side by side in one run.

Memory (VmRSS after SETTLE_S of work, and the peak VmHWM), of:

- a bare Python process (``python -c``, sleeping);
- a bare Zenoh process: a peer session listening on loopback with one queryable;
- ``nxtfleet bridge`` on a ``sim:`` brick with the default telemetry, a subscriber of
  its state in this process so every sample is sent;
- the same bridge with the orchestrator's stack imported too (rerun, pydantic, rich,
  numpy: what every bridge carried when the CLI imported every tool at start).

Start time (median of N runs, wall, from spawn to exit) of ``python -c pass``,
``python -m nxtfleet --help``, the ``nxtfleet`` console script (run by this
interpreter's scripts directory) and, when it is something else, the ``nxtfleet`` found
on PATH (e.g. a pyenv shim, a shell script in front of the interpreter).

    python -m bench.footprint [--n 20] [--settle 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import sysconfig
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench.harness import Child, child_env, client_config, free_port, nxtfleet_argv

TARGET_RSS_MB, TARGET_HELP_MS = 45.0, 150.0
SETTLE_S = 3.0
BARE_ZENOH = """
import json, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
with zenoh.open(c) as s:
    q = s.declare_queryable("bench/footprint/**", lambda query: None)
    print("ready", flush=True)
    time.sleep(3600)
"""
HEAVY = ("import nxtfleet.orchestrator.cli.up, nxtfleet.orchestrator.recorder, "
         "nxtfleet.orchestrator.cli.status; from nxtfleet.cli import main; "
         "import sys; sys.exit(main(sys.argv[1:]))")

Row = dict[str, Any]


def memory_kb(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM) of a process, in kB (Linux /proc)."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text()
                  .splitlines() if ":" in line)
    return int(fields["VmRSS"].split()[0]), int(fields["VmHWM"].split()[0])


def resident(what: str, child: Child, ready: str, settle: float,
             working: Callable[[], bool] = lambda: True) -> Row:
    """RSS ``settle`` s after the child is ``ready`` and ``working()`` (a bridge: its first
    sample arrived, so telemetry runs; a loaded host may take seconds to get there)."""
    with child:
        child.expect(ready)
        deadline = time.monotonic() + 30
        while not working() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(settle)
        rss, peak = memory_kb(child.proc.pid)
    return {"kind": "memory", "process": what, "rss_mb": rss / 1024, "peak_mb": peak / 1024}


def memory_rows(settle: float) -> list[Row]:
    import zenoh

    rows = [resident("bare Python (python -c, sleeping)",
                     Child(argv=[sys.executable, "-c", "print('ready', flush=True); "
                                 "import time; time.sleep(3600)"]), "ready", settle),
            resident("bare Zenoh (a peer session, one queryable)",
                     Child(argv=[sys.executable, "-c", BARE_ZENOH,
                                 f"tcp/127.0.0.1:{free_port()}"]), "ready", settle)]
    for what, prefix in (("nxtfleet bridge, sim:, default telemetry", None),
                         ("the same bridge with the orchestrator's stack imported", HEAVY)):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        brick = f"fp{os.getpid()}{len(rows)}"
        args = ["bridge", "--brick", brick, "--link", f"sim:{brick}", "-l", endpoint]
        argv = [sys.executable, "-c", prefix, *args] if prefix else nxtfleet_argv(*args)
        with zenoh.open(client_config(endpoint)) as session:
            seen = []
            sub = session.declare_subscriber(f"nxt/{brick}/state/**",
                                             lambda s, seen=seen: seen.append(1))
            rows.append(resident(what, Child(argv=argv), "bridge ", settle,
                                 lambda seen=seen: bool(seen)))
            rows[-1]["samples"] = len(seen)
            sub.undeclare()
    base = rows[1]["rss_mb"]
    for r in rows:
        r["vs_bare_zenoh"] = r["rss_mb"] / base
    rows[2]["target_met"] = rows[2]["rss_mb"] <= TARGET_RSS_MB
    return rows


def wall_ms(argv: list[str], n: int) -> float:
    """Median wall time of ``argv`` from spawn to exit (one warm-up run first)."""
    times = []
    for _ in range(n + 1):
        t0 = time.perf_counter()
        done = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              env=child_env(), timeout=60)
        times.append((time.perf_counter() - t0) * 1000)
        if done.returncode:
            raise RuntimeError(f"{' '.join(argv)}: exit {done.returncode}: {done.stderr}")
    return statistics.median(times[1:])


def on_path(name: str) -> list[Path]:
    """Every executable ``name`` on PATH, first one first."""
    found = [Path(d) / name for d in os.environ.get("PATH", "").split(os.pathsep) if d]
    return list(dict.fromkeys(p for p in found if p.is_file() and os.access(p, os.X_OK)))


def start_rows(n: int) -> list[Row]:
    runs = [("python -c pass", [sys.executable, "-c", "pass"]),
            ("python -m nxtfleet --help", nxtfleet_argv("--help"))]
    script = Path(sysconfig.get_path("scripts")) / "nxtfleet"
    if script.is_file():
        runs.append((f"nxtfleet --help (console script {script})", [str(script), "--help"]))
    for found in on_path("nxtfleet"):
        if found.resolve() != script.resolve():  # e.g. a pyenv shim: a shell script first
            runs.append((f"nxtfleet --help (on PATH: {found})", [str(found), "--help"]))
    rows = [{"kind": "start", "command": what, "ms": wall_ms(argv, n)} for what, argv in runs]
    base = rows[0]["ms"]
    for r in rows:
        r["vs_bare_python"] = r["ms"] / base
        if "--help" in r["command"]:
            r["target_met"] = r["ms"] <= TARGET_HELP_MS
    return rows


def report(rows: list[Row]) -> None:
    print(f"memory after {rows[0].get('settle', SETTLE_S):g} s (target: a bridge "
          f"<= {TARGET_RSS_MB:g} MB RSS)")
    print(f"  {'process':58} {'RSS':>9} {'peak':>9} {'x bare Zenoh':>13}")
    for r in rows:
        if r["kind"] == "memory":
            print(f"  {r['process']:58} {r['rss_mb']:6.1f} MB {r['peak_mb']:6.1f} MB "
                  f"{r['vs_bare_zenoh']:12.2f}x")
    print(f"start time, median wall (target: --help <= {TARGET_HELP_MS:g} ms)")
    for r in rows:
        if r["kind"] == "start":
            print(f"  {r['command']:72} {r['ms']:6.0f} ms {r['vs_bare_python']:5.2f}x")


def main(argv: list[str] | None = None) -> list[Row]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=20, help="runs per start-time figure")
    p.add_argument("--settle", type=float, default=SETTLE_S,
                   help="seconds each process works before its memory is read")
    args = p.parse_args(argv)
    rows = memory_rows(args.settle) + start_rows(args.n)
    rows[0]["settle"] = args.settle
    report(rows)
    return rows


if __name__ == "__main__":
    main()
