"""Reaching a running fleet, for the tools that talk to one (status, move, send, listen).

They take its Zenoh endpoints (and brick roles) from ``./fleet.yaml``, ``--fleet FILE``
or ``-e ENDPOINT`` (options.reach_options).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import time
from collections.abc import Iterator
from typing import Any

import zenoh

from nxtfleet.bridge.contract import keys
from nxtfleet.tool import CommandError, UsageError, zenoh_text

from ..config import FleetConfig, load_fleet
from ..fleet import Fleet, Unreachable, endpoints_of
from ..remote import NoReply, RemoteBrick
from .options import DEFAULT_FLEET, DEFAULT_ROUTER


def fleet_config(args: argparse.Namespace) -> FleetConfig | None:
    """The fleet file: --fleet, else ./fleet.yaml if there is one; None with -e only."""
    path = args.fleet
    if path is None:
        if DEFAULT_FLEET.is_file():
            path = DEFAULT_FLEET
        elif args.connect:
            return None
        else:
            raise UsageError(f"no {DEFAULT_FLEET} here: give --fleet FILE, or -e ENDPOINT "
                             f"(e.g. -e {DEFAULT_ROUTER})")
    return load_fleet(path)


def endpoints(args: argparse.Namespace, config: FleetConfig | None) -> str:
    """What this tool dials, as it dials it (``tls/…`` in a secured lab)."""
    return endpoints_of(config, args.connect)


def unreachable(args: argparse.Namespace, config: FleetConfig | None,
                error: Exception) -> CommandError:
    return CommandError(f"cannot open a Zenoh session to {endpoints(args, config)}: "
                        f"{zenoh_text(error)}")


@contextlib.contextmanager
def connected(args: argparse.Namespace, config: FleetConfig | None) -> Iterator[Fleet]:
    """A Fleet on its own session, closed on the way out (SIGTERM included)."""
    try:
        fleet = Fleet.connect(config, args.connect, name="cli", timeout=args.timeout)
    except zenoh.ZError as e:
        raise unreachable(args, config, e) from None
    except Unreachable as e:
        raise CommandError(str(e)) from None
    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        with fleet:
            yield fleet
    finally:
        signal.signal(signal.SIGTERM, previous)


def _exit_on_sigterm(*_: object) -> None:
    raise SystemExit(128 + signal.SIGTERM)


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


def down(names: str | list[str], args: argparse.Namespace, config: FleetConfig | None) -> str:
    """What every tool says of bricks that no bridge serves (not denied, not unknown)."""
    names = [names] if isinstance(names, str) else sorted(names)
    which = f"brick {names[0]!r} is" if len(names) == 1 else \
        "bricks " + ", ".join(map(repr, names)) + " are"
    tokens = ", ".join(keys.alive(n, "bridge") for n in names)
    return (f"{which} down: no bridge answered within {args.timeout:g} s at "
            f"{endpoints(args, config)} (is {tokens} up?)")


ROSTER_WAIT_S = 1.0  # with -e only: how long the liveliness roster may take to fill


def chosen(fleet: Fleet, named: list[str], args: argparse.Namespace,
           config: FleetConfig | None) -> list[str]:
    """The bricks a tool works on: those named (once each), else the fleet file's, else
    (-e only) every brick whose bridge is seen within ROSTER_WAIT_S; CommandError when
    that is none."""
    bricks = list(dict.fromkeys(named))
    if not bricks and fleet.config is not None:
        bricks = fleet.names()
    elif not bricks:
        deadline = time.monotonic() + ROSTER_WAIT_S
        with fleet.changed:
            while time.monotonic() < deadline:
                fleet.changed.wait(0.1)
        bricks = fleet.names()
    if not bricks:
        raise CommandError(f"no bridge answered at {endpoints(args, config)} (no "
                           f"nxt/*/@alive token in {ROSTER_WAIT_S:g} s)")
    return bricks


def check_brick(name: str, config: FleetConfig | None) -> None:
    """UsageError for a name that is no brick name, or not one of the fleet file's."""
    try:
        keys.check_brick(name)
        if config is not None:
            config.brick(name)
    except (KeyError, ValueError) as e:
        raise UsageError(e.args[0]) from None
