"""Zenoh session settings, built the same way for every nxtfleet process.

Our defaults (research/zenoh.md §5-6): multicast scouting off (it would join any
Zenoh on the LAN), shared memory off (our payloads are tiny), a 3 s lease so a
frozen process is noticed quickly. A config file (``-c``) is the base; flags
override it; multicast stays off unless the file itself mentions it.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from ..tool import CommandError, UsageError, zenoh_text

log = logging.getLogger(__name__)
LEASE_MS = 3000  # every nxtfleet session's, and a lab's router and bridges'
END_THREADS_S = 1.0  # at exit, for the other threads to end once the sessions are closed
ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")  # a Zenoh endpoint: tcp/127.0.0.1:7447


def make_config(mode: str | None = None, connect: Sequence[str] = (),
                listen: Sequence[str] = (), config_file: str | Path | None = None,
                extra: dict[str, object] | None = None) -> zenoh.Config:
    text = Path(config_file).read_text() if config_file else ""
    c = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    if config_file:
        relative_to(c, Path(config_file).absolute().parent)
    if mode or not config_file:
        c.insert_json5("mode", json.dumps(mode or "peer"))
    if "multicast" not in text:
        c.insert_json5("scouting/multicast/enabled", "false")
    if "shared_memory" not in text:
        c.insert_json5("transport/shared_memory/enabled", "false")
    if "lease" not in text:
        c.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    for key, value in (extra or {}).items():
        c.insert_json5(key, json.dumps(value))
    return c


TLS_FILES = ("root_ca_certificate", "connect_certificate", "connect_private_key",
             "listen_certificate", "listen_private_key")


def relative_to(c: zenoh.Config, base: Path) -> None:
    """A config file's certificate and key paths, when relative, taken from ``base`` (the
    file's folder, not the working directory): a lab's exported folder works anywhere."""
    for name in TLS_FILES:
        key = f"transport/link/tls/{name}"
        try:
            value = json.loads(c.get_json(key))
        except (zenoh.ZError, ValueError):
            continue
        if isinstance(value, str) and value and not Path(value).is_absolute():
            c.insert_json5(key, json.dumps(str(base / value)))


def add_arguments(parser) -> None:  # argparse.ArgumentParser
    """-m/-e/-l/-c, as in Zenoh's own tools."""
    parser.add_argument("-m", "--mode", choices=["peer", "client"], default=None,
                        help="Zenoh session mode (default peer)")
    parser.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on (repeatable)")
    parser.add_argument("-c", "--config", metavar="ZENOH_CONFIG", default=None,
                        help="a Zenoh JSON5 config file")


def from_args(args, extra: dict[str, object] | None = None) -> zenoh.Config:
    return make_config(args.mode, args.connect, args.listen, args.config, extra)


def lease_s(config: zenoh.Config) -> float:
    """A config's lease in seconds: how long its peers wait before dropping a silent session."""
    return json.loads(config.get_json("transport/link/tx/lease")) / 1000


def open_from_args(args, extra: dict[str, object] | None = None) -> zenoh.Session:
    """The session of a tool's -m/-e/-l/-c (and ``extra`` settings). UsageError when the
    settings cannot be read (a missing -c file), CommandError when the session cannot
    be opened (an endpoint taken)."""
    zenoh.init_log_from_env_or("error")
    try:
        config = from_args(args, extra)
    except (zenoh.ZError, OSError, ValueError) as e:
        raise UsageError(f"cannot open the Zenoh session: {zenoh_text(e)}") from None
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        raise CommandError(f"cannot open the Zenoh session: {zenoh_text(e)}") from None


def finish(code: int, timeout: float = END_THREADS_S) -> int:
    """``code``, once every other thread of this process has ended (its sessions closed).

    A callback subscriber's thread (zenoh-python makes one per entity, a daemon when a
    daemon thread declared it) ends only after its entity is gone; a daemon thread that
    re-takes the GIL while the interpreter finalizes is unwound through the native frames
    it returns from, which aborts the process (glibc: "FATAL: exception not rethrown").
    So the threads are joined first; one still running after ``timeout`` is named and
    the process ends at once, with exit 1, without finalizing the interpreter. From here
    on SIGTERM and SIGINT are ignored: the work is done, and finalization puts back their
    default action, under which a second SIGTERM (a supervisor's after a host's) would
    end a clean exit as "killed by SIGTERM".
    """
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_IGN)
    if (wakeup := signal.set_wakeup_fd(-1)) >= 0:
        os.close(wakeup)  # the signal watcher's pipe (nxtfleet/tool.py) ends: it returns
    deadline = time.monotonic() + timeout
    others = [t for t in threading.enumerate() if t is not threading.current_thread()]
    for thread in others:
        thread.join(max(0.0, deadline - time.monotonic()))
    if stuck := [t.name for t in others if t.is_alive()]:
        log.warning("threads still running at exit: %s; ending without finalizing the "
                    "interpreter", ", ".join(stuck))
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(1)
    return code
