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


class Stop(threading.Event):
    """An event set by a signal. Its ``wait()`` without a timeout wakes every WAKE_S: a
    signal the kernel delivers to another thread (one of Zenoh's) runs its Python
    handler only when the main thread is back in the interpreter, and a main thread
    blocked for good in a lock would never be (a SIGTERM to ``up`` was lost so)."""

    WAKE_S = 0.2

    def wait(self, timeout: float | None = None) -> bool:
        if timeout is not None:
            return super().wait(timeout)
        while not super().wait(self.WAKE_S):
            pass
        return True


def until_signal(stop: threading.Event | None = None) -> threading.Event:
    """``stop`` (a new ``Stop`` by default), set by SIGINT and SIGTERM from now on. A
    given event is waited on with a timeout by its owner (the bridge's loop does).

    Call it after ``zenoh.open``, which installs handlers of its own."""
    stop = stop or Stop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def zenoh_text(error: Exception) -> str:
    """A Zenoh error without the Rust source locations it carries."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(error)).strip()
