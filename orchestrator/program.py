"""A brick ends up running its configured program, on the firmware's real rules.

STARTPROGRAM only asks the brick's UI to run a file (docs/fidelity.md): while a
program runs the request is ignored (one the brick's own menu started makes it
wait instead), a start during the ~0.75 s end-of-program display is lost, and the
program comes up some milliseconds after the reply. So ``ensure_program`` reads
by name what runs; stops a different program and waits for its end and the
display; starts the file and confirms it by name; and does that a bounded number
of times before it gives up with what it saw.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

from nxtfleet.bridge.protocol import NoActiveProgramError, NxtError

log = logging.getLogger(__name__)
END_DISPLAY_S = 1.0  # the firmware shows a program's end for 0.75 s: a start then is lost
CONFIRM_S = 2.0  # a start that took answers its name well within this
POLL_S = 0.02
ATTEMPTS = 3


class ProgramStartError(NxtError):
    """The configured program could not be made to run; says what the brick showed."""


def running(brick: Any) -> str | None:
    """The name of the program the brick runs (as it was started), or None."""
    try:
        return brick.get_current_program_name()["file_name"]
    except NoActiveProgramError:
        return None


def _same(a: str | None, b: str) -> bool:
    return a is not None and a.lower() == b.lower()  # the loader's names are case-blind


def _wait(brick: Any, done: Callable[[str | None], bool], timeout: float) -> str | None:
    """Poll the program's name until ``done(name)`` or ``timeout``; the last name seen."""
    deadline = time.monotonic() + timeout
    while True:
        name = running(brick)
        if done(name) or time.monotonic() > deadline:
            return name
        time.sleep(POLL_S)


def ensure_program(brick: Any, program: str, attempts: int = ATTEMPTS) -> None:
    """Make ``brick`` (a RemoteBrick) run ``program``: kept if it already runs, else
    started (after stopping whatever runs). ProgramStartError names the brick and what it
    saw after ``attempts`` tries."""
    seen = "nothing"
    for attempt in range(1, attempts + 1):
        now = running(brick)
        if _same(now, program):
            return
        if now is not None:
            log.info("%s runs %s; stopping it to start %s", brick.name, now, program)
            with contextlib.suppress(NoActiveProgramError):  # it ended meanwhile
                brick.stop_program()
            left = _wait(brick, lambda name: name is None, CONFIRM_S)
            if left is not None:
                seen = f"{left} still running after STOPPROGRAM"
                continue
            time.sleep(END_DISPLAY_S)  # a start during the end display would be lost
        brick.start_program(file_name=program)
        now = _wait(brick, lambda name: name is not None, CONFIRM_S)
        if _same(now, program):
            return
        # None: lost in an end display we could not see (over by now), or waiting for a
        # sound; another name: a program started by someone else
        seen = (f"{now} running instead" if now is not None
                else f"no program running {CONFIRM_S:g} s after STARTPROGRAM")
        log.info("%s: start %d of %s did not take (%s)", brick.name, attempt, program, seen)
    raise ProgramStartError(f"{brick.name}: cannot start {program} after {attempts} "
                            f"attempts: {seen}")
