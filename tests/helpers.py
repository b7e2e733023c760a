"""Helpers for tests: `nxtfleet sim` as a separate process."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass
class SimProcess:
    proc: subprocess.Popen[str]
    name: str
    pty: str | None
    tcp: str | None

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def start_sim(name: str, *args: str) -> SimProcess:
    """Start `nxtfleet sim` as a separate process and wait for its ready line."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "orchestrator.cli", "sim", "--name", name, *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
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
