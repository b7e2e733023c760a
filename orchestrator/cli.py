"""The ``nxtfleet`` command line."""

from __future__ import annotations

import argparse
import logging
import sys

from nxtfleet.bridge import cli as bridge_cli
from nxtfleet.bridge import gateway
from nxtfleet.bridge.sim import cli as sim_cli

from . import commands, lab, up, viewer


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nxtfleet",
        description="Drive a fleet of LEGO MINDSTORMS NXT bricks over Zenoh.")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    sim_cli.add_parser(sub)
    bridge_cli.add_parser(sub)
    gateway.add_parser(sub)
    up.add_parsers(sub)
    viewer.add_parser(sub)
    commands.add_parsers(sub)
    lab.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
