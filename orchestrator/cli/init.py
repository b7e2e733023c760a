"""``nxtfleet init [DIR]``: a commented starter fleet.yaml, for the bricks ``scan`` finds
or, when it finds none, the simulated default fleet (the repository's fleet.yaml is the
same file), so that ``nxtfleet up`` runs at once, from an installed wheel too."""

from __future__ import annotations

import argparse
import re
from datetime import date
from pathlib import Path

from nxtfleet.bridge.protocol.vocab import SENSOR_KINDS
from nxtfleet.tool import CommandError, UsageError

from .. import ui
from ..config import load_fleet
from .options import DEFAULT_FLEET, describe, seconds
from .scan import find_usb, paired_nxts

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"  # the package's, installed
STARTER = CONFIG_DIR / "starter.yaml"  # the simulated default
SCHEMA = CONFIG_DIR / "fleet.schema.json"

FOUND = """\
# yaml-language-server: $schema={schema}
# A starter fleet written by `nxtfleet init` on {today}: the bricks `nxtfleet scan`
# found. Give each brick's motors and sensors their roles, then: nxtfleet up
name: {name}

# zenoh:                          # the defaults
#   mode: peer                    # peer | client
#   listen: [tcp/127.0.0.1:7447]  # bridges connect here
#   connect: []

bricks:
{bricks}
telemetry:
  record: "recordings/{{fleet}}-{{time}}.rrd"   # view it with: nxtfleet view FILE

# `nxtfleet up --once` runs the choreography and exits with a summary, e.g.
# choreography:
#   - move: {{{first}.left: 360@75}}
#   - tone: {{brick: {first}, frequency: 440, duration: 200}}
"""
BRICK = """\
  - name: {name}
    link: {link}{note}
    # motors: {{A: left, B: right}}         # a role for each motor port used (A, B, C)
    # sensors: {{S1: touch, S4: ultrasonic}} # kinds: {kinds}
    # program: echo.rxe                   # kept running on the brick
"""


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, f"Write DIR/{DEFAULT_FLEET} (DIR defaults to here): the NXTs found on USB "
                "and paired over Bluetooth (as `nxtfleet scan` lists them), or, when none "
                "is found, three simulated bricks, so `nxtfleet up` runs at once. Comments "
                "in the file say what to change. An existing file is kept unless --force.",
             "  nxtfleet init && nxtfleet up\n"
             "  nxtfleet init lab --name classroom\n"
             "  nxtfleet init --sim --force       # the simulated fleet, over the old file\n")
    p.add_argument("dir", nargs="?", type=Path, default=Path("."), metavar="DIR")
    p.add_argument("--name", help="the fleet's name (default: DIR's name, else 'lab')")
    p.add_argument("--sim", action="store_true", help="the simulated fleet; do not scan")
    p.add_argument("--force", action="store_true", help=f"overwrite an existing {DEFAULT_FLEET}")
    p.add_argument("--timeout", type=seconds, default=1.0, metavar="S",
                   help="USB transfer timeout of the scan (default 1)")
    p.add_argument("--usb-backend", default=None, help=argparse.SUPPRESS)  # sim: for tests


def fleet_name(args: argparse.Namespace) -> str:
    if args.name is not None:
        if not re.fullmatch(r"[A-Za-z0-9_-]+", args.name):
            raise UsageError(f"fleet name {args.name!r}: letters, digits, '_' and '-' only")
        return args.name
    name = re.sub(r"[^A-Za-z0-9_-]+", "-", args.dir.resolve().name).strip("-")
    return name or "lab"


def found_bricks(args: argparse.Namespace) -> list[tuple[str, str, str]]:
    """(name, link, where) of each brick scan finds, names made unique and valid."""
    out: list[tuple[str, str, str]] = []
    usb, _ = find_usb(args.usb_backend, args.timeout)
    for b in usb:
        if not b.get("error"):
            out.append((b.get("name") or "nxt", b["link"], f"USB, bus {b['bus']} address "
                        f"{b['address']}"))
    paired, _ = paired_nxts()
    out += [(name or "nxt", f"bt:{address}", "paired over Bluetooth")
            for address, name in paired]
    seen: dict[str, int] = {}
    unique = []
    for name, link, where in out:
        name = re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "nxt"
        seen[name] = seen.get(name, 0) + 1
        unique.append((name if seen[name] == 1 else f"{name}{seen[name]}", link, where))
    return unique


def starter_text(name: str, bricks: list[tuple[str, str, str]]) -> str:
    if not bricks:
        text = STARTER.read_text(encoding="utf-8")
        return text.replace("{schema}", str(SCHEMA)).replace("name: demo", f"name: {name}", 1)
    kinds = ", ".join(SENSOR_KINDS)
    rows = "".join(BRICK.format(name=n, link=link, note=f"  # {where}", kinds=kinds)
                   for n, link, where in bricks)
    return FOUND.format(schema=SCHEMA, today=date.today().isoformat(), name=name,
                        bricks=rows, first=bricks[0][0])


def run(args: argparse.Namespace) -> int:
    path = args.dir / DEFAULT_FLEET
    if path.exists() and not args.force:
        raise UsageError(f"{path} exists; keep it, or write over it with --force")
    if args.dir.exists() and not args.dir.is_dir():
        raise UsageError(f"{args.dir} is not a directory")
    name = fleet_name(args)
    bricks = [] if args.sim else found_bricks(args)
    text = starter_text(name, bricks)
    try:
        args.dir.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    except OSError as e:
        raise CommandError(f"cannot write {path}: {e.strerror or e}") from None
    load_fleet(path)  # what was written is a valid fleet file
    what = (f"{len(bricks)} brick{'s' * (len(bricks) != 1)} found: "
            f"{', '.join(b[0] for b in bricks)}" if bricks else
            "no brick found: three simulated bricks" if not args.sim else
            "three simulated bricks")
    ui.say(f"wrote {path} ({what})")
    up = "nxtfleet up" if args.dir.resolve() == Path.cwd() else f"cd {args.dir} && nxtfleet up"
    ui.say(f"next: {up}")
    return 0
