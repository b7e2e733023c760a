"""``nxtfleet move``: a synchronized move of motors on one or more bricks."""

from __future__ import annotations

import argparse
from typing import Any

from nxtfleet.tool import CommandError, UsageError

from .. import ui
from ..config import parse_move
from .options import describe, milliseconds, reach_options, seconds
from .reach import connected, down, fleet_config, reach_or_fail


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Run motors on one or more bricks, started together at one deadline, and "
                "wait until every motor has turned its degrees. TARGET is "
                "BRICK.MOTOR=DEGREES@POWER: MOTOR a port A, B or C or a motor role of the "
                "fleet file; the sign of DEGREES is the direction, POWER 1..100. Prints "
                "the measured start skew; exits 1 if the move failed (every motor of it "
                "is then braked).",
             "  nxtfleet move arm.A=360@75 base.B=-180@50\n"
             "  nxtfleet move arm.shoulder=90@40 --finish coast\n"
             "  nxtfleet move base.B=720@60 base.C=720@60 --sync -e tcp/127.0.0.1:7447\n")
    p.add_argument("targets", nargs="+", metavar="TARGET",
                   help="BRICK.PORT=DEGREES@POWER or BRICK.ROLE=DEGREES@POWER")
    p.add_argument("--finish", choices=("brake", "coast", "ramp"), default="brake",
                   help="how the motors stop: brake (default), coast, or ramp down")
    p.add_argument("--sync", action="store_true",
                   help="regulate two motors of one brick together (MOTOR_SYNC), "
                        "e.g. the wheels of a base")
    p.add_argument("--move-timeout", type=seconds, default=None, metavar="S",
                   help="abort (and brake) if the motors are not done in S s (default 10)")
    p.add_argument("--lead", type=milliseconds, default=None, metavar="MS",
                   help="each bridge queues its part at least MS before the start (default: "
                        "its own, from its link and how late its host has been waking)")
    p.add_argument("--max-late", type=milliseconds, default=None, metavar="MS",
                   help="a bridge that would send more than MS after the start sends nothing "
                        "and the move aborts (default 5)")
    reach_options(p)


def run(args: argparse.Namespace) -> int:
    config = fleet_config(args)
    options: dict[str, Any] = {"finish": args.finish, "sync": args.sync}
    if args.move_timeout is not None:
        options["timeout"] = args.move_timeout
    if args.lead is not None:
        options["lead_ms"] = args.lead
    if args.max_late is not None:
        options["max_late_ms"] = args.max_late
    try:
        planned = parse_move(args.targets, config, **options)  # config None: ports only
    except ValueError as e:
        raise UsageError(str(e)) from None
    bricks = sorted({t.brick for t in planned.targets})
    with connected(args, config) as fleet:
        if why := fleet.move_denial(planned):  # before waiting for bricks it may not see
            raise CommandError(why)
        missing = fleet.wait_alive(bricks, timeout=args.timeout, quiet=True)  # said below
        if missing:
            raise CommandError(f"{down(sorted(missing), args, config)}; nothing moved")
        for name in bricks:
            reach_or_fail(fleet, name, args)
        result = fleet.move(planned)
    detail = "ok" if result.ok else "failed"
    if result.ok and result.tachos:
        detail += " (" + ", ".join(f"{k} {v:+d}°" for k, v in result.tachos.items()) + ")"
    ui.table("move", ["bricks", "start skew", "duration", "result", "latest"],
             [[", ".join(result.bricks),
               f"{result.skew_ms:.3f} ms" if result.skew_ms is not None else "-",
               f"{result.duration_s:.2f} s", detail,
               f"{result.latest} +{result.late_ms:.3f} ms" if result.latest else "-"]])
    if not result.ok:
        raise CommandError(result.error or "failed")
    return 0
