"""``nxtfleet view RECORDING``: a recording in the Rerun viewer, native or in a browser."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from nxtfleet.tool import CommandError, UsageError, until_signal

from ..viewer import WEB_PORT, end, rerun_command, start, web_command
from .options import describe, port


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Open RECORDING (.rrd, as written by `nxtfleet up`) in the native Rerun "
                "viewer, or with --web in a browser. Ctrl-C or SIGTERM ends the viewer too.")
    p.add_argument("recording", type=Path, help="a .rrd file")
    p.add_argument("--web", action="store_true", help="serve the web viewer instead")
    p.add_argument("--bind", default="127.0.0.1", help="web viewer address (default loopback)")
    p.add_argument("--port", type=port, default=WEB_PORT, help=f"web port (default {WEB_PORT})")


def no_display() -> str | None:
    """Why a window cannot open here (None when it can, as far as one can tell)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (DISPLAY and WAYLAND_DISPLAY are not set)"
    return None


def run(args: argparse.Namespace) -> int:
    if not args.recording.is_file():
        raise UsageError(f"{args.recording}: no such recording")
    if args.web:
        cmd = web_command(str(args.recording), args.bind, args.port)
        print(f"web viewer on http://{args.bind}:{args.port}/ (Ctrl-C to stop)", flush=True)
    else:
        if why := no_display():
            raise CommandError(f"{why}: the native viewer cannot open; serve it to a browser "
                               f"instead: nxtfleet view {args.recording} --web")
        cmd = [*rerun_command(), str(args.recording)]
    stop = until_signal()
    proc = start(cmd)
    try:
        while not stop.wait(0.2):
            if proc.poll() is not None:
                return proc.returncode
        return 0
    finally:
        end(proc)
