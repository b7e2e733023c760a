"""Simulated on-brick programs, and how STARTPROGRAM finds the file of one.

A program is Python (a stand-in until the .rxe VM replaces them): the firmware
calls ``start`` once when it activates the program and ``step`` after every
telegram it handles and whenever time passes. A program sees the brick's
mailboxes the way an NXC program does (inboxes 0-9 to read, response boxes
10-19 to write, ``brick.post``) and the time (``brick.now`` when it starts, ``now``
in a step); it ends by itself with ``self.end(at)``, ``at`` being the moment it
finished (which may lie before the ``now`` of the step that noticed it). What
happens then is the firmware's: the queues are gone in the next tick (runner.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .flash import matches, search_key

if TYPE_CHECKING:
    from .brick import SimBrick


class Program:
    ended_at: float | None = None  # set by end(): the program finished by itself

    def start(self, brick: SimBrick) -> None:
        """Called once when the firmware starts the program."""

    def step(self, brick: SimBrick, now: float) -> None:
        """Called after each telegram and whenever the firmware's time advances."""

    def end(self, at: float) -> None:
        """The program's last instruction ran at ``at`` (its clumps are done)."""
        if self.ended_at is None:
            self.ended_at = at


class Echo(Program):
    """``echo.rxe``: every message in inbox k (0-9) goes, unchanged, to response box k+10."""

    def step(self, brick: SimBrick, now: float) -> None:
        for k in range(10):
            box = brick.mailboxes[k]
            while box:
                brick.post(k + 10, box.popleft())


class Idle(Program):
    """A program that only runs, so that mailboxes exist (``idle.rxe``)."""


class Report(Program):
    """``report.rxe``: posts its results and ends, as a measuring program does.

    REPORT_AFTER seconds after its start it puts ``result 0`` … ``result 4`` into
    response box 10, then ends END_AFTER seconds later. A host that has not read them
    by then loses them: the firmware destroys every queue when a program ends.
    """

    REPORT_AFTER, END_AFTER, RESULTS = 0.5, 0.1, 5

    def start(self, brick: SimBrick) -> None:
        self.t0, self.posted = brick.now, False

    def step(self, brick: SimBrick, now: float) -> None:
        if not self.posted and now >= self.t0 + self.REPORT_AFTER:
            self.posted = True
            for i in range(self.RESULTS):
                brick.post(10, f"result {i}".encode() + b"\0")
        if now >= self.t0 + self.REPORT_AFTER + self.END_AFTER:
            self.end(self.t0 + self.REPORT_AFTER + self.END_AFTER)


PROGRAMS: dict[str, type[Program]] = {"echo.rxe": Echo, "idle.rxe": Idle,
                                      "report.rxe": Report}
# The firmware's own sound files and how long each plays: data bytes / sample rate from
# the .rso headers in LEGO 1.29's AT91SAM7S256/Resource/FIRMWARE VERSION (8 kHz each).
SOUND_SECONDS = {"! Click.rso": 221 / 8000, "! Startup.rso": 4076 / 8000,
                 "! Attention.rso": 873 / 8000, "Woops.rso": 2224 / 8000}
SOUNDS = tuple(SOUND_SECONDS)


def find_file(pattern: str, names: list[str]) -> str | None:
    """The first of ``names`` a FINDFIRST of ``pattern`` matches, as LEGO 1.29's loader
    does it (flash.py: d_loader.c dLoaderInsertSearchStr, dLoaderCheckName); None: not
    found, or longer than FILENAME_LENGTH (dLoaderFind: ILLEGALFILENAME)."""
    if len(pattern) > 19:
        return None
    key = search_key(pattern)
    return next((n for n in names if matches(n, key)), None)
