"""``nxtfleet status``: a table of the fleet's bricks (or JSON), asked in parallel."""

from __future__ import annotations

import argparse
import json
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
from .reach import ROSTER_WAIT_S, check_brick, connected, down, endpoints, fleet_config, reach

COLUMNS = ("brick", "alive", "link", "battery", "firmware", "round trip", "program",
           "telemetry")
MEETS = 0.9  # an achieved rate at least this part of the configured one is met


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Ask every brick of the fleet (the fleet file's plus any other bridge seen "
                "on Zenoh) for its state: liveliness tokens, link URL and type, battery, "
                "firmware, the link's median round trip and the running program. A brick "
                "whose bridge does not answer is shown as down. In a secured lab only the "
                "bricks the principal may see are listed (unless named).",
             "  nxtfleet status                       # the bricks of ./fleet.yaml\n"
             "  nxtfleet status arm base --fleet lab.yaml\n"
             "  nxtfleet status -e tcp/127.0.0.1:7447  # whatever answers there\n"
             "  nxtfleet status --json | jq '.bricks[].battery_mv'\n")
    p.add_argument("bricks", nargs="*", metavar="BRICK", help="only these bricks")
    p.add_argument("--json", action="store_true",
                   help="one JSON object: the fleet, its endpoints and a list of bricks "
                        "(numbers in their units: battery_mv, rtt_ms; null when unknown)")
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
        hidden = {n for n in [*declared, *args.bricks] if fleet.denial(keys.info(n))}
        deadline = time.monotonic() + min(ROSTER_WAIT_S, args.timeout)
        while True:  # the roster fills from the liveliness history
            roster = fleet.roster()
            left = deadline - time.monotonic()
            if left <= 0 or (wanted and all(roster.get(b) for b in wanted if b not in hidden)):
                break
            with fleet.changed:
                fleet.changed.wait(min(0.1, left))
        if args.bricks:
            unknown = [b for b in wanted if config and b not in declared and b not in roster]
            if unknown:
                check_brick(unknown[0], config)
            names = wanted
        else:  # the bricks this principal may see (a lab's ACL hides the others)
            names = [n for n in [*declared, *sorted(set(roster) - set(declared))]
                     if n not in hidden]
        if not names:
            if hidden:
                raise CommandError(fleet.denial(keys.info(next(iter(sorted(hidden))))))
            raise CommandError(f"no bridge answered at {endpoints(args, config)} (no "
                               f"nxt/*/@alive token in {ROSTER_WAIT_S:g} s)")
        denied = {n: why for n in names if (why := fleet.denial(keys.info(n)))}
        with ThreadPoolExecutor(max_workers=min(16, len(names))) as pool:
            states = list(pool.map(lambda n: brick_state(fleet, n, roster.get(n, set()),
                                                         args.timeout, n in denied), names))
    where = endpoints(args, config)
    if args.json:
        print(json.dumps({"fleet": config.name if config else None, "endpoints": where,
                          "bricks": states}, ensure_ascii=False), flush=True)
    else:
        title = f"fleet {config.name} at {where}" if config else f"bricks at {where}"
        rows = [row(s) for s in states]
        ui.table(title, COLUMNS, rows)
        for why in denied.values():
            ui.say(why)
        for s, r in zip(states, rows, strict=True):
            if r[-1] not in ("ok", "off", "-", "down", "denied"):
                ui.say(f"{r[0]}: telemetry below its configured rates ({r[-1]}): "
                       + shortfall_cause(s["telemetry"]))
    if all(s["alive"] in ("down", "denied") for s in states):
        if len(denied) == len(states):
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


def _firmware(info: dict[str, Any]) -> str | None:
    fw = info.get("firmware") or {}
    if "firmware_major" not in fw:
        return None
    return f"{fw['firmware_major']}.{fw['firmware_minor']:02d}"


def _short(e: Exception) -> str:
    return getattr(e, "error", None) or type(e).__name__


def brick_state(fleet: Fleet, name: str, tokens: set[str], timeout: float,
                denied: bool = False) -> dict[str, Any]:
    """One brick, as JSON-ready values: ``alive`` (yes, down, denied, bridge only …),
    the link, battery_mv, firmware, rtt_ms, program; ``errors`` {field: why} for a field
    the brick would not give."""
    state: dict[str, Any] = {"brick": name, "alive": "down", "tokens": sorted(tokens),
                             "link": None, "link_type": None, "link_alive": False,
                             "battery_mv": None, "firmware": None, "rtt_ms": None,
                             "program": None, "telemetry": None, "errors": {}}
    if denied:  # the lab's ACL: this principal may not see the brick at all
        return {**state, "alive": "denied"}
    if not tokens:  # not in the roster after waiting for it: no bridge serves the brick
        return state
    brick = RemoteBrick(fleet.session, name, timeout=timeout)
    try:
        info = reach(brick, timeout)
    except NoReply:
        return {**state, "alive": _alive_text(tokens)}
    rtt = (info.get("link_stats") or {}).get("rtt_ms_median")
    state.update(link=info.get("link"), link_type=info.get("link_type"),
                 link_alive=bool(info.get("alive")), firmware=_firmware(info),
                 rtt_ms=rtt if isinstance(rtt, int | float) else None)
    if info.get("alive"):
        try:
            state["battery_mv"] = brick.get_battery_level()["voltage"]
        except NxtError as e:
            state["errors"]["battery"] = _short(e)
        try:
            state["program"] = brick.get_current_program_name()["file_name"] or None
        except NoActiveProgramError:
            pass
        except NxtError as e:
            state["errors"]["program"] = _short(e)
    seen = tokens | {"bridge"} | ({"brick"} if info.get("alive") else set())
    state["alive"] = _alive_text(seen)
    state["telemetry"] = (info.get("telemetry") or {}).get("rates")  # per stream, if it says
    return state


def row(s: dict[str, Any]) -> list[str]:
    """A brick's state as the table shows it."""
    if s["alive"] == "denied" or s["link"] is None:
        word = "denied" if s["alive"] == "denied" else "down"
        return [s["brick"], s["alive"], *[word] * (len(COLUMNS) - 2)]
    link = f"{s['link']} ({s['link_type']})" if s["link_type"] else str(s["link"])

    def value(field: str, text: str | None) -> str:
        if not s["link_alive"]:
            return "link down"
        why = s["errors"].get(field)
        return f"? ({why})" if why else text or "-"

    return [s["brick"], s["alive"], link,
            value("battery", f"{s['battery_mv']} mV" if s["battery_mv"] is not None else None),
            s["firmware"] or "-", f"{s['rtt_ms']:.2f} ms" if s["rtt_ms"] is not None else "-",
            value("program", s["program"]), telemetry_text(s["telemetry"])]


def shortfall_cause(rates: dict[str, Any]) -> str:
    """Why telemetry falls short: the link's budget cut a stream's target, or the bridge
    does not keep up with targets its link allows (a host short of CPU)."""
    if any(r["target"] < MEETS * r["configured"] for r in rates.values()):
        return ("its link carries no more beside commands; lower the brick's rates, or "
                "raise its rates.share in the fleet file")
    return ("the link has room for the configured rates, but the bridge samples slower: "
            "is its host short of CPU?")


def telemetry_text(rates: dict[str, Any] | None) -> str:
    """The streams whose achieved rate (or target, where none is measured: too early, or a
    slow stream) falls short of the configured one, as ``motor 1.4/10 Hz``; ``ok`` when
    none does, ``off``."""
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
