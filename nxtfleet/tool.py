"""What every ``nxtfleet`` tool shares: the error it reports and how long it runs.

A tool raises :class:`CommandError` (or :class:`UsageError`) with one line to say;
``nxtfleet``'s ``main`` prints it as ``nxtfleet TOOL: message`` and exits with its code:
2 for the command line and the files it names (a fleet file, a config), 1 for what went
wrong at run time. Standard library only, above both halves: the bridge's tools and the
simulator's use it too, and ``nxtfleet --help`` loads it and nothing of either.
"""

from __future__ import annotations

import re
import signal
import threading

USAGE, FAILED = 2, 1  # exit codes


class CommandError(Exception):
    """A failure to report as one line on stderr; ``code`` is the exit code."""

    def __init__(self, message: str, code: int = FAILED) -> None:
        super().__init__(message)
        self.code = code


class UsageError(CommandError):
    """The command line, or a file it names, is wrong: exit code 2."""

    def __init__(self, message: str) -> None:
        super().__init__(message, USAGE)


def until_signal(stop: threading.Event | None = None) -> threading.Event:
    """``stop`` (a new event by default), set by SIGINT and SIGTERM from now on.

    Call it after ``zenoh.open``, which installs handlers of its own."""
    stop = stop or threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def zenoh_text(error: Exception) -> str:
    """A Zenoh error without the Rust source locations it carries."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(error)).strip()
