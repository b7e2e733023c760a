"""Many bricks on one host: how fast ``nxtfleet up`` brings a fleet up and down, a hundred
cycles of it, and its supervisor with the machine loaded.

Every fleet here is N simulated bricks ``b0…``, three in four with the usb latency
profile and one in four bluetooth, each running echo.rxe (inbox k -> response box 10+k)
with one motor and the default telemetry rates, a relay b0/10 -> b1/0 and a
choreography of three steps: a synchronized move of every brick, a message to b0/0 and
the wait for it to come back on b1/10 (echo, relay, echo). Each run is a real
``nxtfleet up`` process on a free loopback port, ``--no-record``.

- sizes (default): ``up --once`` per size. **up**: what ``up`` reports (router open to
  every brick alive, its program running and its sensor modes set); **start**: from the
  command's exec to that line; **down**: from the choreography's summary to the
  process's exit (bridges braked and stopped, router closed).
- ``--cycles C``: C cycles of ``up --once`` with ``--bricks N``: every cycle must exit 0
  with every step ok (a failed step's reason is kept), no unclean exit (a bridge that did
  not exit 0 by the supervisor's count, an abort or a traceback on stderr), and leave
  nothing behind: no process of the fleet, no socket on its port, no network namespace
  or file in the run's TMPDIR more than before, no pty or /dev/shm file the fleet held
  that is still there; MemAvailable before the first cycle and after the last.
- ``--load K``: ``up`` (no --once) with ``--bricks N`` while K CPU-bound processes run;
  once up, ``--kills M`` bridges are killed -9 one after the other; after ``--hold`` s
  the fleet is stopped and its supervisor's counts read: every killed bridge restarted
  exactly once, none of the others restarted.

    python -m bench.scale [--sizes 1,8,16,32] [--runs 3]
    python -m bench.scale --cycles 100 --bricks 32 [--keep DIR]
    python -m bench.scale --load 3 --bricks 32 --kills 4 [--hold 20]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from bench.harness import child_env, cpu_hogs, free_port, nxtfleet_argv

RUN_TIMEOUT = 180.0  # s for one `up --once`
UP_LINE = re.compile(r"fleet '[^']+' up: (\d+) bricks, \d+ relays in ([\d.]+) s")
STEPS_LINE = re.compile(r"(\d+) of (\d+) steps succeeded")
STEP_LOG = re.compile(r"INFO \S+: step (\d+): (.*)$")  # up -v: each step's detail
BRIDGES_LINE = re.compile(r"bridges: (\d+) stopped cleanly, (\d+) not; restarts: (.*)$")
UNCLEAN = ("FATAL", "Traceback", "did not stop", "Aborted", "core dumped")
Row = dict[str, Any]


def fleet_file(n: int, directory: Path, port: int, journals: Path | None = None,
               max_late_ms: float | None = None) -> Path:
    """N bricks (1 in 4 bluetooth), echo.rxe on each, one relay, a move, a round trip;
    with ``journals``, each brick writes what reaches its firmware to a file there;
    ``max_late_ms``: the move's tolerance (default the bridges', 5 ms)."""
    def link(i: int) -> str:
        journal = f"&journal={journals / f'b{i}'}" if journals else ""
        return f"sim:b{i}?profile={'bluetooth' if i % 4 == 3 else 'usb'}{journal}"

    bricks = [{"name": f"b{i}", "link": link(i), "motors": {"A": "arm"}, "program": "echo.rxe"}
              for i in range(n)]
    back = "b1" if n > 1 else "b0"
    data = {
        "name": f"scale{n}", "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]}, "bricks": bricks,
        "relays": [{"from": "b0/10", "to": "b1/0"}] if n > 1 else [],
        "choreography": [
            {"move": {f"b{i}.arm": "90@60" for i in range(n)},
             **({"max_late_ms": max_late_ms} if max_late_ms is not None else {})},
            {"send": {"to": "b0/0", "message": "ping"}},
            {"wait_message": {"from": f"{back}/10", "timeout": 10, "equals": "ping"}}]}
    path = directory / f"scale{n}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class Up:
    """An ``nxtfleet up`` process; its stdout lines time-stamped as they come."""

    def __init__(self, fleet: Path, *args: str, env: dict[str, str] | None = None) -> None:
        self.t0 = time.monotonic()
        self.stderr = tempfile.TemporaryFile("w+")  # noqa: SIM115 (closed in finish)
        self.proc = subprocess.Popen(
            nxtfleet_argv("up", str(fleet), "--no-record", *args),
            stdout=subprocess.PIPE, stderr=self.stderr, text=True, cwd=fleet.parent,
            env=child_env(**(env or {})))
        self.lines: list[tuple[float, str]] = []
        self._new: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line.rstrip("\n")))
            self._new.put(line)
        self._new.put(None)

    def wait_for(self, pattern: re.Pattern[str], timeout: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._new.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError(f"no {pattern.pattern!r} in {timeout:g} s") from None
            if line is None:
                raise RuntimeError(f"nxtfleet up exited ({self.proc.wait()}): {self.err()}")
            if m := pattern.search(line):
                return m

    def finish(self, timeout: float = RUN_TIMEOUT) -> tuple[int, float]:
        """The exit code and when it came (monotonic); SIGKILL after ``timeout``."""
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait()
        ended = time.monotonic()
        self._reader.join(timeout=5)
        return code, ended

    def at(self, pattern: re.Pattern[str]) -> tuple[float, re.Match[str]] | None:
        return next(((t, m) for t, line in self.lines if (m := pattern.search(line))), None)

    def err(self) -> str:
        self.stderr.seek(0)
        return self.stderr.read()


@dataclass
class Run:
    code: int
    up_s: float | None  # as `up` reports it
    start_s: float | None  # exec to the up line
    down_s: float | None  # choreography summary to exit
    steps: tuple[int, int]
    unclean: list[str] = field(default_factory=list)  # an abort, a traceback, a bridge not
    # stopped cleanly (the supervisor's count): what an exit must never show
    failed: list[str] = field(default_factory=list)  # the steps that failed, and why
    held: set[str] = field(default_factory=set)  # ptys and /dev/shm files the fleet held

    @property
    def ok(self) -> bool:
        return self.code == 0 and not self.unclean and self.steps[0] == self.steps[1] > 0


def run_once(fleet: Path, env: dict[str, str] | None = None, keep: Path | None = None) -> Run:
    """One ``up --once``; with ``keep``, a run that is not ok leaves its stderr there."""
    up = Up(fleet, "--once", "-v", env=env)  # -v: each step's detail on stderr
    endpoint = yaml.safe_load(fleet.read_text())["zenoh"]["listen"][0].split("/", 1)[1]
    ours: set[str] = set()
    with contextlib.suppress(RuntimeError):  # no up line: the run's exit says why
        up.wait_for(UP_LINE, RUN_TIMEOUT)
        ours = held([up.proc.pid, *processes(endpoint)])
    code, ended = up.finish()
    err, shown = up.err(), up.at(UP_LINE)
    steps = up.at(STEPS_LINE)
    failed = [f"step {m[1]}: {m[2]}" for line in err.splitlines()
              if (m := STEP_LOG.search(line)) and not m[2].startswith(("ok", "got "))]
    unclean = [line for line in err.splitlines() if any(u in line for u in UNCLEAN)]
    bridges = up.at(BRIDGES_LINE)
    if bridges and int(bridges[1][2]):
        unclean.append(f"the supervisor counted {bridges[1][2]} unclean bridge exits")
    up.stderr.close()
    if keep is not None and (code or unclean or failed):
        keep.mkdir(parents=True, exist_ok=True)
        kept = keep / f"{fleet.stem}-{time.strftime('%H%M%S')}-{up.proc.pid}.err"
        kept.write_text(err)
        unclean = unclean and [*unclean, f"stderr kept in {kept}"]
    return Run(code, float(shown[1][2]) if shown else None,
               shown[0] - up.t0 if shown else None, ended - steps[0] if steps else None,
               (int(steps[1][1]), int(steps[1][2])) if steps else (0, 0), unclean, failed, ours)


def figures(values: list[float | None]) -> tuple[float | None, float | None]:
    got = [v for v in values if v is not None]
    return (round(statistics.median(got), 2), round(max(got), 2)) if got else (None, None)


def sizes(ns: list[int], runs: int, directory: Path) -> list[Row]:
    rows = []
    for n in ns:
        done = [run_once(fleet_file(n, directory, free_port())) for _ in range(runs)]
        (up, up_max), (start, _), (down, down_max) = (
            figures([getattr(r, a) for r in done]) for a in ("up_s", "start_s", "down_s"))
        rows.append({"kind": "size", "bricks": n, "runs": runs, "up_s": up, "up_max_s": up_max,
                     "start_s": start, "down_s": down, "down_max_s": down_max,
                     "ok": sum(r.ok for r in done),
                     "unclean": [u for r in done for u in r.unclean],
                     "failed": [f for r in done for f in r.failed]})
    return rows


# -- what a cycle may leave behind ---------------------------------------------------------

def listening(port: int) -> int:
    """Sockets of this host bound to ``port``, in any state but TIME_WAIT (the kernel's)."""
    count = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError), open(table) as f:
            for line in list(f)[1:]:
                local, state = line.split()[1], line.split()[3]
                if int(local.rsplit(":", 1)[1], 16) == port and state != "06":
                    count += 1
    return count


def processes(tag: str) -> list[int]:
    """Pids of processes whose command line contains ``tag``."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != os.getpid():
            with contextlib.suppress(OSError):
                if tag.encode() in Path(f"/proc/{entry}/cmdline").read_bytes():
                    found.append(int(entry))
    return found


def mem_available_mb() -> float:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def netns() -> set[str]:
    try:
        return set(os.listdir("/run/netns"))
    except OSError:
        return set()


def held(pids: list[int] | None = None) -> set[str]:
    """Every pty and /dev/shm file these processes (default: every live one) have open or
    mapped."""
    paths: set[str] = set()
    for entry in map(str, pids) if pids is not None else os.listdir("/proc"):
        if not entry.isdigit():
            continue
        with contextlib.suppress(OSError):
            for fd in os.listdir(f"/proc/{entry}/fd"):
                with contextlib.suppress(OSError):
                    paths.add(os.readlink(f"/proc/{entry}/fd/{fd}"))
            paths.update(line.split()[-1] for line in Path(f"/proc/{entry}/maps").read_text()
                         .splitlines() if "/dev/shm/" in line)
    return paths


@dataclass
class Host:
    """What a run of the fleet could leave on the host. Other work on the machine makes
    ptys and shared memory too (other Zenoh processes' ``/dev/shm/*.zenoh``): a new one
    counts if the fleet's processes held it once up (``ours``) and no live process holds
    it now (the fleet's are gone by then, or counted as left processes)."""

    pts: set[str]
    netns: set[str]
    shm: set[str]
    tmp: set[str]

    @classmethod
    def now(cls, tmpdir: Path, fleet: str) -> Host:
        return cls({f"/dev/pts/{p}" for p in os.listdir("/dev/pts") if p.isdigit()}, netns(),
                   {f"/dev/shm/{f}" for f in os.listdir("/dev/shm")},
                   {str(p) for p in tmpdir.rglob("*")}
                   | {str(p) for p in Path("/tmp").glob(f"nxtfleet-{fleet}-*")})

    def left(self, before: Host, ours: set[str]) -> list[str]:
        busy = held()
        found = []
        for what in ("pts", "netns", "shm", "tmp"):
            new = set(getattr(self, what)) - set(getattr(before, what))
            if what in ("pts", "shm"):
                new &= ours - busy
            if new:
                found.append(f"{what}: {sorted(new)}")
        return found


def cycles(count: int, n: int, directory: Path, keep: Path | None = None,
           max_late_ms: float | None = None) -> list[Row]:
    tmpdir = directory / "tmp"
    tmpdir.mkdir()
    env = {"TMPDIR": str(tmpdir)}
    mem0, host0 = mem_available_mb(), Host.now(tmpdir, f"scale{n}")
    done: list[Run] = []
    left: list[str] = []
    for i in range(count):
        port = free_port()
        fleet = fleet_file(n, directory, port, max_late_ms=max_late_ms)
        done.append(run := run_once(fleet, env, keep))
        time.sleep(0.2)  # the kernel reaps and frees
        endpoint = f"127.0.0.1:{port}"
        stray = processes(endpoint)
        leftovers = [f"processes {stray}"] if stray else []
        if listening(port):
            leftovers.append(f"{listening(port)} sockets on port {port}")
        leftovers += Host.now(tmpdir, f"scale{n}").left(host0, run.held)
        left += [f"cycle {i + 1}: {x}" for x in leftovers]
        for pid in stray:  # not to spoil the next cycles
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        print(f"cycle {i + 1}/{count}: exit {run.code}, steps {run.steps[0]}/{run.steps[1]}, "
              f"up {run.up_s} s, down {run.down_s and round(run.down_s, 2)} s"
              f"{'' if run.ok else f' {run.unclean} {run.failed}'}"
              f"{f' left {leftovers}' if leftovers else ''}", file=sys.stderr, flush=True)
    time.sleep(2.0)
    (up, up_max), (down, down_max) = (figures([getattr(r, a) for r in done])
                                      for a in ("up_s", "down_s"))
    return [{"kind": "cycles", "bricks": n, "cycles": count,
             "exit_0": sum(r.code == 0 for r in done),
             "steps_ok": sum(r.steps[0] == r.steps[1] > 0 for r in done),
             "unclean_exits": sum(bool(r.unclean) for r in done),  # runs with one
             "unclean": [u for r in done for u in r.unclean][:20],
             "failed": [f for r in done for f in r.failed][:20],
             "up_s": up, "up_max_s": up_max, "down_s": down, "down_max_s": down_max,
             "left_behind": left[:20], "mem_before_mb": round(mem0),
             "mem_after_mb": round(mem_available_mb())}]


# -- the supervisor under load --------------------------------------------------------------

def bridge_pid(brick: str, endpoint: str) -> int | None:
    """The pid of the bridge process serving ``brick`` on ``endpoint`` (its command line)."""
    for pid in processes(endpoint):
        with contextlib.suppress(OSError):
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            if b"bridge" in argv and argv[argv.index(b"--brick") + 1] == brick.encode():
                return pid
    return None


def under_load(k: int, n: int, kills: int, hold: float, directory: Path) -> list[Row]:
    port = free_port()
    fleet, endpoint = fleet_file(n, directory, port), f"127.0.0.1:{port}"
    killed = random.Random(n).sample([f"b{i}" for i in range(n)], kills)
    with cpu_hogs(k):
        up = Up(fleet)
        try:
            up_s = float(up.wait_for(UP_LINE, RUN_TIMEOUT)[2])
            for brick in killed:
                old = bridge_pid(brick, endpoint)
                if old is None:
                    raise RuntimeError(f"no bridge process for {brick}")
                os.kill(old, signal.SIGKILL)
                deadline = time.monotonic() + 60
                while bridge_pid(brick, endpoint) in (None, old):
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"{brick} was not restarted in 60 s")
                    time.sleep(0.05)
            time.sleep(hold)
        finally:
            up.proc.send_signal(signal.SIGINT)
            code, _ = up.finish(60)
    bridges = up.at(BRIDGES_LINE)
    restarts = dict(re.findall(r"(\w+)=(\d+)", bridges[1][3])) if bridges else {}
    return [{"kind": "load", "bricks": n, "cpu_hogs": k, "up_s": up_s, "killed": sorted(killed),
             "restarted": {b: int(c) for b, c in sorted(restarts.items())},
             "as_expected": bridges is not None and {b: int(c) for b, c in restarts.items()}
             == dict.fromkeys(killed, 1),
             "stopped_cleanly": int(bridges[1][1]) if bridges else None,
             "unclean": int(bridges[1][2]) if bridges else None, "exit": code}]


def main(argv: list[str] | None = None) -> list[Row]:
    p = argparse.ArgumentParser(prog="python -m bench.scale", description=__doc__.split("\n")[0])
    p.add_argument("--sizes", default="1,8,16,32", help="fleet sizes (default 1,8,16,32)")
    p.add_argument("--runs", type=int, default=3, help="runs per size (default 3)")
    p.add_argument("--cycles", type=int, help="endurance: this many cycles of --bricks")
    p.add_argument("--load", type=int, metavar="K", help="the supervisor with K CPU hogs")
    p.add_argument("--bricks", type=int, default=32, help="fleet size for --cycles/--load")
    p.add_argument("--kills", type=int, default=4, help="with --load: bridges killed -9")
    p.add_argument("--hold", type=float, default=20.0, help="with --load: s up after the kills")
    p.add_argument("--max-late", type=float, metavar="MS",
                   help="with --cycles: the move's max_late_ms (default the bridges' 5)")
    p.add_argument("--keep", type=Path, metavar="DIR",
                   help="with --cycles: the stderr of each run that is not ok, kept in DIR")
    p.add_argument("--json", action="store_true", help="rows as JSON lines")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="scale-bench-") as d:
        if args.cycles:
            rows = cycles(args.cycles, args.bricks, Path(d), args.keep, args.max_late)
        elif args.load is not None:
            rows = under_load(args.load, args.bricks, args.kills, args.hold, Path(d))
        else:
            rows = sizes([int(s) for s in args.sizes.split(",")], args.runs, Path(d))
    for row in rows:
        print(json.dumps(row) if args.json else "  ".join(f"{k}={v}" for k, v in row.items()))
    return rows


if __name__ == "__main__":
    main()
