"""The ``nxtfleet`` command line: one module per tool, imported only when it runs.

Above both halves: the bridge's tools (``sim``, ``bridge``, ``gateway``) live in
``nxtfleet.bridge``, the fleet's in ``nxtfleet.orchestrator.cli``.

``TOOLS`` names each tool, its module and its one-line help. A tool's module has
``configure(parser)`` (its arguments, description and examples) and ``run(args)``
(the exit code). ``nxtfleet --help`` reads the table alone and ``nxtfleet TOOL``
imports that tool's module alone, so a bridge process never loads the orchestrator.

Every failure is reported here, one way: a line ``nxtfleet TOOL: message`` on stderr
and an exit code, 2 for the command line and the files it names (a fleet file), 1 for
what went wrong at run time (nothing answers, a brick's error); never a traceback
(``-v`` logs it). Adding a tool: a module with ``configure`` and ``run``, a row here.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from . import __version__
from .tool import FAILED, USAGE, CommandError, zenoh_text

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Tool:
    name: str
    module: str  # has configure(parser) and run(args)
    help: str


TOOLS = (
    Tool("sim", "nxtfleet.bridge.sim.cli",
         "run a simulated brick (pty and/or TCP nxt-server endpoint)"),
    Tool("bridge", "nxtfleet.bridge.cli",
         "serve one brick on Zenoh (commands, state, mailboxes)"),
    Tool("gateway", "nxtfleet.bridge.gateway",
         "serve one brick's bridge as an nxt-server (for nxt-python)"),
    Tool("init", "nxtfleet.orchestrator.cli.init",
         "write a starter fleet.yaml: the bricks scan finds, or three simulated ones"),
    Tool("up", "nxtfleet.orchestrator.cli.up",
         "start the fleet: router, bridges, relays (--once: run the choreography and exit)"),
    Tool("run", "nxtfleet.orchestrator.cli.run",
         "run a choreography file on the fleet (brings it up)"),
    Tool("view", "nxtfleet.orchestrator.cli.view", "open a recording in the Rerun viewer"),
    Tool("status", "nxtfleet.orchestrator.cli.status",
         "a table of the fleet's bricks: alive, link, battery, firmware, program"),
    Tool("move", "nxtfleet.orchestrator.cli.move",
         "a synchronized move of motors on one or more bricks"),
    Tool("stop", "nxtfleet.orchestrator.cli.stop",
         "brake every motor of the fleet (or of some bricks) now; cancel armed syncs"),
    Tool("send", "nxtfleet.orchestrator.cli.send", "write a message to an inbox (0..9) of a brick"),
    Tool("listen", "nxtfleet.orchestrator.cli.listen",
         "print mailbox messages and events as they arrive"),
    Tool("push", "nxtfleet.orchestrator.cli.push",
         "upload files to every brick of the fleet at once (--start: run the program)"),
    Tool("files", "nxtfleet.orchestrator.cli.files",
         "a table of each brick's files, their sizes and free flash"),
    Tool("rm", "nxtfleet.orchestrator.cli.rm", "delete files on a brick"),
    Tool("rename", "nxtfleet.orchestrator.cli.rename", "give a brick a new name (SET BRICK NAME)"),
    Tool("scan", "nxtfleet.orchestrator.cli.scan",
         "list NXT bricks on USB and paired over Bluetooth"),
    Tool("router", "nxtfleet.orchestrator.cli.router", "run a Zenoh router in this process"),
    Tool("lab", "nxtfleet.orchestrator.cli.lab",
         "a secured lab: certificates, passwords, Zenoh configs"),
)
BY_NAME = {t.name: t for t in TOOLS}

# exceptions that say what went wrong in their own words: (module, class, exit code). A
# module not imported yet cannot have raised its error, so none is imported to check.
KNOWN_ERRORS = (
    ("nxtfleet.orchestrator.config", "FleetFileError", USAGE),
    ("nxtfleet.bridge.protocol.status", "NxtError", FAILED),
)


def build_parser(configured: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """The parser of every tool; only the tools in ``configured`` (default: all) get their
    arguments, which imports their modules."""
    parser = argparse.ArgumentParser(
        prog="nxtfleet",
        description="Drive a fleet of LEGO MINDSTORMS NXT bricks over Zenoh.")
    parser.add_argument("--version", action="version", version=f"nxtfleet {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-vv for debug); also after the tool's name")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    wanted = set(BY_NAME if configured is None else configured)
    for tool in TOOLS:
        p = sub.add_parser(tool.name, help=tool.help)
        if tool.name in wanted:
            module = importlib.import_module(tool.module)
            module.configure(p)
            p.add_argument("-v", "--verbose", action="count", default=0, dest="sub_verbose",
                           help="more log output (-vv for debug)")
            p.set_defaults(tool=tool, run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    name = next((a for a in argv if not a.startswith("-")), None)  # top-level options: flags
    args = build_parser([name] if name in BY_NAME else []).parse_args(argv)
    level = args.verbose + getattr(args, "sub_verbose", 0)
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(level, 2)],
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return args.run(args)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. `nxtfleet listen | head`
        with contextlib.suppress(OSError):
            sys.stdout = open("/dev/null", "w")  # noqa: SIM115 - no flush error at exit
        return 0
    except Exception as e:
        code, message = explain(e, args.command)
    print(f"nxtfleet {args.command}: {message}", file=sys.stderr, flush=True)
    return code


def explain(error: Exception, command: str) -> tuple[int, str]:
    """The exit code and the line to print for a tool's failure."""
    if isinstance(error, CommandError):
        return error.code, str(error)
    for module, name, code in KNOWN_ERRORS:
        known = getattr(sys.modules.get(module), name, None)
        if known is not None and isinstance(error, known):
            return code, str(error)
    zenoh = sys.modules.get("zenoh")
    if zenoh is not None and isinstance(error, zenoh.ZError):
        return FAILED, f"Zenoh: {zenoh_text(error)}"
    log.info("nxtfleet %s failed", command, exc_info=error)
    return FAILED, f"unexpected {type(error).__name__}: {error} (-v shows where)"


if __name__ == "__main__":
    sys.exit(main())
