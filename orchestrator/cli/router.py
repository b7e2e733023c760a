"""``nxtfleet router``: a Zenoh router in this process, until Ctrl-C or SIGTERM."""

from __future__ import annotations

import argparse
from pathlib import Path

import zenoh

from nxtfleet.bridge import zconf
from nxtfleet.tool import CommandError, UsageError, until_signal, zenoh_text

from .options import DEFAULT_ROUTER, describe, endpoint


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Run a Zenoh router (multicast scouting off) until Ctrl-C or SIGTERM: "
                "bridges and clients on other hosts connect to it.",
             "  nxtfleet router                           # tcp/127.0.0.1:7447\n"
             "  nxtfleet router -l tcp/0.0.0.0:7447\n"
             "  nxtfleet router -l tcp/0.0.0.0:7447 -e tcp/192.168.1.20:7447\n"
             "  nxtfleet router -c router.json5\n")
    p.add_argument("-l", "--listen", action="append", default=[], type=endpoint,
                   metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER})")
    p.add_argument("-e", "--connect", action="append", default=[], type=endpoint,
                   metavar="ENDPOINT", help="another router to connect to (repeatable)")
    p.add_argument("-c", "--config", type=Path, default=None, metavar="ZENOH_CONFIG",
                   help="a Zenoh JSON5 config file (flags override it)")


def run(args: argparse.Namespace) -> int:
    # a config file keeps its own listen endpoints unless -l says otherwise
    listen_on = args.listen or ([] if args.config else [DEFAULT_ROUTER])
    if args.config is not None and not args.config.is_file():
        raise UsageError(f"no such Zenoh config file: {args.config}")
    try:
        conf = zconf.make_config("router", args.connect, listen_on, args.config)
    except (zenoh.ZError, ValueError, OSError) as e:
        raise UsageError(f"bad Zenoh settings: {zenoh_text(e)}") from None
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        raise CommandError(f"cannot start a router on {', '.join(listen_on) or args.config}: "
                           f"{zenoh_text(e)} (is something else listening there?)") from None
    with session:
        stop = until_signal()  # after zenoh.open
        extra = f", connecting to {', '.join(args.connect)}" if args.connect else ""
        where = ", ".join(listen_on) or f"the endpoints of {args.config}"
        print(f"router listening on {where}{extra}", flush=True)
        stop.wait()
    return 0
