"""``nxtfleet status | move | send | listen | scan | router``: small tools for a fleet.

``status``, ``move``, ``send`` and ``listen`` talk to a running fleet: they take its
Zenoh endpoints (and brick roles) from ``./fleet.yaml``, ``--fleet FILE`` or
``-e ENDPOINT``. ``scan`` looks for bricks on USB and paired over Bluetooth;
``router`` runs a Zenoh router in this process.

Every failure is one message on stderr and an exit code: 2 for usage and fleet
file problems, 1 for what went wrong at run time (nothing answers, a brick's
error); never a traceback (``-v`` logs it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path
from typing import Any

import zenoh

from nxtfleet.bridge import zconf
from nxtfleet.bridge.contract import keys
from nxtfleet.bridge.protocol import MESSAGE_TEXT, NoActiveProgramError, NxtError

from . import ui
from .config import FleetConfig, FleetFileError, load_fleet, parse_move
from .fleet import Fleet, session_config
from .remote import NoReply, RemoteBrick

log = logging.getLogger(__name__)

DEFAULT_FLEET = Path("fleet.yaml")
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
ROSTER_WAIT_S = 1.0  # status: how long the liveliness roster may take to fill
LEGO_OUI = "00:16:53"  # the Bluetooth address prefix of every NXT
BLUETOOTHCTL_TIMEOUT_S = 3.0
SIM_USB_BRICKS = ("arm", "base")  # scan --usb-backend sim: these simulated bricks
USAGE, FAILED = 2, 1  # exit codes
_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x01|\x02")
_BT_DEVICE = re.compile(r"Device\s+([0-9A-Fa-f]{2}(?::[0-9A-Fa-f]{2}){5})\s*(.*)$")


class CommandError(Exception):
    """A failure to report as one line on stderr; ``code`` is the exit code."""

    def __init__(self, message: str, code: int = FAILED) -> None:
        super().__init__(message)
        self.code = code


# --- parsers ----------------------------------------------------------------------------


def _parser(sub: argparse._SubParsersAction, name: str, help: str, description: str,
            examples: str) -> argparse.ArgumentParser:
    return sub.add_parser(name, help=help, description=description,
                          epilog="examples:\n" + examples,
                          formatter_class=argparse.RawDescriptionHelpFormatter)


def _endpoint(text: str) -> str:
    if not zconf.ENDPOINT.match(text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a Zenoh endpoint PROTOCOL/ADDRESS, "
                                         "e.g. tcp/127.0.0.1:7447")
    return text


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be more than 0 seconds, got {text}")
    return value


def _milliseconds(text: str) -> float:
    try:
        return float(text)  # the range is the Move model's
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of milliseconds") from None


def _inbox(text: str) -> int:
    if not text.isdigit() or int(text) > 9:
        raise argparse.ArgumentTypeError(f"{text!r} is not an inbox: 0..9")
    return int(text)


def _count(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number of at least 1")
    return int(text)


def _fleet_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("reaching the fleet")
    g.add_argument("--fleet", type=Path, default=None, metavar="FILE",
                   help="fleet file: its zenoh endpoints and brick roles "
                        "(default ./fleet.yaml)")
    g.add_argument("-e", "--connect", action="append", default=[], type=_endpoint,
                   metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to instead of the fleet file's, e.g. "
                        "tcp/127.0.0.1:7447 (repeatable; the fleet file is then optional)")
    g.add_argument("--timeout", type=_seconds, default=5.0, metavar="S",
                   help="seconds to wait for each answer (default 5)")


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = _parser(sub, "status", "a table of the fleet's bricks: alive, link, battery, "
                "firmware, program",
                "Ask every brick of the fleet (the fleet file's plus any other bridge seen "
                "on Zenoh) for its state: liveliness tokens, link URL and type, battery, "
                "firmware, the link's median round trip and the running program. A brick "
                "whose bridge does not answer is shown as down.",
                "  nxtfleet status                       # the bricks of ./fleet.yaml\n"
                "  nxtfleet status arm base --fleet lab.yaml\n"
                "  nxtfleet status -e tcp/127.0.0.1:7447  # whatever answers there\n")
    p.add_argument("bricks", nargs="*", metavar="BRICK", help="only these bricks")
    _fleet_options(p)
    p.set_defaults(func=_guarded("status", status))

    p = _parser(sub, "move", "a synchronized move of motors on one or more bricks",
                "Run motors on one or more bricks, started together at one deadline, and "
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
    p.add_argument("--move-timeout", type=_seconds, default=None, metavar="S",
                   help="abort (and brake) if the motors are not done in S s (default 10)")
    p.add_argument("--lead", type=_milliseconds, default=None, metavar="MS",
                   help="each bridge queues its part at least MS before the start (default: "
                        "its own, from its link and how late its host has been waking)")
    p.add_argument("--max-late", type=_milliseconds, default=None, metavar="MS",
                   help="a bridge that would send more than MS after the start sends nothing "
                        "and the move aborts (default 5)")
    _fleet_options(p)
    p.set_defaults(func=_guarded("move", move))

    p = _parser(sub, "send", "write a message to an inbox (0..9) of a brick",
                "MESSAGEWRITE: put TEXT into inbox INBOX (0..9) of BRICK, as a program on "
                "the brick reads it (a program must be running). At most "
                f"{MESSAGE_TEXT} bytes; the NUL is added.",
                "  nxtfleet send arm 0 hello\n"
                "  nxtfleet send base 3 '01 ff 7f' --hex\n"
                "  nxtfleet send arm 0 hi -e tcp/127.0.0.1:7447\n")
    p.add_argument("brick", metavar="BRICK")
    p.add_argument("inbox", type=_inbox, metavar="INBOX", help="0..9")
    p.add_argument("text", metavar="TEXT", help="the message (UTF-8 text, or hex with --hex)")
    p.add_argument("--hex", action="store_true", help="TEXT is the message's bytes in hex")
    _fleet_options(p)
    p.set_defaults(func=_guarded("send", send))

    p = _parser(sub, "listen", "print mailbox messages and events as they arrive",
                "Subscribe and print one line per sample: time, key, payload (text when it "
                "is printable UTF-8, else hex), until Ctrl-C, --count or --duration. "
                "Default: every brick's response boxes (nxt/*/mailbox/*) and events "
                "(nxt/*/event/*). A PATTERN is BRICK (its mailboxes and events), "
                "BRICK/BOX (one response box 10..19, e.g. arm/10) or a key expression "
                "starting with nxt/, used as it is.",
                "  nxtfleet listen                      # all mailboxes and events\n"
                "  nxtfleet listen arm/10 --count 1     # wait for one message from arm\n"
                "  nxtfleet listen base --state --json  # base: everything, as JSON lines\n"
                "  nxtfleet listen 'nxt/*/state/battery' --duration 30\n")
    p.add_argument("patterns", nargs="*", metavar="PATTERN",
                   help="BRICK, BRICK/BOX or nxt/KEY/EXPR (default: all mailboxes and events)")
    p.add_argument("--state", action="store_true",
                   help="also the state telemetry (nxt/BRICK/state/**)")
    p.add_argument("--count", type=_count, default=None, metavar="N",
                   help="exit after N samples (exit 1 if --duration ends first)")
    p.add_argument("--duration", type=_seconds, default=None, metavar="S",
                   help="exit after S seconds")
    p.add_argument("--json", action="store_true",
                   help="one JSON object per line: time, t (Unix s), key, kind (put or delete), "
                        "text (UTF-8) or else hex")
    _fleet_options(p)
    p.set_defaults(func=_guarded("listen", listen))

    p = _parser(sub, "scan", "list NXT bricks on USB and paired over Bluetooth",
                "List the NXTs plugged in on USB (name, Bluetooth address, where on the "
                "bus, the link URL to put in fleet.yaml) and, on Linux, the NXTs paired "
                "over Bluetooth (from bluetoothctl). Opening a brick that a bridge already "
                "holds fails; its row says so.",
                "  nxtfleet scan\n")
    p.add_argument("--timeout", type=_seconds, default=1.0, metavar="S",
                   help="USB transfer timeout (default 1)")
    p.add_argument("--usb-backend", default=None, help=argparse.SUPPRESS)  # sim: for tests
    p.set_defaults(func=_guarded("scan", scan))

    p = _parser(sub, "router", "run a Zenoh router in this process",
                "Run a Zenoh router (multicast scouting off) until Ctrl-C or SIGTERM: "
                "bridges and clients on other hosts connect to it.",
                "  nxtfleet router                           # tcp/127.0.0.1:7447\n"
                "  nxtfleet router -l tcp/0.0.0.0:7447\n"
                "  nxtfleet router -l tcp/0.0.0.0:7447 -e tcp/192.168.1.20:7447\n"
                "  nxtfleet router -c router.json5\n")
    p.add_argument("-l", "--listen", action="append", default=[], type=_endpoint,
                   metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER})")
    p.add_argument("-e", "--connect", action="append", default=[], type=_endpoint,
                   metavar="ENDPOINT", help="another router to connect to (repeatable)")
    p.add_argument("-c", "--config", type=Path, default=None, metavar="ZENOH_CONFIG",
                   help="a Zenoh JSON5 config file (flags override it)")
    p.set_defaults(func=_guarded("router", router))


# --- shared -----------------------------------------------------------------------------


def _guarded(name: str, command: Callable[[argparse.Namespace], int]
             ) -> Callable[[argparse.Namespace], int]:
    """``command`` with every failure turned into one message on stderr and an exit code."""
    def run(args: argparse.Namespace) -> int:
        try:
            return command(args)
        except CommandError as e:
            code, message = e.code, str(e)
        except FleetFileError as e:
            code, message = USAGE, str(e)
        except NxtError as e:
            code, message = FAILED, str(e)
        except zenoh.ZError as e:
            code, message = FAILED, f"Zenoh: {zenoh_text(e)}"
        except BrokenPipeError:  # e.g. `nxtfleet listen | head`
            with contextlib.suppress(OSError):
                sys.stdout = open("/dev/null", "w")  # noqa: SIM115 - no flush error at exit
            return 0
        except Exception as e:
            log.info("nxtfleet %s failed", name, exc_info=True)
            code, message = FAILED, f"unexpected {type(e).__name__}: {e} (-v shows where)"
        print(f"nxtfleet {name}: {message}", file=sys.stderr, flush=True)
        return code
    return run


def fleet_config(args: argparse.Namespace) -> FleetConfig | None:
    """The fleet file: --fleet, else ./fleet.yaml if there is one; None with -e only."""
    path = args.fleet
    if path is None:
        if DEFAULT_FLEET.is_file():
            path = DEFAULT_FLEET
        elif args.connect:
            return None
        else:
            raise CommandError(f"no {DEFAULT_FLEET} here: give --fleet FILE, or -e ENDPOINT "
                               f"(e.g. -e {DEFAULT_ROUTER})", USAGE)
    return load_fleet(path)


def endpoints(args: argparse.Namespace, config: FleetConfig | None) -> str:
    z = config.zenoh if config else None
    return ", ".join(args.connect or ([*z.listen, *z.connect] if z else [])) or "-"


@contextlib.contextmanager
def connected(args: argparse.Namespace, config: FleetConfig | None) -> Iterator[Fleet]:
    """A Fleet on its own session, closed on the way out (SIGTERM included)."""
    try:
        fleet = Fleet.connect(config, args.connect, name="cli", timeout=args.timeout)
    except zenoh.ZError as e:
        raise CommandError(f"cannot open a Zenoh session to {endpoints(args, config)}: "
                           f"{zenoh_text(e)}") from None
    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        with fleet:
            yield fleet
    finally:
        signal.signal(signal.SIGTERM, previous)


def zenoh_text(e: Exception) -> str:
    """A Zenoh error without the Rust source locations it carries."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(e)).strip()


def _exit_on_sigterm(*_: object) -> None:
    raise SystemExit(128 + signal.SIGTERM)


def _stop_on_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` (installed after zenoh.open)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())


def reach(brick: RemoteBrick, timeout: float) -> dict[str, Any]:
    """The bridge's info, asked again while a fresh session still lacks the route to it
    (a get with no matching queryable ends at once); NoReply after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        try:
            return brick.info(timeout=max(left, 0.05))
        except NoReply:
            if deadline - time.monotonic() < 0.1:
                raise
            time.sleep(0.05)


def reach_or_fail(fleet: Fleet, name: str, args: argparse.Namespace) -> None:
    """reach() the brick's bridge; CommandError: denied by the lab's ACL, or down."""
    if why := fleet.denial(keys.info(name)):
        raise CommandError(why)
    try:
        reach(RemoteBrick(fleet.session, name, timeout=args.timeout), args.timeout)
    except NoReply:
        raise CommandError(down(name, args, fleet.config)) from None


def down(name: str, args: argparse.Namespace, config: FleetConfig | None) -> str:
    return (f"brick {name!r} is down: no bridge answered within {args.timeout:g} s at "
            f"{endpoints(args, config)} (is nxt/{name}/@alive/bridge up?)")


def _check_brick(name: str, config: FleetConfig | None) -> None:
    try:
        keys.check_brick(name)
        if config is not None:
            config.brick(name)
    except (KeyError, ValueError) as e:
        raise CommandError(e.args[0], USAGE) from None


# --- status -----------------------------------------------------------------------------


STATUS_COLUMNS = ("brick", "alive", "link", "battery", "firmware", "round trip", "program",
                  "telemetry")
MEETS = 0.9  # an achieved rate at least this part of the configured one is met


def status(args: argparse.Namespace) -> int:
    config = fleet_config(args)
    declared = config.brick_names if config else []
    for name in args.bricks:
        try:
            keys.check_brick(name)
        except ValueError as e:
            raise CommandError(str(e), USAGE) from None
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
                _check_brick(unknown[0], config)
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
    ui.table(title, STATUS_COLUMNS, rows)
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
        raise CommandError(f"no bridge answered at {endpoints(args, config)}")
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
        return [name, "denied", *["denied"] * (len(STATUS_COLUMNS) - 2)]
    if not tokens:  # not in the roster after waiting for it: no bridge serves the brick
        return [name, "down", *["down"] * (len(STATUS_COLUMNS) - 2)]
    try:
        info = reach(brick, timeout)
    except NoReply:
        return [name, _alive_text(tokens), *["down"] * (len(STATUS_COLUMNS) - 2)]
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


# --- move -------------------------------------------------------------------------------


def move(args: argparse.Namespace) -> int:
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
        raise CommandError(str(e), USAGE) from None
    bricks = sorted({t.brick for t in planned.targets})
    with connected(args, config) as fleet:
        if why := fleet.move_denial(planned):  # before waiting for bricks it may not see
            raise CommandError(why)
        missing = fleet.wait_alive(bricks, timeout=args.timeout)
        if missing:
            raise CommandError(f"down: not alive after {args.timeout:g} s: "
                               f"{', '.join(sorted(missing))}; nothing moved")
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


# --- send -------------------------------------------------------------------------------


def send(args: argparse.Namespace) -> int:
    config = fleet_config(args)
    _check_brick(args.brick, config)
    message: str | bytes
    if args.hex:
        try:
            message = bytes.fromhex(args.text.replace(":", " "))
        except ValueError:
            raise CommandError(f"{args.text!r} is not hex, e.g. '01 ff 7f'", USAGE) from None
        size = len(message)
    else:
        message = args.text
        if "\x00" in message:
            raise CommandError("a message cannot contain a NUL character", USAGE)
        size = len(message.encode("utf-8"))
    if size > MESSAGE_TEXT:
        raise CommandError(f"the message is {size} bytes; a mailbox message holds at most "
                           f"{MESSAGE_TEXT}", USAGE)
    with connected(args, config) as fleet:
        reach_or_fail(fleet, args.brick, args)
        fleet.send(args.brick, args.inbox, message)
    ui.say("sent")
    return 0


# --- listen -----------------------------------------------------------------------------


def listen_keys(patterns: list[str], state: bool) -> list[str]:
    """The key expressions to subscribe to; CommandError (usage) for a bad pattern."""
    out: list[str] = []
    bricks: list[str] = []
    for p in patterns:
        m = keys.BOX.match(p)
        if p.startswith(f"{keys.ROOT}/"):
            out.append(p)
        elif m:
            box = int(m.group(2))
            if box not in keys.RESPONSE_BOXES:
                raise CommandError(f"{p!r}: box {box} is not a response box (10..19); "
                                   "inboxes 0..9 are written to, never published", USAGE)
            out.append(keys.mailbox(m.group(1), box))
            bricks.append(m.group(1))
        elif keys.BRICK_NAME.match(p):
            out += [keys.mailbox(p, "*"), keys.event(p, "*")]
            bricks.append(p)
        else:
            raise CommandError(f"bad pattern {p!r}: expected BRICK, BRICK/BOX (e.g. arm/10) "
                               "or a key expression starting with nxt/", USAGE)
    if not patterns:
        out = [keys.mailbox("*", "*"), keys.event("*", "*")]
    if state:
        out += [keys.state(b) for b in dict.fromkeys(bricks or ["*"])]
    exprs = []
    for k in dict.fromkeys(out):
        try:
            exprs.append(zenoh.KeyExpr(k))
        except (zenoh.ZError, ValueError) as e:
            raise CommandError(f"bad key expression {k!r}: {e}", USAGE) from None
    # a key expression inside another would print its samples twice
    return [str(a) for i, a in enumerate(exprs)
            if not any(j != i and b.includes(a) and (not a.includes(b) or j < i)
                       for j, b in enumerate(exprs))]


def payload_text(data: bytes) -> str | None:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return None
    return text if text.isprintable() else None


def format_sample(t: float, key: str, kind: str, data: bytes, as_json: bool) -> str:
    when = datetime.fromtimestamp(t).strftime("%H:%M:%S.%f")[:-3]
    if as_json:
        try:
            text: str | None = data.decode("utf-8")
        except UnicodeDecodeError:
            text = None
        return json.dumps({"time": when, "t": round(t, 6), "key": key, "kind": kind,
                           "text": text, "hex": None if text is not None else data.hex()},
                          ensure_ascii=False)
    if kind == "delete":
        shown = "(deleted)"
    else:
        text = payload_text(data)
        shown = text if text is not None else f"hex {data.hex(' ')}"
    return f"{when}  {key}  {shown}"


def listen(args: argparse.Namespace) -> int:
    exprs = listen_keys(args.patterns, args.state)
    config = fleet_config(args)
    samples: queue.Queue[tuple[float, str, str, bytes]] = queue.Queue()

    def enqueue(sample: zenoh.Sample) -> None:  # Zenoh callback: enqueue only
        kind = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
        samples.put((time.time(), str(sample.key_expr), kind, sample.payload.to_bytes()))

    try:
        session = zenoh.open(session_config(config, args.connect))
    except zenoh.ZError as e:
        raise CommandError(f"cannot open a Zenoh session to {endpoints(args, config)}: "
                           f"{zenoh_text(e)}") from None
    stop = threading.Event()
    with session:
        _stop_on_signals(stop)
        for k in exprs:
            session.declare_subscriber(k, enqueue)
        print(f"listening on {', '.join(exprs)} at {endpoints(args, config)}",
              file=sys.stderr, flush=True)
        end = None if args.duration is None else time.monotonic() + args.duration
        n = 0
        while not stop.is_set() and (args.count is None or n < args.count):
            left = 0.1 if end is None else min(0.1, end - time.monotonic())
            if left <= 0:
                break
            try:
                item = samples.get(timeout=left)
            except queue.Empty:
                continue
            print(format_sample(*item, as_json=args.json), flush=True)
            n += 1
    if args.count is not None and n < args.count and not stop.is_set():
        raise CommandError(f"{n} of {args.count} samples in {args.duration:g} s")
    return 0


# --- scan -------------------------------------------------------------------------------


def _usb_backend(name: str | None) -> Any:
    if name is None:
        return None
    if name != "sim":
        raise CommandError(f"unknown USB backend {name!r} (only sim)", USAGE)
    from nxtfleet.bridge.sim.registry import wire_for
    from nxtfleet.bridge.sim.usb_backend import SimUsbBackend

    return SimUsbBackend([wire_for(n) for n in SIM_USB_BRICKS])


def usb_rows(bricks: list[dict[str, Any]]) -> list[list[str]]:
    names = [b.get("name") for b in bricks]
    rows = []
    for b in bricks:
        name = b.get("name")
        unique = name and names.count(name) == 1 and keys.BRICK_NAME.match(name)
        rows.append([name or "?", b.get("bt_address") or "?",
                     f"bus {b['bus']} address {b['address']}",
                     f"usb:{name}" if unique else b["url"],
                     b["error"] if b.get("error") else ""])
    return rows


def paired_nxts() -> tuple[list[tuple[str, str]], str | None]:
    """(address, name) of the NXTs bluetoothctl lists as paired; or why there are none."""
    if not sys.platform.startswith("linux"):
        return [], ("Bluetooth: listing paired bricks needs bluetoothctl (Linux); pair the "
                    "NXT in the system's Bluetooth settings and use bt:ADDRESS")
    exe = shutil.which("bluetoothctl")
    if exe is None:
        return [], "Bluetooth: bluetoothctl not found"
    why = "no answer"
    for argv in ([exe, "devices", "Paired"], [exe, "paired-devices"]):  # new, old BlueZ
        try:
            done = subprocess.run(argv, capture_output=True, text=True, errors="replace",
                                  stdin=subprocess.DEVNULL, timeout=BLUETOOTHCTL_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            return [], (f"Bluetooth: bluetoothctl did not answer in "
                        f"{BLUETOOTHCTL_TIMEOUT_S:g} s (is bluetoothd running?)")
        except OSError as e:
            return [], f"Bluetooth: cannot run bluetoothctl: {e.strerror}"
        out = _ANSI.sub("", done.stdout)
        if done.returncode != 0 or "Invalid command" in out:
            lines = (done.stderr or out).strip().splitlines()
            why = lines[-1] if lines else f"exit status {done.returncode}"
            continue
        found = []
        for line in out.splitlines():
            m = _BT_DEVICE.search(line)
            if m and m.group(1).upper().startswith(LEGO_OUI):
                found.append((m.group(1).upper(), m.group(2).strip()))
        return list(dict.fromkeys(found)), None
    return [], f"Bluetooth: bluetoothctl failed: {why}"


def scan(args: argparse.Namespace) -> int:
    from nxtfleet.bridge.link import LinkError
    from nxtfleet.bridge.link.usb import find_bricks

    backend = _usb_backend(args.usb_backend)
    try:
        bricks = find_bricks(backend, names=True, timeout=args.timeout)
        usb_problem = None
    except LinkError as e:
        bricks, usb_problem = [], str(e).removeprefix("usb: ")
    if bricks:
        rows = usb_rows(bricks)
        columns = ["name", "Bluetooth address", "USB", "link"]
        if any(r[-1] for r in rows):
            columns.append("note")
        else:
            rows = [r[:-1] for r in rows]
        ui.table("NXT bricks on USB", columns, rows)
    elif usb_problem:
        ui.say(f"USB: {usb_problem}")
    else:
        ui.say("USB: no NXT found (plugged in and switched on? On Linux a user needs the "
               "udev rule bridge/link/70-nxtfleet.rules)")
    paired, bt_problem = paired_nxts()
    if paired:
        ui.table("NXT bricks paired over Bluetooth", ["name", "Bluetooth address", "link"],
                 [[name or "?", address, f"bt:{address}"] for address, name in paired])
    elif bt_problem:
        ui.say(bt_problem)
    else:
        ui.say(f"Bluetooth: no paired NXT ({LEGO_OUI}:…); pair one with bluetoothctl "
               "(PIN 1234 by default)")
    if not bricks and not paired:
        ui.say("no brick found")
    return 0


# --- router -----------------------------------------------------------------------------


def router(args: argparse.Namespace) -> int:
    # a config file keeps its own listen endpoints unless -l says otherwise
    listen_on = args.listen or ([] if args.config else [DEFAULT_ROUTER])
    if args.config is not None and not args.config.is_file():
        raise CommandError(f"no such Zenoh config file: {args.config}", USAGE)
    try:
        conf = zconf.make_config("router", args.connect, listen_on, args.config)
    except (zenoh.ZError, ValueError, OSError) as e:
        raise CommandError(f"bad Zenoh settings: {zenoh_text(e)}", USAGE) from None
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        raise CommandError(f"cannot start a router on {', '.join(listen_on) or args.config}: "
                           f"{zenoh_text(e)} (is something else listening there?)") from None
    stop = threading.Event()
    with session:
        _stop_on_signals(stop)  # after zenoh.open
        extra = f", connecting to {', '.join(args.connect)}" if args.connect else ""
        where = ", ".join(listen_on) or f"the endpoints of {args.config}"
        print(f"router listening on {where}{extra}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0
