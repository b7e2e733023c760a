"""``nxtfleet listen``: print mailbox messages and events (and state) as they arrive."""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from datetime import datetime

import zenoh

from nxtfleet.bridge.contract import keys
from nxtfleet.bridge.contract.mailbox import message_text, shown
from nxtfleet.tool import CommandError, UsageError, until_signal

from ..fleet import Unreachable, open_reaching, principal_of, session_config
from ..lab import acl
from .options import count, describe, reach_options, seconds
from .reach import check_brick, endpoints, fleet_config, unreachable

JSON = zenoh.Encoding.APPLICATION_JSON  # what bridges publish state and events as


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Subscribe and print one line per sample: time, key, payload (text when it "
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
    p.add_argument("--count", type=count, default=None, metavar="N",
                   help="exit after N samples (exit 1 if --duration ends first)")
    p.add_argument("--duration", type=seconds, default=None, metavar="S",
                   help="exit after S seconds")
    p.add_argument("--json", action="store_true",
                   help="one JSON object per line: time, t (Unix s), key, kind (put or "
                        "delete), and the payload as value (a JSON payload: state, events), "
                        "text (printable UTF-8) or hex")
    reach_options(p)


def listen_keys(patterns: list[str], state: bool) -> list[str]:
    """The key expressions to subscribe to; UsageError for a bad pattern."""
    out: list[str] = []
    bricks: list[str] = []
    for p in patterns:
        m = keys.BOX.match(p)
        if p.startswith(f"{keys.ROOT}/"):
            out.append(p)
        elif m:
            box = int(m.group(2))
            if box not in keys.RESPONSE_BOXES:
                raise UsageError(f"{p!r}: box {box} is not a response box (10..19); "
                                 "inboxes 0..9 are written to, never published")
            out.append(keys.mailbox(m.group(1), box))
            bricks.append(m.group(1))
        elif keys.BRICK_NAME.match(p):
            out += [keys.mailbox(p, "*"), keys.event(p, "*")]
            bricks.append(p)
        else:
            raise UsageError(f"bad pattern {p!r}: expected BRICK, BRICK/BOX (e.g. arm/10) "
                             "or a key expression starting with nxt/")
    if not patterns:
        out = [keys.mailbox("*", "*"), keys.event("*", "*")]
    if state:
        out += [keys.state(b) for b in dict.fromkeys(bricks or ["*"])]
    exprs = []
    for k in dict.fromkeys(out):
        try:
            exprs.append(zenoh.KeyExpr(k))
        except (zenoh.ZError, ValueError) as e:
            raise UsageError(f"bad key expression {k!r}: {e}") from None
    # a key expression inside another would print its samples twice
    return [str(a) for i, a in enumerate(exprs)
            if not any(j != i and b.includes(a) and (not a.includes(b) or j < i)
                       for j, b in enumerate(exprs))]


def format_sample(t: float, key: str, kind: str, data: bytes, as_json: bool,
                  is_json: bool = False) -> str:
    """One line: a mailbox message as text or hex; a JSON payload (state, events) as it is,
    or with ``as_json`` as the line's ``value`` (its numbers and names, not a string)."""
    when = datetime.fromtimestamp(t).strftime("%H:%M:%S.%f")[:-3]
    value = None
    if is_json and kind == "put":
        try:
            value = json.loads(data)
        except ValueError:
            is_json = False
    text = None if is_json else message_text(data)
    if as_json:
        return json.dumps({"time": when, "t": round(t, 6), "key": key, "kind": kind,
                           "value": value, "text": text,
                           "hex": data.hex() if text is None and value is None else None},
                          ensure_ascii=False)
    if kind == "delete":
        return f"{when}  {key}  (deleted)"
    return f"{when}  {key}  {data.decode() if is_json else shown(data)}"


def run(args: argparse.Namespace) -> int:
    exprs = listen_keys(args.patterns, args.state)
    config = fleet_config(args)
    access = None
    if config is not None and (who := principal_of(config)) is not None:
        access = acl.Access(config, who)  # a secured lab: what this principal may receive
    for p in args.patterns:  # BRICK or BRICK/BOX: one of the fleet file's bricks
        if not p.startswith(f"{keys.ROOT}/"):
            brick = p.partition("/")[0]
            check_brick(brick, config)
            if access and (why := access.receive_denial(keys.mailbox(brick, 10))):
                raise CommandError(why)
    samples: queue.Queue[tuple[float, str, str, bytes, bool]] = queue.Queue()

    def enqueue(sample: zenoh.Sample) -> None:  # Zenoh callback: enqueue only
        kind = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
        samples.put((time.time(), str(sample.key_expr), kind, sample.payload.to_bytes(),
                     sample.encoding == JSON))

    try:
        session = open_reaching(session_config(config, args.connect), endpoints(args, config))
    except zenoh.ZError as e:
        raise unreachable(args, config, e) from None
    except Unreachable as e:
        raise CommandError(str(e)) from None
    with session:
        stop = until_signal()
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
            t, key, kind, data, is_json = item
            print(format_sample(t, key, kind, data, args.json, is_json), flush=True)
            n += 1
    if args.count is not None and n < args.count and not stop.is_set():
        raise CommandError(f"{n} of {args.count} samples in {args.duration:g} s")
    return 0
