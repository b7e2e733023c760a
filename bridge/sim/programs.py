"""Simulated on-brick programs, started by STARTPROGRAM of a file the brick holds.

A program is Python: the firmware calls ``step`` after every telegram it
handles and whenever time passes. Programs see the brick's mailboxes the way
an NXC program does: inboxes 0-9 to read, response boxes 10-19 to write.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .brick import SimBrick


class Program:
    def start(self, brick: SimBrick) -> None:
        """Called once when the firmware starts the program."""

    def step(self, brick: SimBrick, now: float) -> None:
        """Called after each telegram and whenever the firmware's time advances."""


class Echo(Program):
    """``echo.rxe``: every message in inbox k (0-9) goes, unchanged, to response box k+10."""

    def step(self, brick: SimBrick, now: float) -> None:
        for k in range(10):
            box = brick.mailboxes[k]
            while box:
                brick.post(k + 10, box.popleft())


class Idle(Program):
    """A program that only runs, so that mailboxes exist (``idle.rxe``)."""


PROGRAMS: dict[str, type[Program]] = {"echo.rxe": Echo, "idle.rxe": Idle}
SOUNDS = ("! Click.rso", "! Startup.rso", "! Attention.rso", "Woops.rso")
