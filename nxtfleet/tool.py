"""What every ``nxtfleet`` tool shares: the error it reports and how long it runs.

A tool raises :class:`CommandError` (or :class:`UsageError`) with one line to say;
``nxtfleet``'s ``main`` prints it as ``nxtfleet TOOL: message`` and exits with its code:
2 for the command line and the files it names (a fleet file, a config), 1 for what went
wrong at run time. Standard library only, above both halves: the bridge's tools and the
simulator's use it too, and ``nxtfleet --help`` loads it and nothing of either.
"""

from __future__ import annotations

import os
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

    Not from a Python signal handler: one runs in the main thread between bytecodes, so
    ``Event.set`` there can wait forever for the event's lock that the interrupted main
    thread holds (a bridge hung so, 1 SIGTERM in 2 in a loop), and it runs only when the
    main thread returns to the interpreter, which one blocked in an untimed wait does not
    when the kernel hands the signal to another thread (a SIGTERM to ``up`` was lost so).
    The C-level handler writes each signal to a wakeup pipe instead, and a thread of its
    own reads it and sets ``stop``.

    Call it after ``zenoh.open``, which installs handlers of its own."""
    stop = stop or threading.Event()
    read, write = os.pipe()
    os.set_blocking(write, False)
    if (before := signal.set_wakeup_fd(write, warn_on_full_buffer=False)) >= 0:
        os.close(before)  # an earlier call's watcher ends: this one takes the signals
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)  # a Python handler: the pipe gets the signal

    def watch() -> None:  # until the pipe is closed (zconf.finish)
        while os.read(read, 64):
            stop.set()
        os.close(read)

    threading.Thread(target=watch, name="signals", daemon=True).start()
    return stop


def zenoh_text(error: Exception) -> str:
    """A Zenoh error without the Rust source locations it carries."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(error)).strip()
