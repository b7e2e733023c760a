"""``nxtfleet rename BRICK NAME``: SET BRICK NAME."""

from __future__ import annotations

import argparse

from nxtfleet.bridge.protocol import NxtError, ValidationError, coerce_fields, command
from nxtfleet.tool import CommandError, UsageError

from .. import ui
from .options import describe, reach_options
from .reach import check_brick, connected, fleet_config, reach_or_fail

SHOWN = 15  # GET DEVICE INFO's name field; nxt-python sends at most 14 characters


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Give BRICK a new name (SET BRICK NAME): GET DEVICE INFO shows it at once, "
                "and `nxtfleet scan` finds the brick by it. BRICK stays the fleet's name for "
                "the brick (its Zenoh keys); NAME is what the brick calls itself "
                f"(at most {SHOWN} characters).",
             "  nxtfleet rename arm ARM-1\n")
    p.add_argument("brick", metavar="BRICK")
    p.add_argument("name", metavar="NAME", help="the brick's new name")
    reach_options(p)


def run(args: argparse.Namespace) -> int:
    config = fleet_config(args)
    check_brick(args.brick, config)
    try:
        if not args.name or len(args.name.encode("latin-1")) > SHOWN:
            raise ValidationError("rename", "NAME", f"{len(args.name)} characters; 1 to "
                                  f"{SHOWN}")
        coerce_fields(command("set_brick_name"), {"brick_name": args.name})
    except (ValidationError, UnicodeEncodeError) as e:
        raise UsageError(f"{args.name!r}: {e}") from None
    with connected(args, config) as fleet:
        reach_or_fail(fleet, args.brick, args)
        brick = fleet[args.brick]
        try:
            brick.set_brick_name(brick_name=args.name)
            shown = brick.get_device_info()["brick_name"]
        except NxtError as e:
            raise CommandError(str(e)) from None
    if shown != args.name:
        raise CommandError(f"{args.brick}: set {args.name!r}, but the brick reports "
                           f"{shown!r}")
    ui.say(f"{args.brick}: the brick is now named {shown!r}")
    return 0
