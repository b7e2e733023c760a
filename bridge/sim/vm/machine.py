"""What an instruction or a syscall (control, interp, instr, arrays, syscalls) sees of the
VM running it: the program's memory and devices, its clock and the clump queues
(`cCmdEnQClump` … `cCmdReleaseMutex`). ``VM`` (vm.py) is one; typing against this keeps
the instruction modules from importing the VM that imports them."""

from __future__ import annotations

from collections import deque
from typing import Protocol

from .device import Brick, Files
from .display import Screen
from .memory import Dataspace
from .rxe import Image


class Rng(Protocol):
    def next(self, tick: int) -> int: ...


class Machine(Protocol):
    image: Image
    ds: Dataspace
    brick: Brick
    files: Files
    screen: Screen
    code: list  # decoded instructions, per word
    scalar_unop: list[bool]  # per clump: cCmdInterpScalarUnop2
    start_pc: list[int]
    end_pc: list[int]
    dependents: list[tuple[int, ...]]
    runq: deque[int]
    tick: int
    start_tick: int
    next_pc: int  # where a suspended or rotated clump resumes
    file_table: dict[int, tuple[str, bytes]]
    random: Rng
    semaphores: list[int]  # gUsageSemData, gRequestSemData

    def enqueue(self, c: int) -> None: ...
    def schedule(self, c: int) -> None: ...
    def sleep(self, awaken: int) -> None: ...
    def acquire(self, mutex: int) -> bool: ...
    def release(self, mutex: int) -> None: ...
