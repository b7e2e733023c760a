"""``nxtfleet view RECORDING``: a recording in the Rerun viewer, native or in a browser.

The viewer is the ``rerun`` binary that ships with rerun-sdk. The web viewer
is served bound to loopback unless ``--bind`` says otherwise.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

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


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="open a recording in the Rerun viewer",
                       description="Open RECORDING (.rrd, as written by `nxtfleet up`) in the "
                                   "native Rerun viewer, or with --web in a browser.")
    p.add_argument("recording", type=Path, help="a .rrd file")
    p.add_argument("--web", action="store_true", help="serve the web viewer instead")
    p.add_argument("--bind", default="127.0.0.1", help="web viewer address (default loopback)")
    p.add_argument("--port", type=int, default=WEB_PORT, help=f"web port (default {WEB_PORT})")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.recording.is_file():
        print(f"nxtfleet view: {args.recording}: no such recording", file=sys.stderr)
        return 2
    if args.web:
        cmd = [*rerun_command(), "--serve-web", str(args.recording), "--bind", args.bind,
               "--web-viewer-port", str(args.port)]
        print(f"web viewer on http://{args.bind}:{args.port}/ (Ctrl-C to stop)", flush=True)
    else:
        cmd = [*rerun_command(), str(args.recording)]
    try:
        return subprocess.call(cmd)
    except KeyboardInterrupt:
        return 0
