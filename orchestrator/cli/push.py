"""``nxtfleet push FILE… [--to BRICK…] [--start]``: files onto every brick at once."""

from __future__ import annotations

import argparse
import json
import threading
from contextlib import nullcontext
from typing import Any

import zenoh
from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeElapsedColumn

from nxtfleet.bridge.contract import keys
from nxtfleet.tool import CommandError, UsageError

from .. import ui
from ..deploy import Pushed, check_file, push
from ..fleet import Fleet
from .options import describe, reach_options
from .reach import check_brick, chosen, connected, fleet_config

COLUMNS = ("brick", "file", "result", "time")


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Upload FILEs to every brick of the running fleet (or those given with --to) "
                "in parallel. A brick that already holds the same content is skipped, a "
                "different file of the same name is replaced (its program stopped if it "
                "runs), and each upload is verified; a failure leaves nothing of the file "
                "behind. Ends with a table brick, file, result, time; exits 1 naming each "
                "brick that failed and why.",
             "  nxtfleet push programs/line.rxe                 # every brick of ./fleet.yaml\n"
             "  nxtfleet push line.rxe sound.rso --to arm base --start\n"
             "  nxtfleet push prog.rxe -e tcp/127.0.0.1:7447    # every bridge seen there\n")
    p.add_argument("files", nargs="+", metavar="FILE", help="local files (15.3 names)")
    p.add_argument("--to", nargs="+", action="extend", default=[], metavar="BRICK",
                   help="only these bricks (default: all of the fleet)")
    p.add_argument("--start", action="store_true",
                   help="then run the first .rxe pushed on each brick")
    p.add_argument("--verify", choices=("size", "read"), default="size",
                   help="after CLOSE check the size the brick lists (default), or read the "
                        "whole file back too")
    reach_options(p)


def run(args: argparse.Namespace) -> int:
    try:
        files = [check_file(f) for f in args.files]
    except ValueError as e:
        raise UsageError(str(e)) from None
    if len({name.lower() for name, _ in files}) < len(files):
        raise UsageError("two FILEs have the same name on the brick (names ignore case)")
    config = fleet_config(args)
    for name in args.to:
        check_brick(name, config)
    with connected(args, config) as fleet:
        bricks = chosen(fleet, args.to, args, config)
        size = sum(len(d) for _, d in files)
        with Bars(fleet, bricks, files) if ui.interactive() else nullcontext() as bars:
            rows = push(fleet, args.files, bricks, args.start, args.verify,
                        done=bars.done if bars else said)
    ui.table(f"pushed {len(files)} file(s), {size} bytes, to {len(bricks)} brick(s)", COLUMNS,
             [(r.brick, r.file, r.result if r.ok else f"failed: {r.error}",
               f"{r.seconds:.2f} s") for r in rows])
    failed = [r for r in rows if not r.ok]
    if failed:
        raise CommandError(f"{len({r.brick for r in failed})} of {len(bricks)} brick(s) "
                           "failed: " + "; ".join(f"{r.brick}: {r.file}: {r.error}"
                                                  for r in failed))
    return 0


def said(rows: list[Pushed]) -> None:
    """A brick's outcome as plain lines, when the output is not a terminal."""
    for r in rows:
        ui.say(f"{r.brick}: {r.file}: {r.result if r.ok else 'failed: ' + r.error} "
               f"({r.seconds:.2f} s)")


class Bars:
    """One rich progress bar per brick and file, moved by the bridges' ``event/upload``."""

    def __init__(self, fleet: Fleet, bricks: list[str], files: list[tuple[str, bytes]]) -> None:
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                 DownloadColumn(), TextColumn("{task.fields[state]}"),
                                 TimeElapsedColumn(), console=ui.console)
        self.tasks = {(b, n.lower()): self.progress.add_task(f"{b} · {n}", total=len(d),
                                                             state="")
                      for b in bricks for n, d in files}
        self.events = fleet.session.declare_subscriber(keys.event("*", "upload"),
                                                       zenoh.handlers.FifoChannel(4096))
        self._thread = threading.Thread(target=self._follow, daemon=True)

    def __enter__(self) -> Bars:
        self.progress.start()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.events.undeclare()  # ends _follow
        self._thread.join(2.0)
        self.progress.stop()

    def _follow(self) -> None:
        while True:
            try:
                sample = self.events.handler.recv()
            except zenoh.ZError:
                return
            key = keys.parse(sample.key_expr)
            try:
                body: dict[str, Any] = json.loads(sample.payload.to_bytes())
            except ValueError:
                continue
            task = self.tasks.get((key.brick if key else "", str(body.get("file_name")).lower()))
            if task is not None and "bytes_written" in body:
                self.progress.update(task, completed=body["bytes_written"], state="writing")

    def done(self, rows: list[Pushed]) -> None:
        for r in rows:
            task = self.tasks.get((r.brick, r.file.lower()))
            if task is not None:
                total = self.progress.tasks[task].total
                self.progress.update(task, completed=total if r.ok else None,
                                     state=r.result)
