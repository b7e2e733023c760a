"""``nxtfleet lab init`` and ``lab export``: a secured lab's files from the fleet file, and
one person's share of them (the lab package writes both)."""

from __future__ import annotations

import argparse
from pathlib import Path

from nxtfleet.tool import UsageError

from .. import ui
from ..config import load_fleet
from ..fleet import dialed_endpoints
from ..lab import Lab, LabError, export_user, init_lab
from .options import describe, fleet_file


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Files for the fleet file's security: section.")
    lab_sub = p.add_subparsers(dest="lab_command", metavar="COMMAND", required=True)
    i = lab_sub.add_parser(
        "init", help="write a development CA, certificates, passwords and Zenoh configs")
    describe(i, "Write into the fleet's security.dir (default lab/ next to the fleet "
                "file) a development CA, a router certificate, a client certificate and "
                "a password per principal (orchestrator, bridge-<brick>, each user), "
                "router.json5 with the ACL, and one client config per principal. "
                "Running it again keeps the CA, certificates and passwords.")
    fleet_file(i)
    i.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="directory to write (default the fleet's security.dir)")
    i.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="a name or address the router is reached by from other hosts "
                        "(its certificate's SAN; the first one is what clients dial when "
                        "zenoh.listen is 0.0.0.0). Repeatable")
    i.add_argument("--force", action="store_true",
                   help="a new CA, certificates and passwords (invalidates the old ones)")
    x = lab_sub.add_parser("export", help="one user's files in a folder, to hand over")
    describe(x, "Copy USER's files into DIR: the CA certificate, the user's certificate "
                "and key (mTLS), its Zenoh config (paths relative to it) and the fleet "
                "file (security.dir: .). Moved anywhere, DIR works: there, "
                "`NXTFLEET_PRINCIPAL=USER nxtfleet status` connects as USER.",
             "  nxtfleet lab export alice alice-lab/ && tar czf alice.tgz alice-lab\n")
    x.add_argument("user", metavar="USER")
    x.add_argument("dir", type=Path, metavar="DIR")
    fleet_file(x, positional=False)


def run(args: argparse.Namespace) -> int:
    return {"init": init, "export": export}[args.lab_command](args)


def export(args: argparse.Namespace) -> int:
    fleet = load_fleet(args.fleet)
    try:
        written = export_user(fleet, args.fleet, args.user, args.dir)
    except LabError as e:
        raise UsageError(str(e)) from None
    ui.say(f"wrote {len(written)} files for {args.user} in {args.dir}: "
           f"{', '.join(str(p.relative_to(args.dir)) for p in written)}")
    ui.say(f"hand the folder over; there: NXTFLEET_PRINCIPAL={args.user} nxtfleet status "
           f"(it dials {', '.join(dialed_endpoints(fleet, args.user))})")
    return 0


def init(args: argparse.Namespace) -> int:
    fleet = load_fleet(args.fleet)
    security = Lab.of(fleet).security
    files = init_lab(fleet, args.out, args.host, args.force)
    kept = set(files.kept)
    rows = []

    def row(what: str, path: Path) -> None:
        state = "kept" if path in kept else "written" if path in files.written else "-"
        rows.append((what, str(path.relative_to(files.dir)), state))

    row("development CA", files.ca)
    row("CA private key", files.ca_key)
    if security.tls:
        row("router certificate", files.router_cert)
    row("passwords (user:password)", files.users_file)
    for principal, path in files.configs.items():
        row(f"config of {principal}", path)
    if security.mtls:
        for principal, (pem, _) in files.certs.items():
            row(f"certificate of {principal}", pem)
    ui.table(f"lab of fleet {fleet.name} in {files.dir}", ["file", "path", ""], rows)
    if files.restored:
        ui.say("restored mode 0600 on "
               f"{', '.join(str(p.relative_to(files.dir)) for p in files.restored)} "
               "(group or others could read them)")
    ui.say(f"passwords are in {files.users_file} and in each client config (mode 0600); "
           f"clients connect to {', '.join(files.endpoints)}")
    if fleet.security is None:
        ui.say(f"note: {args.fleet} has no security: section; add `security: {{}}` so "
               "`nxtfleet up` uses this lab")
    return 0
