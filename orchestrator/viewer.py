"""The Rerun viewer (the ``rerun`` binary that ships with rerun-sdk) as a child process:
``nxtfleet view`` opens a recording in it, ``nxtfleet up --serve`` serves the live one.
The web viewer is served bound to loopback unless told otherwise.

The child is the binary itself when it can be found (the ``rerun`` on PATH may be a
wrapper, a pyenv shim or rerun_cli's Python launcher, that only forwards to it), in a
process group of its own that :func:`end` ends whole: no viewer outlives its ``nxtfleet``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

WEB_PORT = 9090
GRPC_PORT = 9876
END_S = 5.0  # SIGTERM, then SIGKILL after this


def rerun_command() -> list[str]:
    try:  # rerun-sdk's bundled binary (rerun_cli/__main__.py runs it as a child)
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if os.access(exe, os.X_OK):
            return [str(exe)]
    except ImportError:
        pass
    exe_on_path = shutil.which("rerun")
    return [exe_on_path] if exe_on_path else [sys.executable, "-m", "rerun"]


def web_command(source: str, bind: str, port: int) -> list[str]:
    return [*rerun_command(), "--serve-web", source, "--bind", bind,
            "--web-viewer-port", str(port)]


def start(cmd: list[str], quiet: bool = False) -> subprocess.Popen[bytes]:
    """``cmd`` in a process group of its own (end() ends it and whatever it started)."""
    out = subprocess.DEVNULL if quiet else None
    return subprocess.Popen(cmd, stdout=out, stderr=out, start_new_session=True)


def end(proc: subprocess.Popen[bytes]) -> None:
    """End the viewer's whole process group: SIGTERM, then SIGKILL after END_S."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout=END_S)
        except subprocess.TimeoutExpired:
            continue
        with contextlib.suppress(ProcessLookupError):  # a grandchild left in the group
            os.killpg(proc.pid, signal.SIGKILL)
        return


def serve_web(source: str, bind: str = "127.0.0.1",
              port: int = WEB_PORT) -> tuple[str, subprocess.Popen[bytes]]:
    """Serve the web viewer for ``source`` (a file or a rerun+http:// URL) in a child
    process; the URL to open, and the process (end() it when done)."""
    proc = start(web_command(source, bind, port), quiet=True)
    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    return f"http://{host}:{port}/" + (f"?url={source}" if "://" in source else ""), proc
