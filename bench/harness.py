"""What the benchmarks and the tests share to run nxtfleet for real: child processes, free
loopback ports, a plain Zenoh config, and a lab of hosts built from network namespaces.

Only the standard library and zenoh: ``tests/helpers.py`` re-exports these names.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
START_TIMEOUT = 30.0  # s for a child's ready line
STOP_TIMEOUT = 10.0  # s from SIGTERM to SIGKILL


def child_env(**extra: str) -> dict[str, str]:
    """The environment of a child: this tree on its path (an editable install may point
    elsewhere), output unbuffered."""
    return {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT), **extra}


def nxtfleet_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "nxtfleet", *args]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_config(endpoint: str, mode: str = "peer"):  # -> zenoh.Config
    """A plain Zenoh config (only zenoh, none of our code): ``mode``, multicast scouting
    off, connecting to ``endpoint``."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return c


def stop(proc: subprocess.Popen[Any], timeout: float = STOP_TIMEOUT) -> int:
    """SIGTERM, then SIGKILL after ``timeout``; the exit code."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def terminated(proc: subprocess.Popen[str], timeout: float = 30.0) -> tuple[str, str]:
    """SIGTERM ``proc``; its output once it has exited (TimeoutExpired if it does not)."""
    proc.send_signal(signal.SIGTERM)
    return proc.communicate(timeout=timeout)


@contextlib.contextmanager
def reaped(proc: subprocess.Popen[str]) -> Iterator[subprocess.Popen[str]]:
    """``proc`` for the block, killed and reaped after it if it still runs (a test that
    failed before it stopped it)."""
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@contextlib.contextmanager
def cpu_hogs(n: int) -> Iterator[None]:
    """``n`` CPU-bound processes (``while True: pass``) for the time of the block."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for h in hogs:
            h.kill()
            h.wait()


class Child:
    """A child process (``nxtfleet ARGS…`` by default); stdout read line by line by a
    thread, stderr kept in a file. ``own_session``: a Ctrl-C reaches only the parent,
    which stops its children in order."""

    def __init__(self, *args: str, argv: list[str] | None = None, stdin: bool = False,
                 own_session: bool = False, cwd: Path = ROOT,
                 env: dict[str, str] | None = None) -> None:
        self.argv = argv or nxtfleet_argv(*args)
        self.stderr = tempfile.TemporaryFile("w+")  # noqa: SIM115 (closed in stop)
        self.proc = subprocess.Popen(
            self.argv, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=self.stderr, text=True, cwd=cwd,
            env=env or child_env(),
            start_new_session=own_session)
        self.lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def what(self) -> str:
        return " ".join(self.argv[2:6])

    def tail(self) -> str:
        self.stderr.seek(0)
        return self.stderr.read()[-2000:].strip()

    def line(self, timeout: float = START_TIMEOUT) -> str:
        """The next output line; RuntimeError when none comes in ``timeout`` or it ended."""
        try:
            line = self.lines.get(timeout=max(0.0, timeout))
        except queue.Empty:
            raise RuntimeError(f"{self.what()}: no output in {timeout:g} s") from None
        if line is None:
            raise RuntimeError(f"{self.what()} exited ({self.proc.wait()}): {self.tail()}")
        return line

    def expect(self, prefix: str, timeout: float = START_TIMEOUT) -> list[str]:
        """Output lines up to and including the first that starts with ``prefix``."""
        deadline, seen = time.monotonic() + timeout, []
        while True:
            try:
                seen.append(self.line(deadline - time.monotonic()))
            except RuntimeError as e:
                raise RuntimeError(f"{e} (waiting for {prefix!r})") from None
            if seen[-1].startswith(prefix):
                return seen

    def ask(self, request: str, timeout: float = 30.0) -> dict[str, Any]:
        """Write a request line to its stdin, read a JSON reply line."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(request + "\n")
        self.proc.stdin.flush()
        return json.loads(self.line(timeout))

    def stop(self, timeout: float = STOP_TIMEOUT) -> int:
        stop_all([self], timeout)
        return self.proc.returncode

    def __enter__(self) -> Child:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def stop_all(children: list[Child], timeout: float = STOP_TIMEOUT) -> None:
    """SIGTERM to all at once, SIGKILL to those still running after ``timeout``."""
    for c in children:
        if c.proc.poll() is None:
            if c.proc.stdin is not None:
                with contextlib.suppress(OSError):
                    c.proc.stdin.close()
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for c in children:
        try:
            c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()
        c.stderr.close()


# --- hosts from network namespaces ------------------------------------------------------------


def sh(*cmd: str) -> str:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    if done.returncode:
        raise RuntimeError(f"{' '.join(cmd)}: {(done.stderr or done.stdout).strip()}")
    return done.stdout


def namespaces_possible() -> str | None:
    """Why network namespaces cannot be made here (None when they can)."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux only"
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"nxbprobe{os.getpid()}"
    try:
        sh("ip", "netns", "add", probe)
        sh("ip", "netns", "del", probe)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as e:
        return f"cannot create network namespaces here: {e}"
    return None


@contextlib.contextmanager
def namespaces(tag: str, subnet: str) -> Iterator[dict[str, str]]:
    """Three hosts: ``orch`` (a bridge br0 at SUBNET.1) ── veth ── ``lab1`` (SUBNET.11),
    ── veth ── ``lab2`` (SUBNET.12); ``lab1_outer`` … name the veth ends (setting an outer
    end down cuts that host off). Deleted on the way out, whatever happened."""
    ns = {"orch": f"nxo{tag}", "lab1": f"nx1{tag}", "lab2": f"nx2{tag}"}
    made: list[str] = []
    try:
        for name in ns.values():
            sh("ip", "netns", "add", name)
            made.append(name)
            sh("ip", "-n", name, "link", "set", "lo", "up")
        o = ns["orch"]
        sh("ip", "-n", o, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", o, "addr", "add", f"{subnet}.1/24", "dev", "br0")
        sh("ip", "-n", o, "link", "set", "br0", "up")
        links = {}
        for i, host in ((1, "lab1"), (2, "lab2")):
            outer, inner = f"vo{i}{tag}", f"vi{i}{tag}"
            sh("ip", "link", "add", outer, "netns", o, "type", "veth", "peer", inner,
               "netns", ns[host])
            sh("ip", "-n", o, "link", "set", outer, "master", "br0", "up")
            sh("ip", "-n", ns[host], "addr", "add", f"{subnet}.1{i}/24", "dev", inner)
            sh("ip", "-n", ns[host], "link", "set", inner, "up")
            links[f"{host}_outer"], links[f"{host}_inner"] = outer, inner
        yield {**ns, **links, "tag": tag}
    finally:
        for name in made:
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)


def in_ns(ns: str, argv: list[str], cwd: Path, **kw: Any) -> subprocess.Popen[str]:
    """``python ARGV…`` inside namespace ``ns``."""
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *argv], cwd=cwd,
                            env=child_env(), text=True, **kw)
