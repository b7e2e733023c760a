"""``nxtfleet send``: MESSAGEWRITE to an inbox (0..9) of a brick."""

from __future__ import annotations

import argparse

from nxtfleet.bridge.protocol import MESSAGE_TEXT
from nxtfleet.tool import UsageError

from .. import ui
from .options import describe, inbox, reach_options
from .reach import check_brick, connected, fleet_config, reach_or_fail


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "MESSAGEWRITE: put TEXT into inbox INBOX (0..9) of BRICK, as a program on "
                "the brick reads it (a program must be running). At most "
                f"{MESSAGE_TEXT} bytes; the NUL is added.",
             "  nxtfleet send arm 0 hello\n"
             "  nxtfleet send base 3 '01 ff 7f' --hex\n"
             "  nxtfleet send arm 0 hi -e tcp/127.0.0.1:7447\n")
    p.add_argument("brick", metavar="BRICK")
    p.add_argument("inbox", type=inbox, metavar="INBOX", help="0..9")
    p.add_argument("text", metavar="TEXT", help="the message (UTF-8 text, or hex with --hex)")
    p.add_argument("--hex", action="store_true", help="TEXT is the message's bytes in hex")
    reach_options(p)


def message(args: argparse.Namespace) -> str | bytes:
    """The message to send; UsageError when it is not one."""
    if args.hex:
        try:
            data = bytes.fromhex(args.text.replace(":", " "))
        except ValueError:
            raise UsageError(f"{args.text!r} is not hex, e.g. '01 ff 7f'") from None
        size = len(data)
    else:
        if "\x00" in args.text:
            raise UsageError("a message cannot contain a NUL character")
        size = len(args.text.encode("utf-8"))
    if size > MESSAGE_TEXT:
        raise UsageError(f"the message is {size} bytes; a mailbox message holds at most "
                         f"{MESSAGE_TEXT}")
    return data if args.hex else args.text


def run(args: argparse.Namespace) -> int:
    config = fleet_config(args)
    check_brick(args.brick, config)
    text = message(args)
    with connected(args, config) as fleet:
        reach_or_fail(fleet, args.brick, args)
        fleet.send(args.brick, args.inbox, text)
    ui.say("sent")
    return 0
