"""Arguments the tools share: argparse types, the fleet file, how to reach a running fleet.

Light on purpose (argparse and the standard library): every tool's parser uses it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_FLEET = Path("fleet.yaml")
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


def describe(p: argparse.ArgumentParser, description: str, examples: str = "") -> None:
    """A tool's description and, when given, its examples (kept as written)."""
    p.description = description
    if examples:
        p.epilog = "examples:\n" + examples
        p.formatter_class = argparse.RawDescriptionHelpFormatter


# --- argparse types -------------------------------------------------------------------------


def endpoint(text: str) -> str:
    from nxtfleet.bridge.zconf import ENDPOINT  # zenoh, only for a tool given -e or -l

    if not ENDPOINT.match(text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a Zenoh endpoint PROTOCOL/ADDRESS, "
                                         "e.g. tcp/127.0.0.1:7447")
    return text


def seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be more than 0 seconds, got {text}")
    return value


def milliseconds(text: str) -> float:
    """An argparse type: a number of milliseconds (its range is the model's)."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of milliseconds") from None


def inbox(text: str) -> int:
    if not text.isdigit() or int(text) > 9:
        raise argparse.ArgumentTypeError(f"{text!r} is not an inbox: 0..9")
    return int(text)


def port(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a TCP port: 1..65535")
    return int(text)


def count(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number of at least 1")
    return int(text)


# --- the fleet --------------------------------------------------------------------------------


def fleet_file(p: argparse.ArgumentParser, positional: bool = True) -> None:
    """The fleet file a tool starts or writes for (``up``, ``run``, ``lab init``)."""
    help = f"fleet file (default ./{DEFAULT_FLEET})"
    if positional:
        p.add_argument("fleet", nargs="?", type=Path, default=DEFAULT_FLEET, help=help)
    else:
        p.add_argument("--fleet", type=Path, default=DEFAULT_FLEET, metavar="FILE", help=help)


def reach_options(p: argparse.ArgumentParser) -> None:
    """How a tool reaches a running fleet: its fleet file, or endpoints (reach.py reads
    them)."""
    g = p.add_argument_group("reaching the fleet")
    g.add_argument("--fleet", type=Path, default=None, metavar="FILE",
                   help="fleet file: its zenoh endpoints and brick roles "
                        f"(default ./{DEFAULT_FLEET})")
    g.add_argument("-e", "--connect", action="append", default=[], type=endpoint,
                   metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to instead of the fleet file's, e.g. "
                        f"{DEFAULT_ROUTER} (repeatable; the fleet file is then optional)")
    g.add_argument("--timeout", type=seconds, default=5.0, metavar="S",
                   help="seconds to wait for each answer (default 5)")
