"""What a program (runner.py, vm/simbrick.py) sees of the simulated brick it runs on: the
firmware modules around the command module. ``SimBrick`` (brick.py) is one; typing
against this keeps the program side from importing the brick that imports it."""

from __future__ import annotations

from collections import deque
from typing import Protocol

from .inputs import Inputs
from .outputs import Outputs
from .system import System


class Host(Protocol):
    name: str
    budget: int  # the VM's instructions per 1 ms tick
    system: System  # system commands, IO maps, the flash
    inputs: Inputs
    outputs: Outputs
    mailboxes: list[deque[bytes]]
    sound_until: float  # the sound module plays until then (inf: a loop)
    sleep_minutes: int

    @property
    def now(self) -> float: ...
    def simulate_to(self, t: float) -> None: ...
    def post(self, box: int, message: bytes) -> None: ...
    def clear_queues(self) -> None: ...
    def reset_devices(self, t: float) -> None: ...
    def reset_sleep_timer(self, t: float) -> None: ...
    def stop_sound(self) -> None: ...
    def play_tone(self, frequency: int, duration: int, loop: bool = False) -> None: ...
    def play_sound_file(self, name: str, loop: bool = False) -> bool: ...
