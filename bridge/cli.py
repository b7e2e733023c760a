"""``nxtfleet bridge``: one brick on the Zenoh network, until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import logging
import os

from ..tool import UsageError, until_signal
from . import zconf
from .contract import keys
from .link import LinkURLError, check_url
from .service import Bridge, Rates
from .service.budget import SHARE
from .service.gate import FLAG

log = logging.getLogger(__name__)
# Zenoh drops a message larger than this before it is reassembled: a flood of huge
# queries costs the bridge no memory (the JSON caps in protocol/jsonio.py sit far below)
MAX_ZENOH_MESSAGE = 1 << 20
SESSION = {"transport/link/rx/max_message_size": MAX_ZENOH_MESSAGE}


def ports(allowed: tuple[str, ...]):
    """An argparse type: comma-separated ports out of ``allowed``, or ``none``."""
    def parse(text: str) -> tuple[str, ...]:
        chosen = () if text == "none" else tuple(p.strip().upper() for p in text.split(","))
        bad = [p for p in chosen if p not in allowed]
        if bad:
            raise argparse.ArgumentTypeError(f"unknown port {bad[0]!r} (ports: "
                                             f"{', '.join(allowed)}, or none)")
        return chosen
    return parse


def share(text: str) -> float:
    """An argparse type: a fraction of the link's time, 0.05..1."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.05 <= value <= 1:
        raise argparse.ArgumentTypeError(f"must be between 0.05 and 1, got {text}")
    return value


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Serve one brick on Zenoh: nxt/BRICK/@cmd/<command>, nxt/BRICK/state/**, "
                     "nxt/BRICK/mailbox/<10..19>, liveliness nxt/BRICK/@alive/{bridge,brick}.")
    p.add_argument("--brick", required=True, help="brick name in keys: [A-Za-z0-9_-]+")
    p.add_argument("--link", required=True, metavar="URL",
                   help="sim[:NAME], usb[:ID], serial:PATH, bt:ADDRESS, tcp:HOST:PORT")
    zconf.add_arguments(p)
    p.add_argument("--timeout", type=float, default=1.0, help="link reply timeout, s")
    for name, default in (("motor", 10.0), ("sensor", 10.0), ("battery", 0.2), ("link", 1.0),
                          ("drain", 20.0), ("display", 0.0)):
        p.add_argument(f"--{name}-rate", type=float, default=default, metavar="HZ",
                       help=f"{name} telemetry rate (default {default:g} Hz, 0 = off)"
                       if name != "drain" else "mailbox drain sweeps per second "
                       f"(default {default:g})")
    p.add_argument("--telemetry-share", type=share, default=SHARE, metavar="FRACTION",
                   help="the most of the link's time telemetry samples may take; their rates "
                        f"are lowered to fit (default {SHARE:g}: the rest is kept for commands)")
    p.add_argument("--motors", type=ports(keys.MOTOR_KEYS), default=keys.MOTOR_KEYS,
                   metavar="A,B,C", help="motor ports to publish state of (default all; none)")
    p.add_argument("--sensors", type=ports(keys.SENSOR_KEYS), default=keys.SENSOR_KEYS,
                   metavar="1,2,3,4", help="sensor ports to publish (default all; none)")
    p.add_argument("--dead-man", choices=("brake", "float", "off"), default="brake",
                   help="what the motors a commander started do when the bridge cannot see "
                        "its liveliness token: it went, the bridge had no Zenoh contact for "
                        "the lease, or the bridge was frozen (default brake)")
    p.add_argument(FLAG, action="store_true",
                   help="serve the destructive system commands on their own keys "
                        "(@cmd/delete_user_flash, @cmd/boot, @cmd/bluetooth_factory_reset); "
                        "without it they are refused as forbidden")
    p.add_argument("--on-exit", choices=("brake", "float", "leave"), default="brake",
                   help="what the motors do when the bridge stops (default brake)")
    p.add_argument("--exit-with-parent", nargs="?", type=int, const=0, default=None,
                   metavar="PID", help="stop when the parent process (a supervisor) goes away; "
                   "with PID, when that process is no longer this one's parent (a supervisor "
                   "passes its own, so that one dying while this process starts is noticed)")


def run(args: argparse.Namespace) -> int:
    parent = args.exit_with_parent or os.getppid()
    try:
        keys.check_brick(args.brick)
        check_url(args.link)  # a sim: link's ?program= files must be there
    except (ValueError, LinkURLError) as e:
        raise UsageError(str(e)) from None
    rates = Rates(args.motor_rate, args.sensor_rate, args.battery_rate, args.link_rate,
                  args.drain_rate, args.motors, args.sensors, args.display_rate)

    with zconf.open_from_args(args, SESSION) as session:
        bridge = Bridge(session, args.brick, args.link, rates, args.timeout, args.dead_man,
                        args.on_exit, args.allow_destructive,
                        zconf.lease_s(zconf.from_args(args, SESSION)), args.telemetry_share)
        until_signal(bridge.stop_event)  # after zenoh.open, which installs its own
        try:
            bridge.start()
            print(f"bridge {args.brick!r} on {args.link} serving {keys.cmd(args.brick)}",
                  flush=True)
            while not bridge.stop_event.wait(0.5):
                if args.exit_with_parent is not None and os.getppid() != parent:
                    log.warning("the supervisor (pid %d) is gone; stopping", parent)
                    break
        except KeyboardInterrupt:
            pass
        finally:
            bridge.stop()
    return zconf.finish(0)
