"""``nxtfleet run CHOREOGRAPHY``: ``nxtfleet up --once`` with the steps of another file."""

from __future__ import annotations

import argparse
from pathlib import Path

from .options import describe, fleet_file
from .up import alive_timeout, telemetry_arguments, telemetry_options, up


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Bring the fleet up as `nxtfleet up` does, run the steps of CHOREOGRAPHY, "
                "print a summary and stop.")
    p.add_argument("choreography", type=Path, help="a YAML list of steps (or {steps: […]})")
    fleet_file(p, positional=False)
    alive_timeout(p)
    telemetry_arguments(p)


def run(args: argparse.Namespace) -> int:
    return up(args.fleet, True, args.timeout, args.choreography, telemetry_options(args))
