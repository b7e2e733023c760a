"""What every instruction closure shares: the signals it returns and argument checks.

A closure takes its program counter and returns the next one, or a negative signal
(DONE, SUSPEND, ROTATE, STOP: c_cmd.iom CLUMP_DONE, CLUMP_SUSPEND, ROTATE_QUEUE,
STOP_REQ) after it has moved clumps between queues; a failing instruction raises
``Fault``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from .errors import Fault, Status
from .ops import LAST_INT

if TYPE_CHECKING:
    from .machine import Machine

DONE, SUSPEND, ROTATE, STOP, TIMES_UP = -1, -2, -3, -4, -5
NA = 0xFFFF  # an unwired argument
Instr = Callable[[int], int]
Args = tuple[int, ...]


def s16(w: int) -> int:
    return w - 0x10000 if w & 0x8000 else w


def check(vm: Machine, name: str, *ids: int, na: bool = False) -> None:
    n = len(vm.ds.types)
    for i in ids:
        if i >= n and not (na and i == NA):
            raise Fault(Status.ERR_INSTR, f"{name} refers to dataspace entry {i}, which "
                                          f"does not exist ({n} entries)")


def is_scalar(vm: Machine, i: int) -> bool:
    t = vm.ds.types[i]
    return 0 < t <= LAST_INT
