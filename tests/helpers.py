"""Helpers for tests: `nxtfleet sim` and `nxtfleet bridge` as separate processes.

The parts the benchmarks share live in bench/harness.py; their names are kept here.
"""

from __future__ import annotations

import json
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from bench.harness import (
    ROOT,
    child_env,
    client_config,
    free_port,
    nxtfleet_argv,
    reaped,
    stop,
    terminated,
)

__all__ = ["ROOT", "TWO_BRICKS", "BridgeProcess", "Process", "SimProcess", "call", "client_config",
           "free_port", "nxtfleet", "reaped", "run", "start_bridge", "start_sim", "terminated",
           "wait_for"]


def nxtfleet(*args: str, env: dict[str, str] | None = None,
             cwd: Path = ROOT) -> subprocess.Popen[str]:
    """`nxtfleet ARGS…` as a child process, output piped (``env`` adds variables; in
    another ``cwd`` there is no ./fleet.yaml)."""
    return subprocess.Popen(nxtfleet_argv(*args), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=cwd,
                            env=child_env(**(env or {})))


def run(cwd: Path, *args: str, timeout: float = 60, **env: str
        ) -> subprocess.CompletedProcess[str]:
    """`nxtfleet ARGS…` run to its end in ``cwd`` (``env`` adds variables)."""
    return subprocess.run(nxtfleet_argv(*args), cwd=cwd, env=child_env(**env),
                          capture_output=True, text=True, timeout=timeout)


@dataclass
class Process:
    proc: subprocess.Popen[str]

    def stop(self, timeout: float = 10) -> int:
        """SIGTERM, then SIGKILL after ``timeout``; the exit code."""
        return stop(self.proc, timeout)


@dataclass
class SimProcess(Process):
    name: str
    pty: str | None
    tcp: str | None


def start_sim(name: str, *args: str) -> SimProcess:
    """Start `nxtfleet sim` as a separate process and wait for its ready line."""
    proc = nxtfleet("sim", "--name", name, *args)
    pty = tcp = None
    assert proc.stdout is not None
    for line in proc.stdout:  # the process prints its endpoints, then "sim ... ready"
        kind, _, rest = line.strip().partition(" ")
        if kind == "pty":
            pty = rest.split(" ")[0]
        elif kind == "tcp":
            tcp = rest
        elif kind == "sim":
            break
    else:
        raise RuntimeError(f"nxtfleet sim exited: {proc.stderr.read() if proc.stderr else ''}")
    return SimProcess(proc, name, pty, tcp)


@dataclass
class BridgeProcess(Process):
    brick: str
    endpoint: str


def start_bridge(brick: str, link: str, *args: str, endpoint: str | None = None,
                 wait: bool = True, env: dict[str, str] | None = None) -> BridgeProcess:
    """`nxtfleet bridge` listening on a loopback endpoint; waits for its first line."""
    endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
    proc = nxtfleet("bridge", "--brick", brick, "--link", link, "-l", endpoint, *args, env=env)
    if wait:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if not line.startswith("bridge "):
            proc.kill()
            raise RuntimeError(f"bridge did not start: {line}{proc.stderr.read()}")
    return BridgeProcess(proc, brick, endpoint)


def call(session, brick: str, name: str, body: object, timeout: float = 5):
    """(ok, payload bytes) of one query to nxt/BRICK/@cmd/NAME."""
    payload = body if isinstance(body, bytes) else json.dumps(body)
    replies = list(session.get(f"nxt/{brick}/@cmd/{name}", payload=payload, timeout=timeout))
    assert len(replies) == 1, replies
    r = replies[0]
    return (True, r.ok.payload.to_bytes()) if r.ok is not None else (False,
                                                                     r.err.payload.to_bytes())


def wait_for(predicate, timeout: float = 10.0, step: float = 0.02):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError("condition not met in time")


# A fleet file's start with two bricks (9 lines), for the config and schema tests.
TWO_BRICKS = """\
name: t
bricks:
  - name: arm
    link: sim:arm
    motors: {A: shoulder, B: elbow}
    sensors: {S1: touch, S4: ultrasonic}
  - name: base
    link: sim:base
    motors: {B: left, C: right}
"""
