"""``nxtfleet move``: a synchronized move of motors on one or more bricks."""

from __future__ import annotations

import argparse
import json
from typing import Any

from nxtfleet.tool import CommandError, UsageError

from .. import ui
from ..config import parse_move
from ..moves import MoveResult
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
    p.add_argument("--json", action="store_true",
                   help="the result as one JSON object: ok, error, skew_ms, duration_s and "
                        "per brick the degrees turned and how late its start was sent")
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
    if args.json:
        print(json.dumps(move_json(result), ensure_ascii=False), flush=True)
    else:
        ui.table("move", ["brick", "turned", "sent late", "result"], move_rows(result))
        skew = f"{result.skew_ms:.3f} ms" if result.skew_ms is not None else "-"
        latest = f", latest {result.latest} +{result.late_ms:.3f} ms" if result.latest else ""
        ui.say(f"start skew {skew}, {result.duration_s:.2f} s{latest}: "
               f"{'ok' if result.ok else 'failed'}")
    if not result.ok:
        raise CommandError(result.error or "failed")
    return 0


def move_json(result: MoveResult) -> dict[str, Any]:
    """The move as numbers and names: per brick its motors' degrees and lateness."""
    return {"ok": result.ok, "error": result.error, "skew_ms": result.skew_ms,
            "late_ms": result.late_ms, "latest": result.latest, "retries": result.retries,
            "duration_s": result.duration_s,
            "bricks": {b: {"turned": _turned(result, b), "late_ms": _late_ms(result, b),
                           "sync": result.starts.get(b, {}).get("result")}
                       for b in result.bricks}}


def move_rows(result: MoveResult) -> list[list[str]]:
    """One row per brick, so that a move of twelve stays readable."""
    rows = []
    for b in result.bricks:
        turned = ", ".join(f"{p} {d:+d}°" for p, d in _turned(result, b).items()) or "-"
        late = _late_ms(result, b)
        sync = result.starts.get(b, {})
        outcome = "ok" if result.ok else (
            f"failed: {sync['error']}" if sync.get("error") else "failed")
        rows.append([b, turned, f"{late:.3f} ms" if late is not None else "-", outcome])
    return rows


def _turned(result: MoveResult, brick: str) -> dict[str, int]:
    return {k.split(".", 1)[1]: v for k, v in result.tachos.items()
            if k.split(".", 1)[0] == brick}


def _late_ms(result: MoveResult, brick: str) -> float | None:
    late = result.starts.get(brick, {}).get("late_ns")
    return late / 1e6 if isinstance(late, int | float) else None
