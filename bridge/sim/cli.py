"""``nxtfleet sim``: run one simulated brick behind a pty and/or a TCP endpoint."""

from __future__ import annotations

import argparse
import logging

from ...tool import CommandError, UsageError, until_signal
from ..link import LinkURLError
from ..link.tcp import split_host_port
from .endpoints import Endpoint, PtyEndpoint, TcpEndpoint
from .flashstore import FlashStore, FlashStoreError
from .programs import read_program
from .registry import wire_for
from .wire import PROFILES

log = logging.getLogger(__name__)


def host_port(text: str) -> tuple[str, int]:
    try:
        return split_host_port("--tcp", text, listen=True)
    except LinkURLError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Run a simulated NXT brick, faithful to LEGO firmware 1.29, until "
                     "Ctrl-C. With neither --pty nor --tcp it opens a pty and prints its path.")
    p.add_argument("--name", default="NXT", help="brick name (GET_DEVICE_INFO), default NXT")
    p.add_argument("--pty", metavar="LINK", nargs="?", const="",
                   help="serve a pty with Bluetooth framing; LINK becomes a symlink to it")
    p.add_argument("--tcp", metavar="HOST:PORT", type=host_port,
                   help="serve the nxt-server protocol (nxt-python's socket backend); port 0 "
                        "picks a free one")
    p.add_argument("--profile", choices=sorted(PROFILES), default="none",
                   help="latency profile of the link (default none: as fast as the host)")
    p.add_argument("--seed", type=int, default=0, help="seed for jitter and faults")
    p.add_argument("--distance", type=int, default=255, metavar="CM",
                   help="what the ultrasonic sensor on S4 sees, in cm (default 255: nothing)")
    p.add_argument("--journal", metavar="FILE",
                   help="append every telegram's arrival at the firmware to FILE "
                        "(lines: WALL_NS HEX), e.g. to measure start skew")
    p.add_argument("--flash", metavar="DIR",
                   help="keep the brick's files and name in DIR/flash.json across restarts "
                        "(created with the default programs if new)")
    p.add_argument("--program", metavar="FILE", action="append", default=[],
                   help="preload an .rxe file into the brick's flash, replacing a file of the "
                        "same name (repeatable; with --flash it stays)")


def run(args: argparse.Namespace) -> int:
    store = kept = None
    if args.flash is not None:
        try:
            store = FlashStore(args.flash)
            kept = store.load()
        except FlashStoreError as e:
            raise UsageError(f"--flash {e}") from None
    try:
        programs = dict(read_program(path) for path in args.program)
        wire = wire_for(args.name, profile=args.profile, seed=args.seed, journal=args.journal,
                        programs=programs, **({"flash": kept[1]} if kept else {}))
    except ValueError as e:  # unreadable, not a program, or no room in the flash
        raise UsageError(f"--program: {e}") from None
    brick = wire.brick
    brick.ultrasonic.distance_cm = args.distance
    if store is not None:
        brick.name = kept[0] if kept else brick.name  # a name SET BRICK NAME gave it
        brick.system.store = store
        store.save(brick.name, brick.system.flash)
    endpoints: list[Endpoint] = []
    if args.pty is not None or args.tcp is None:
        pty = PtyEndpoint(wire, args.pty or None)
        endpoints.append(pty)
        print(f"pty {pty.path}" + (f" (link {args.pty})" if args.pty else ""), flush=True)
    if args.tcp is not None:
        try:
            tcp = TcpEndpoint(wire, *args.tcp)
        except OSError as e:
            raise CommandError(f"cannot listen on {args.tcp[0]}:{args.tcp[1]}: {e}") from None
        endpoints.append(tcp)
        print(f"tcp {tcp.address}", flush=True)
    for endpoint in endpoints:
        endpoint.start()
    stop = until_signal()  # before the ready line: a SIGTERM right after it is a clean stop
    print(f"sim {brick.name!r} ready (profile {args.profile})", flush=True)
    stop.wait()
    for endpoint in endpoints:
        endpoint.close()
    return 0
