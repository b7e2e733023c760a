"""``nxtfleet status``: a table of the fleet's bricks, asked in parallel."""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from nxtfleet.bridge.contract import keys
from nxtfleet.bridge.protocol import NoActiveProgramError, NxtError
from nxtfleet.tool import CommandError, UsageError

from .. import ui
from ..fleet import Fleet
from ..remote import NoReply, RemoteBrick
from .options import describe, reach_options
from .reach import check_brick, connected, down, endpoints, fleet_config, reach

ROSTER_WAIT_S = 1.0  # how long the liveliness roster may take to fill
COLUMNS = ("brick", "alive", "link", "battery", "firmware", "round trip", "program",
           "telemetry")
MEETS = 0.9  # an achieved rate at least this part of the configured one is met


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Ask every brick of the fleet (the fleet file's plus any other bridge seen "
                "on Zenoh) for its state: liveliness tokens, link URL and type, battery, "
                "firmware, the link's median round trip and the running program. A brick "
                "whose bridge does not answer is shown as down.",
             "  nxtfleet status                       # the bricks of ./fleet.yaml\n"
             "  nxtfleet status arm base --fleet lab.yaml\n"
             "  nxtfleet status -e tcp/127.0.0.1:7447  # whatever answers there\n")
    p.add_argument("bricks", nargs="*", metavar="BRICK", help="only these bricks")
    reach_options(p)


def run(args: argparse.Namespace) -> int:
    config = fleet_config(args)
    declared = config.brick_names if config else []
    for name in args.bricks:
        try:
            keys.check_brick(name)
        except ValueError as e:
            raise UsageError(str(e)) from None
    wanted = list(dict.fromkeys(args.bricks)) or declared
    with connected(args, config) as fleet:
        deadline = time.monotonic() + min(ROSTER_WAIT_S, args.timeout)
        while True:  # the roster fills from the liveliness history
            roster = fleet.roster()
            left = deadline - time.monotonic()
            if left <= 0 or (wanted and all(roster.get(b) for b in wanted)):
                break
            with fleet.changed:
                fleet.changed.wait(min(0.1, left))
        if args.bricks:
            unknown = [b for b in wanted if config and b not in declared and b not in roster]
            if unknown:
                check_brick(unknown[0], config)
            names = wanted
        else:
            names = [*declared, *sorted(set(roster) - set(declared))]
        if not names:
            raise CommandError(f"no bridge answered at {endpoints(args, config)} (no "
                               f"nxt/*/@alive token in {ROSTER_WAIT_S:g} s)")
        denied = {n: why for n in names if (why := fleet.denial(keys.info(n)))}
        with ThreadPoolExecutor(max_workers=min(16, len(names))) as pool:
            rows = list(pool.map(lambda n: status_row(fleet, n, roster.get(n, set()),
                                                      args.timeout, n in denied), names))
    title = f"fleet {config.name}" if config else f"bricks at {endpoints(args, config)}"
    ui.table(title, COLUMNS, rows)
    for why in denied.values():
        ui.say(why)
    for row in rows:
        if row[-1] not in ("ok", "off", "-", "down", "denied"):
            ui.say(f"{row[0]}: telemetry below its configured rates ({row[-1]}): its link "
                   "carries no more beside commands; lower the brick's rates, or raise its "
                   "rates.share in the fleet file")
    if all(row[2] in ("down", "denied") for row in rows):
        if len(denied) == len(rows):
            raise CommandError(next(iter(denied.values())))
        raise CommandError(down([n for n in names if n not in denied], args, config))
    return 0


def _alive_text(tokens: set[str]) -> str:
    if {"bridge", "brick"} <= tokens:
        return "yes"
    if "bridge" in tokens:
        return "bridge only (link down)"
    if "brick" in tokens:
        return "brick"
    return "down"


def _firmware(info: dict[str, Any]) -> str:
    fw = info.get("firmware") or {}
    if "firmware_major" not in fw:
        return "-"
    return f"{fw['firmware_major']}.{fw['firmware_minor']:02d}"


def _short(e: Exception) -> str:
    return getattr(e, "error", None) or type(e).__name__


def status_row(fleet: Fleet, name: str, tokens: set[str], timeout: float,
               denied: bool = False) -> list[str]:
    brick = RemoteBrick(fleet.session, name, timeout=timeout)
    if denied:  # the lab's ACL: this principal may not see the brick at all
        return [name, "denied", *["denied"] * (len(COLUMNS) - 2)]
    if not tokens:  # not in the roster after waiting for it: no bridge serves the brick
        return [name, "down", *["down"] * (len(COLUMNS) - 2)]
    try:
        info = reach(brick, timeout)
    except NoReply:
        return [name, _alive_text(tokens), *["down"] * (len(COLUMNS) - 2)]
    link = f"{info.get('link', '?')} ({info['link_type']})" if info.get("link_type") else \
        str(info.get("link", "?"))
    rtt = (info.get("link_stats") or {}).get("rtt_ms_median")
    battery = program = "link down"
    if info.get("alive"):
        try:
            battery = f"{brick.get_battery_level()['voltage']} mV"
        except NxtError as e:
            battery = f"? ({_short(e)})"
        try:
            program = brick.get_current_program_name()["file_name"] or "-"
        except NoActiveProgramError:
            program = "-"
        except NxtError as e:
            program = f"? ({_short(e)})"
    seen = tokens | {"bridge"} | ({"brick"} if info.get("alive") else set())
    return [name, _alive_text(seen), link, battery, _firmware(info),
            f"{rtt:.2f} ms" if isinstance(rtt, int | float) else "-", program,
            telemetry_text(info)]


def telemetry_text(info: dict[str, Any]) -> str:
    """The streams whose achieved rate (or, before a window has passed, target) falls short
    of the configured one, as ``motor 1.4/10 Hz``; ``ok`` when none does, ``off``."""
    rates = (info.get("telemetry") or {}).get("rates")
    if rates is None:
        return "-"  # a bridge that does not say
    if not rates:
        return "off"
    short = []
    for name, r in rates.items():
        got = r["achieved"] if r.get("achieved") is not None else r["target"]
        if got < MEETS * r["configured"]:
            short.append(f"{name} {got:.2g}/{r['configured']:g} Hz")
    return ", ".join(short) or "ok"
