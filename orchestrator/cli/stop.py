"""``nxtfleet stop``: the lab's stop button, for the whole fleet or some of its bricks."""

from __future__ import annotations

import argparse

from nxtfleet.tool import CommandError

from .. import ui
from ..remote import Denied, NoReply
from .options import describe, reach_options
from .reach import check_brick, connected, fleet_config


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Brake every motor of the fleet (or of the BRICKs named) at once: each "
                "bridge sends the brakes ahead of anything queued on its link and cancels "
                "the synchronized starts armed on it. --programs also stops the programs "
                "running on the bricks (first, so none turns a motor again). Exits 1 if a "
                "brick could not be stopped, naming it and why.",
             "  nxtfleet stop                  # every brick of ./fleet.yaml\n"
             "  nxtfleet stop arm base --programs\n"
             "  nxtfleet stop -e tcp/127.0.0.1:7447\n")
    p.add_argument("bricks", nargs="*", metavar="BRICK", help="only these bricks")
    p.add_argument("--programs", action="store_true", help="also stop the running programs")
    reach_options(p)


def run(args: argparse.Namespace) -> int:
    config = fleet_config(args)
    for name in args.bricks:
        check_brick(name, config)
    with connected(args, config) as fleet:
        if not args.bricks and config is None:
            fleet.wait_alive(timeout=min(1.0, args.timeout))  # -e only: whoever is seen
        result = fleet.stop(args.bricks or None, programs=args.programs)
    if not result.stopped and not result.failed:
        raise CommandError("no brick to stop: no bridge seen (is the fleet up?)")
    rows = [[name, ", ".join(r["braked"]), ", ".join(r["cancelled_syncs"]) or "-",
             "stopped" if r["program_stopped"] else "-"] for name, r in result.stopped.items()]
    rows += [[name, why(e), "-", "-"] for name, e in result.failed.items()]
    ui.table("stop", ["brick", "braked", "cancelled syncs", "program"], rows)
    if result.failed:
        raise CommandError(f"not stopped: {', '.join(result.failed)}")
    return 0


def why(error: Exception) -> str:
    if isinstance(error, Denied):
        return "denied by the lab's ACL"
    if isinstance(error, NoReply):
        return "down (no bridge answered)"
    return str(error)
