"""``nxtfleet rm BRICK FILE…``: delete files on a brick."""

from __future__ import annotations

import argparse

from nxtfleet.bridge.protocol import NxtError, Status, StatusError
from nxtfleet.tool import CommandError

from .. import ui
from .options import describe, reach_options
from .reach import check_brick, connected, fleet_config, reach_or_fail


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Delete FILEs on BRICK (DELETE). A file that is not there is reported and "
                "makes the exit code 1; a program running from a file is stopped first "
                "only with --stop (else the brick answers that the file is busy).",
             "  nxtfleet rm arm old.rxe data.rdt\n"
             "  nxtfleet rm arm line.rxe --stop\n")
    p.add_argument("brick", metavar="BRICK")
    p.add_argument("files", nargs="+", metavar="FILE", help="names on the brick")
    p.add_argument("--stop", action="store_true",
                   help="stop the running program if it is one of the FILEs")
    reach_options(p)


def run(args: argparse.Namespace) -> int:
    config = fleet_config(args)
    check_brick(args.brick, config)
    problems: list[str] = []
    with connected(args, config) as fleet:
        reach_or_fail(fleet, args.brick, args)
        brick = fleet[args.brick]
        for name in dict.fromkeys(args.files):
            try:
                deleted = brick.delete(name, stop=args.stop)
            except StatusError as e:
                hint = " (a program runs from it: --stop stops it first)" \
                    if e.status == Status.FILE_IS_BUSY and not args.stop else ""
                problems.append(f"{name}: {e.message.lower()}{hint}")
                continue
            except NxtError as e:
                problems.append(f"{name}: {str(e).removeprefix(f'{args.brick}.delete_file: ')}")
                continue
            if deleted:
                ui.say(f"{args.brick}: deleted {name}")
            else:
                problems.append(f"{name}: no such file")
    if problems:
        raise CommandError(f"{args.brick}: " + "; ".join(problems))
    return 0
