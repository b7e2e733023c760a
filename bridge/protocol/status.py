"""Status bytes of reply telegrams, and the errors nxtfleet raises.

The table is the spec's list of error messages (direct commands) plus the
loader and Bluetooth codes that system commands return (firmware c_cmd.iom,
modules.h; research/system-commands.md §6). Each status has a snake_case name
used in JSON errors.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Any

# status: (name, the spec's wording)
STATUS: dict[int, tuple[str, str]] = {
    0x00: ("success", "Success"),
    0x20: ("pending_communication", "Pending communication transaction in progress"),
    0x40: ("empty_mailbox", "Specified mailbox queue is empty"),
    0x81: ("no_more_handles", "No more handles"),
    0x82: ("no_space", "No space"),
    0x83: ("no_more_files", "No more files"),
    0x84: ("end_of_file_expected", "End of file expected"),
    0x85: ("end_of_file", "End of file"),
    0x86: ("not_a_linear_file", "Not a linear file"),
    0x87: ("file_not_found", "File not found"),
    0x88: ("handle_already_closed", "Handle already closed"),
    0x89: ("no_linear_space", "No linear space"),
    0x8A: ("undefined_error", "Undefined error"),
    0x8B: ("file_is_busy", "File is busy"),
    0x8C: ("no_write_buffers", "No write buffers"),
    0x8D: ("append_not_possible", "Append not possible"),
    0x8E: ("file_is_full", "File is full"),
    0x8F: ("file_exists", "File exists"),
    0x90: ("module_not_found", "Module not found"),
    0x91: ("out_of_boundary", "Out of boundary"),
    0x92: ("illegal_file_name", "Illegal file name"),
    0x93: ("illegal_handle", "Illegal handle"),
    0x94: ("bluetooth_busy", "Bluetooth busy"),
    0x95: ("bluetooth_connect_failed", "Bluetooth connect failed"),
    0x96: ("bluetooth_timeout", "Bluetooth timeout"),
    0x97: ("file_transfer_timeout", "File transfer timeout"),
    0x98: ("file_transfer_destination_exists", "File transfer destination exists"),
    0x99: ("file_transfer_source_missing", "File transfer source missing"),
    0x9A: ("file_transfer_stream_error", "File transfer stream error"),
    0x9B: ("file_transfer_close_error", "File transfer close error"),
    0xBD: ("request_failed", "Request failed (i.e. specified file not found)"),
    0xBE: ("unknown_opcode", "Unknown command opcode"),
    0xBF: ("insane_packet", "Insane packet"),
    0xC0: ("out_of_range", "Data contains out-of-range values"),
    0xDD: ("bus_error", "Communication bus error"),
    0xDE: ("buffer_full", "No free memory in communication buffer"),
    0xDF: ("invalid_channel", "Specified channel/connection is not valid"),
    0xE0: ("channel_busy", "Specified channel/connection not configured or busy"),
    0xEC: ("no_active_program", "No active program"),
    0xED: ("illegal_size", "Illegal size specified"),
    0xEE: ("illegal_mailbox", "Illegal mailbox queue ID specified"),
    0xEF: ("invalid_field", "Attempted to access invalid field of a structure"),
    0xF0: ("bad_io", "Bad input or output specified"),
    0xFB: ("insufficient_memory", "Insufficient memory available"),
    0xFF: ("bad_arguments", "Bad arguments"),
}

NAMES = {name: code for code, (name, _) in STATUS.items()}
# The same table as constants: Status.NO_ACTIVE_PROGRAM == 0xEC
Status = IntEnum("Status", {name.upper(): code for code, (name, _) in STATUS.items()})


def describe(status: int) -> tuple[str, str]:
    """(name, message) of a status byte, defined for all 256 values."""
    return STATUS.get(status, (f"unknown_status_0x{status:02x}", f"Unknown status 0x{status:02X}"))


class NxtError(Exception):
    """Everything nxtfleet raises about bricks, telegrams and links."""

    def to_json(self) -> dict[str, Any]:
        return {"status": None, "error": "error", "message": str(self)}


class ProtocolError(NxtError):
    """A telegram or reply that does not follow the protocol."""

    def to_json(self) -> dict[str, Any]:
        return {"status": None, "error": "protocol_error", "message": str(self)}


class ValidationError(NxtError, ValueError):
    """A request field out of the spec's range; raised before anything is sent."""

    def __init__(self, command: str, field: str, message: str) -> None:
        super().__init__(f"{command}: {field}: {message}" if field else f"{command}: {message}")
        self.command, self.field = command, field

    def to_json(self) -> dict[str, Any]:
        return {"status": None, "error": "invalid_request", "field": self.field,
                "message": str(self)}


class Refused(NxtError):
    """The bridge declines a well-formed request: ``busy``, ``link_down``, ``deadline_passed``…"""

    def __init__(self, error: str, message: str) -> None:
        super().__init__(message)
        self.error = error

    def to_json(self) -> dict[str, Any]:
        return {"status": None, "error": self.error, "message": str(self)}


class StatusError(NxtError):
    """The brick answered with a non-zero status byte."""

    def __init__(self, status: int, command: str = "") -> None:
        self.status, self.command = status, command
        self.name, self.message = describe(status)
        where = f"{command}: " if command else ""
        super().__init__(f"{where}{self.message} (status 0x{status:02X} {self.name})")

    def to_json(self) -> dict[str, Any]:
        return {"status": self.status, "error": self.name, "message": self.message}


class PendingCommunicationError(StatusError):
    """0x20: an LS (I2C) transaction is still running."""


class EmptyMailboxError(StatusError):
    """0x40: the mailbox queue is empty."""


class NoActiveProgramError(StatusError):
    """0xEC: mailboxes exist only while a program runs."""


class BrickFileNotFoundError(StatusError, FileNotFoundError):
    """0x87: no file of that name on the brick (also a FileNotFoundError)."""


class BrickFileExistsError(StatusError, FileExistsError):
    """0x8F: the name exists, ignoring case, or is being uploaded (also a FileExistsError)."""


class NoSpaceError(StatusError):
    """0x82: the file does not fit in the free user flash."""


_STATUS_CLASSES: dict[int, type[StatusError]] = {
    0x20: PendingCommunicationError,
    0x40: EmptyMailboxError,
    0x82: NoSpaceError,
    0x87: BrickFileNotFoundError,
    0x8F: BrickFileExistsError,
    0xEC: NoActiveProgramError,
}


def status_error(status: int, command: str = "") -> StatusError:
    return _STATUS_CLASSES.get(status, StatusError)(status, command)
