"""What the VM needs from the brick it runs on: the firmware's other modules.

``Brick`` is the Output, Input, LowSpeed, Sound, Button and Ui modules and the
IO maps as c_cmd.c reaches them; ``Files`` is the loader (`pMapLoader->pFunc`,
c_loader.c `cLoaderFileRq`). Values cross these interfaces as the IO maps hold
them (fields already truncated to their types); statuses are the firmware's.
`simbrick.SimBrickIO` implements ``Brick`` on the simulated brick, and
`files.FlashFiles` implements ``Files`` on its flash (flash.py).
"""

from __future__ import annotations

from typing import Protocol


class Brick(Protocol):
    def tick(self, tick: int) -> None:
        """The modules that run before the VM in millisecond ``tick`` (m_sched.c order):
        Input (validity timers), LowSpeed (transfers), Output (pending Flags updates)."""

    def reset_devices(self) -> None:
        """`cCmdResetDevices`: motors coast and forget their settings, sensors become
        NO_SENSOR/RAW with InvalidData set, button counts clear, low-speed channels idle."""

    def output(self, port: int, field: int) -> int:
        """An Output.mod field of port 0-2 (ops.OUT_*), as GETOUT reads it."""

    def set_output(self, port: int, field: int, value: int) -> None:
        """SETOUT: store a field; the Output module acts on Flags in the next tick."""

    def input(self, port: int, field: int) -> int:
        """An Input.mod field of port 0-3 (ops.IN_*), as GETIN reads it."""

    def set_input(self, port: int, field: int, value: int) -> None:
        """SETIN: store a field (a new type makes the data invalid for a while)."""

    def ls_status(self, port: int) -> tuple[int, int]:
        """`cCmdLSCheckStatus` and `cCmdLSCalcBytesReady`: (NXT_STATUS, bytes ready)."""

    def ls_write(self, port: int, data: bytes, rx_count: int) -> int:
        """`cCmdLSWrite`: start a transaction; NXT_STATUS."""

    def ls_read(self, port: int, count: int) -> tuple[int, bytes]:
        """`cCmdLSRead`: take ``count`` received bytes; (NXT_STATUS, bytes)."""

    def message_write(self, queue: int, message: bytes) -> None:
        """Queue 0-19 gets ``message`` (NUL included); a full queue drops its oldest."""

    def message_read(self, queue: int, remove: bool) -> bytes | None:
        """The oldest message of queue 0-19 (NUL included), or None if it is empty."""

    def play_tone(self, frequency: int, duration: int, loop: bool, volume: int) -> None: ...

    def play_file(self, name: str, loop: bool, volume: int) -> None: ...

    def sound_state(self) -> tuple[int, int]:
        """Sound.mod (State, Flags)."""

    def set_sound_state(self, state: int, flags: int) -> None:
        """Sound.mod: State set, Flags ORed in."""

    def stop_sound(self) -> None:
        """The program ended: SOUND_STOP."""

    def button(self, index: int, reset: bool) -> tuple[bool, int]:
        """Button 0-3: (pressed, releases counted); ``reset`` clears the count."""

    def keep_alive(self) -> int:
        """Reset the sleep timer; the sleep timeout in ms."""

    def set_sleep_timeout(self, minutes: int) -> None: ...

    def read_io_map(self, module: str, offset: int, count: int) -> tuple[int, bytes]:
        """A module's IO map by name (loader wildcards allowed): (loader status, bytes)."""

    def write_io_map(self, module: str, offset: int, data: bytes) -> int:
        """Write into a module's IO map: the loader status."""


class Files(Protocol):
    """The loader's file calls. Each returns the 16-bit LOADER_STATUS word: the error code
    in the high byte (0x00 success, 0x87 file not found, …, research system-commands.md
    §6) and the handle in the low byte, plus what the call yields."""

    def open_read(self, name: str) -> tuple[int, int]:
        """OPENREAD: (status, file size)."""

    def open_write(self, name: str, size: int) -> int:
        """OPENWRITEDATA: create a data file of ``size`` bytes."""

    def open_append(self, name: str) -> tuple[int, int]:
        """OPENAPPENDDATA: (status, bytes still free in the file)."""

    def read(self, handle: int, count: int) -> tuple[int, bytes]:
        """READ: (status, the bytes read: fewer at the end of the file)."""

    def write(self, handle: int, data: bytes) -> tuple[int, int]:
        """WRITE: (status, bytes written)."""

    def close(self, handle: int) -> int: ...

    def crop(self, handle: int) -> int:
        """CROPDATAFILE: close a data file and give back its unwritten reserve."""

    def delete(self, name: str) -> int: ...

    def rename(self, old: str, new: str) -> int: ...

    def find(self, pattern: str) -> list[str]:
        """FINDFIRST/FINDNEXT: the names that match, in the loader's order."""
