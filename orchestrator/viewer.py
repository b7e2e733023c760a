"""The Rerun viewer (the ``rerun`` binary that ships with rerun-sdk) as a child process:
``nxtfleet view`` opens a recording in it, ``nxtfleet up --serve`` serves the live one.
The web viewer is served bound to loopback unless told otherwise.
"""

from __future__ import annotations

import shutil
import subprocess
import sys

WEB_PORT = 9090


def rerun_command() -> list[str]:
    exe = shutil.which("rerun")
    return [exe] if exe else [sys.executable, "-m", "rerun"]


def serve_web(source: str, bind: str = "127.0.0.1",
              port: int = WEB_PORT) -> tuple[str, subprocess.Popen[bytes]]:
    """Serve the web viewer for ``source`` (a file or a rerun+http:// URL) in a child
    process; the URL to open, and the process (terminate it when done)."""
    proc = subprocess.Popen([*rerun_command(), "--serve-web", source, "--bind", bind,
                             "--web-viewer-port", str(port)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    return f"http://{host}:{port}/" + (f"?url={source}" if "://" in source else ""), proc
