"""``nxtfleet files [BRICK…]``: each brick's files, their sizes and its free flash."""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from nxtfleet.bridge.protocol import NxtError
from nxtfleet.tool import CommandError

from .. import ui
from ..fleet import Fleet
from .options import describe, reach_options
from .reach import check_brick, chosen, connected, fleet_config

COLUMNS = ("brick", "file", "size")


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "List the files on each brick of the running fleet (or the BRICKs given), "
                "newest first, with their sizes and each brick's free flash (as GET DEVICE "
                "INFO reports it: the firmware refreshes it at OPEN WRITE and DELETE, not "
                "at CLOSE).",
             "  nxtfleet files                  # every brick of ./fleet.yaml\n"
             "  nxtfleet files arm --json       # one JSON object per brick\n"
             "  nxtfleet files --pattern '*.rxe'\n")
    p.add_argument("bricks", nargs="*", metavar="BRICK", help="only these bricks")
    p.add_argument("--pattern", default="*.*",
                   help="FIND FIRST pattern: *.* (default), NAME.*, *.EXT or a name")
    p.add_argument("--json", action="store_true",
                   help="one JSON line per brick: {brick, files, free_flash} or {brick, error}")
    reach_options(p)


def listing(fleet: Fleet, name: str, pattern: str) -> dict[str, Any]:
    try:
        return {"brick": name, **fleet[name].files(pattern)}
    except NxtError as e:
        return {"brick": name, "error": str(e).removeprefix(f"{name}.list_files: ")}


def run(args: argparse.Namespace) -> int:
    config = fleet_config(args)
    for name in args.bricks:
        check_brick(name, config)
    with connected(args, config) as fleet:
        bricks = chosen(fleet, args.bricks, args, config)
        with ThreadPoolExecutor(max_workers=min(16, len(bricks))) as pool:
            lists = list(pool.map(lambda n: listing(fleet, n, args.pattern), bricks))
    if args.json:
        for one in lists:
            print(json.dumps(one), flush=True)
    else:
        rows: list[tuple[str, str, str]] = []
        for one in lists:
            if "error" in one:
                rows.append((one["brick"], "?", one["error"]))
                continue
            rows += [(one["brick"], f["file_name"], f"{f['file_size']} bytes")
                     for f in one["files"]]
            rows.append((one["brick"], "(free flash)", f"{one['free_flash']} bytes"))
        ui.table("files", COLUMNS, rows)
    failed = [one for one in lists if "error" in one]
    if failed:
        raise CommandError("; ".join(f"{one['brick']}: {one['error']}" for one in failed))
    return 0
