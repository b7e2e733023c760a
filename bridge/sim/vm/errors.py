"""Status codes of the firmware's VM and the two ways a program fails.

Values are `c_cmd.iom`'s NXT_STATUS codes (signed bytes). An instruction that
fails raises ``Fault``; the scheduler turns it into PROG_ERROR with the clump and
program counter, as `cCmdCtrl` does for any negative status. A file the loader
refuses raises ``RxeError`` (activation errors, `cCmdActivateProgram`).
"""

from __future__ import annotations

from enum import IntEnum


class Status(IntEnum):
    """NXT_STATUS (c_cmd.iom): scheduling signals above zero, errors below."""

    STAT_MSG_EMPTY_MAILBOX = 64
    STAT_COMM_PENDING = 32
    NO_ERR = 0
    ERR_ARG = -1
    ERR_INSTR = -2
    ERR_FILE = -3
    ERR_VER = -4
    ERR_MEM = -5
    ERR_BAD_PTR = -6
    ERR_INVALID_PORT = -16
    ERR_INVALID_FIELD = -17
    ERR_INVALID_QUEUE = -18
    ERR_INVALID_SIZE = -19
    ERR_NO_PROG = -20
    ERR_COMM_CHAN_NOT_READY = -32
    ERR_COMM_CHAN_INVALID = -33
    ERR_COMM_BUFFER_FULL = -34
    ERR_COMM_BUS_ERR = -35


def is_fatal(status: int) -> bool:
    """IS_FATAL (c_cmd.iom): the statuses a syscall wrapper passes up as a program error."""
    return Status.ERR_BAD_PTR <= status < 0


class Fault(Exception):
    """An instruction failed: the program ends with PROG_ERROR and this status."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = int(status)


class RxeError(Exception):
    """The file is not a program the firmware would activate (ERR_FILE or ERR_VER)."""

    def __init__(self, message: str, status: int = Status.ERR_FILE) -> None:
        super().__init__(message)
        self.status = int(status)
