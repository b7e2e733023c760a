"""OP_SYSCALL wrappers (c_cmd.c `cCmdWrap…`, drawing in c_cmd_drawing.inc).

A syscall's argument is a cluster; each top-level member is one argument, and
the wrappers read and write it as raw memory of a fixed width, whatever type the
program declared (an array member is its dope-vector index). A wrapper returns
None or a status: a negative status ends the program with PROG_ERROR.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import TYPE_CHECKING

from ...protocol.spec import MAX_MESSAGE  # MAX_MESSAGE_SIZE, NUL included
from ...protocol.vocab import INBOXES
from ..flash import HANDLES  # MAX_HANDLES, shared with the system commands
from .errors import Fault, Status, is_fatal
from .ops import SYSCALLS, TC

if TYPE_CHECKING:
    from .machine import Machine

LS_BUFFER = 16  # SIZE_OF_LSBUF
MAX_IOM = 64  # MAX_IOM_BUFFER_SIZE
ILLEGALHANDLE, HANDLEALREADYCLOSED = 0x9300, 0x8800  # loader status words (c_loader.iom)
NO_OF_BTNS = 4
BT_CONNECTIONS = 4  # SIZE_OF_BT_CONNECT_TABLE
INCOMING_QUEUES = len(INBOXES)


def name(number: int) -> str:
    return SYSCALLS[number] if 0 <= number < len(SYSCALLS) else f"#{number}"


class Args:
    """ArgV: where each top-level member of the syscall's cluster lives in the dataspace."""

    def __init__(self, vm: Machine, members: list[int]) -> None:
        self.ds = vm.ds
        self.at = [self._address(m) for m in members]

    def _address(self, i: int) -> int:
        ds = self.ds
        while ds.types[i] == TC.CLUSTER:  # cCmdDSPtr: a cluster is its first member
            if not ds.offsets[i]:
                raise Fault(Status.ERR_BAD_PTR, "a syscall argument is an empty cluster")
            i += 1
        return ds.offsets[i]

    def _unpack(self, fmt: str, n: int, extra: int = 0) -> int:
        try:
            return struct.unpack_from(fmt, self.ds.mem, self.at[n] + extra)[0]
        except (IndexError, struct.error):
            raise Fault(Status.ERR_BAD_PTR, f"syscall argument {n} is missing") from None

    def _pack(self, fmt: str, n: int, value: int) -> None:
        try:
            struct.pack_into(fmt, self.ds.mem, self.at[n], value & MASKS[fmt])
        except (IndexError, struct.error):
            raise Fault(Status.ERR_BAD_PTR, f"syscall argument {n} is missing") from None

    def u8(self, n: int) -> int:
        return self._unpack("<B", n)

    def u16(self, n: int) -> int:
        return self._unpack("<H", n)

    def s16(self, n: int, extra: int = 0) -> int:
        return self._unpack("<h", n, extra)

    def u32(self, n: int) -> int:
        return self._unpack("<I", n)

    def set8(self, n: int, value: int) -> None:
        self._pack("<B", n, value)

    def set16(self, n: int, value: int) -> None:
        self._pack("<H", n, value)

    def set32(self, n: int, value: int) -> None:
        self._pack("<I", n, value)

    def dv(self, n: int) -> int:
        """The dope vector an array argument holds."""
        k = self.u16(n)
        if not 0 < k < len(self.ds.dv_off):
            raise Fault(Status.ERR_ARG, f"syscall argument {n} holds no valid dope vector")
        return k

    def data(self, n: int) -> bytes:
        k, ds = self.dv(n), self.ds
        at, size = ds.dv_off[k], ds.dv_count[k] * ds.dv_size[k]
        return bytes(ds.mem[at:at + size]) if size else b""

    def text(self, n: int) -> bytes:
        """A string argument up to its NUL (a never-assigned string reads as empty)."""
        return self.data(n).split(b"\0", 1)[0]

    def name(self, n: int) -> str:
        return self.text(n).decode("latin-1")

    def put(self, n: int, payload: bytes, count: int | None = None) -> None:
        """Size array argument ``n`` (`cCmdDVArrayAlloc`) and copy ``payload`` in."""
        k, ds = self.dv(n), self.ds
        ds.dv_resize(k, len(payload) if count is None else count)
        if payload:
            ds.mem[ds.dv_off[k]:ds.dv_off[k] + len(payload)] = payload


MASKS = {"<B": 0xFF, "<H": 0xFFFF, "<I": 0xFFFFFFFF}


# -- files (the loader) ---------------------------------------------------------------

def _open(mode: str) -> Callable[[Machine, Args], None]:
    def wrapper(vm: Machine, a: Args) -> None:
        """cCmdWrapFileOpenRead / …Write / …Append: Result, Handle, Name, Length."""
        filename = a.name(2)
        if mode == "r":
            status, length = vm.files.open_read(filename)
        elif mode == "w":
            status, length = vm.files.open_write(filename, a.u32(3)), a.u32(3)
        else:
            status, length = vm.files.open_append(filename)
        if status & 0xFF00 == 0:
            vm.file_table[status & 0xFF] = ("w" if mode != "r" else "r", filename)
        a.set16(0, status & 0xFF00)
        a.set8(1, status & 0xFF)
        if mode != "w":
            a.set32(3, length)
    return wrapper


def file_read(vm: Machine, a: Args) -> int | None:
    """cCmdWrapFileRead: the buffer is sized to Length + 1; Length becomes what was read."""
    length = a.u32(3)
    if length + 1 > 0xFFFF:
        return Status.ERR_MEM
    status, data = vm.files.read(a.u8(1), length)
    a.put(2, data + b"\0", length + 1)
    a.set16(0, status & 0xFF00)
    a.set8(1, status & 0xFF)
    a.set32(3, len(data))
    return None


def file_write(vm: Machine, a: Args) -> None:
    """cCmdWrapFileWrite: Length bytes of the buffer; Length becomes what was written."""
    status, written = vm.files.write(a.u8(1), a.data(2)[:a.u32(3)])
    a.set16(0, status & 0xFF00)
    a.set8(1, status & 0xFF)
    a.set32(3, written)


def file_close(vm: Machine, a: Args) -> None:
    handle = a.u8(1)
    if handle >= HANDLES:
        a.set16(0, ILLEGALHANDLE)
        return
    status = vm.files.close(handle)
    vm.file_table.pop(handle, None)
    a.set16(0, status & 0xFF00)


def file_resolve(vm: Machine, a: Args) -> None:
    """cCmdWrapFileResolveHandle: the program's own handle table, by exact name."""
    wanted = a.name(3)
    for handle, (mode, filename) in sorted(vm.file_table.items()):
        if filename == wanted:
            a.set8(2, mode == "w")
            a.set8(1, handle)
            a.set16(0, 0)
            return
    a.set8(1, 0xFF)
    a.set16(0, HANDLEALREADYCLOSED)


def file_rename(vm: Machine, a: Args) -> None:
    a.set16(0, vm.files.rename(a.name(1), a.name(2)) & 0xFF00)


def file_delete(vm: Machine, a: Args) -> None:
    a.set16(0, vm.files.delete(a.name(1)) & 0xFF00)


def list_files(vm: Machine, a: Args) -> int | None:
    """cCmdWrapListFiles: an array of strings, one per matching file."""
    names = vm.files.find(a.name(1))
    k, ds = a.dv(2), vm.ds
    old = ds.dv_count[k]
    ds.dv_resize(k, len(names))
    for j, filename in enumerate(names):
        at = ds.elem(k, j)
        sub = struct.unpack_from("<H", ds.mem, at)[0] if j < old else ds.alloc_dv(1)
        struct.pack_into("<H", ds.mem, at, sub)
        ds.dv_resize(sub, len(filename) + 1)
        ds.mem[ds.dv_off[sub]:ds.dv_off[sub] + len(filename) + 1] = filename.encode() + b"\0"
    a.set8(0, 0)
    return None


# -- sound, buttons, time, keep-alive -----------------------------------------------------

def sound_file(vm: Machine, a: Args) -> None:
    vm.brick.play_file(a.name(1), a.u8(2) == 1, min(a.u8(3), 4))
    a.set8(0, 0)


def sound_tone(vm: Machine, a: Args) -> None:
    vm.brick.play_tone(a.u16(1), a.u16(2), a.u8(3) == 1, min(a.u8(4), 4))
    a.set8(0, 0)


def sound_get(vm: Machine, a: Args) -> None:
    state, flags = vm.brick.sound_state()
    a.set8(0, state)
    a.set8(1, flags)


def sound_set(vm: Machine, a: Args) -> None:
    vm.brick.set_sound_state(a.u8(1), a.u8(2))
    a.set8(0, a.u8(1))


def read_button(vm: Machine, a: Args) -> None:
    index = a.u8(1)
    if index >= NO_OF_BTNS:
        a.set8(0, Status.ERR_INVALID_PORT)
        a.set8(2, 0)
        a.set8(3, 0)
        return
    pressed, count = vm.brick.button(index, a.u8(4) != 0)
    a.set8(2, pressed)
    a.set8(3, count)
    a.set8(0, 0)


def random_number(vm: Machine, a: Args) -> None:
    a.set16(0, vm.random.next(vm.tick))


def start_tick(vm: Machine, a: Args) -> None:
    a.set32(0, vm.start_tick)


def keep_alive(vm: Machine, a: Args) -> None:
    a.set32(0, vm.brick.keep_alive())


def sleep_timeout(vm: Machine, a: Args) -> None:
    """cCmdWrapSetSleepTimeout: ms to whole minutes (1..59999 ms is one minute)."""
    ms = a.u32(1)
    vm.brick.set_sleep_timeout(0 if ms == 0 else max(1, ms // 60000))
    a.set8(0, 0)


def datalog_times(vm: Machine, a: Args) -> None:
    """cCmdWrapDatalogGetTimes writes ArgV[1] and ArgV[2]: a second member is overwritten
    and a third, if the cluster has one, gets SyncTick (both are 0 here)."""
    for n in (1, 2):
        if n < len(a.at):
            a.set32(n, 0)


# -- drawing --------------------------------------------------------------------------------

def draw_text(vm: Machine, a: Args) -> None:
    vm.screen.clear_if_needed(a.u32(3))
    vm.screen.text(a.s16(1), a.s16(1, 2), a.text(2))
    a.set8(0, 0)


def draw_point(vm: Machine, a: Args) -> None:
    vm.screen.clear_if_needed(a.u32(2))
    vm.screen.pixel(a.s16(1), a.s16(1, 2))
    a.set8(0, 0)


def draw_line(vm: Machine, a: Args) -> None:
    vm.screen.clear_if_needed(a.u32(3))
    vm.screen.line(a.s16(1), a.s16(1, 2), a.s16(2), a.s16(2, 2))
    a.set8(0, 0)


def draw_circle(vm: Machine, a: Args) -> None:
    vm.screen.clear_if_needed(a.u32(3))
    vm.screen.circle(a.s16(1), a.s16(1, 2), a.u8(2))
    a.set8(0, 0)


def draw_rect(vm: Machine, a: Args) -> None:
    vm.screen.clear_if_needed(a.u32(3))
    vm.screen.rect(a.s16(1), a.s16(1, 2), a.s16(2), a.s16(2, 2))
    a.set8(0, 0)


def draw_picture(vm: Machine, a: Args) -> None:
    """cCmdWrapDrawPicture: a missing picture file gives its loader status; drawing .ric
    files is not simulated."""
    vm.screen.clear_if_needed(a.u32(4))
    status, _ = vm.files.open_read(a.name(2))
    if status & 0xFF00:
        a.set8(0, status >> 8)
        return
    vm.files.close(status & 0xFF)
    raise Fault(Status.ERR_INSTR, "DrawPicture of a .ric file is not simulated")


def screen_mode(vm: Machine, a: Args) -> None:
    if a.u8(1) == 0:  # the wrapper reads one byte of ScreenMode
        vm.screen.restore()
    a.set8(0, 0)


# -- low speed (I2C) ---------------------------------------------------------------------

def ls_check(vm: Machine, port: int) -> tuple[int, int]:
    if port >= 4:
        return Status.ERR_COMM_CHAN_INVALID, 0
    return vm.brick.ls_status(port)


def ls_write(vm: Machine, a: Args) -> None:
    """cCmdWrapCommLSWrite via `cCmdLSWrite`."""
    port, data, rx = a.u8(1), a.data(2), a.u8(3)
    if port >= 4:
        status = Status.ERR_COMM_CHAN_INVALID
    elif len(data) > LS_BUFFER or rx > LS_BUFFER:
        status = Status.ERR_INVALID_SIZE
    else:
        status = vm.brick.ls_write(port, data[:0xFF], rx)
    a.set8(0, status)


def ls_status(vm: Machine, a: Args) -> None:
    status, ready = ls_check(vm, a.u8(1))
    a.set8(0, status)
    a.set8(2, ready)


def ls_read(vm: Machine, a: Args) -> None:
    """cCmdWrapCommLSRead: at most what is ready; otherwise the buffer is emptied."""
    port, count = a.u8(1), a.u8(3)
    status, ready = ls_check(vm, port)
    if status >= 0 and ready > 0:
        count = min(count, ready)
        if count > LS_BUFFER:
            status, data = Status.ERR_INVALID_SIZE, b""
        else:
            status, data = vm.brick.ls_read(port, count)
        a.put(2, data, count)
    else:
        a.put(2, b"")
    a.set8(0, status)


# -- mailboxes, Bluetooth, IO maps ------------------------------------------------------------

def message_write(vm: Machine, a: Args) -> int | None:
    """cCmdWrapMessageWrite: queues 0-19, at most 59 bytes with the NUL."""
    queue, message = a.u8(1), a.data(2)
    if queue >= 20:
        status = Status.ERR_INVALID_QUEUE
    elif len(message) > MAX_MESSAGE:
        status = Status.ERR_INVALID_SIZE
    else:
        vm.brick.message_write(queue, message)
        status = Status.NO_ERR
    a.set8(0, status)
    return status if is_fatal(status) else None


def message_read(vm: Machine, a: Args) -> None:
    """cCmdWrapMessageRead: the oldest message, or an empty string and 64 (there are no
    Bluetooth slaves to poll for queues 0-9)."""
    queue, remove = a.u8(1), a.u8(2) != 0
    if queue >= 20:
        a.put(3, b"\0")
        a.set8(0, Status.ERR_INVALID_QUEUE)
        return
    message = vm.brick.message_read(queue, False)
    if message is None or not message:  # an empty message stays queued (GetSize gives 0)
        a.put(3, b"\0")
        a.set8(0, Status.STAT_MSG_EMPTY_MAILBOX if message is None else 0)
        return
    if remove:
        vm.brick.message_read(queue, True)
    a.put(3, message)
    a.set8(0, 0)


def bt_status(vm: Machine, a: Args) -> None:
    """cCmdBTCheckStatus: no connection is configured on a simulated brick."""
    connection = a.u8(1)
    a.set8(0, Status.ERR_INVALID_PORT if connection >= BT_CONNECTIONS
           else Status.ERR_COMM_CHAN_NOT_READY)


def bt_write(vm: Machine, a: Args) -> None:
    """cCmdWrapCommBTWrite: with no connection the data goes nowhere (status uncertain: the
    comm module's answer for an empty slot is not modelled, -32 is what BTCheckStatus says)."""
    a.set8(0, Status.ERR_COMM_CHAN_NOT_READY)


def bt_read(vm: Machine, a: Args) -> int:
    return Status.ERR_INSTR  # cCmdWrapCommBTRead: not implemented, a fatal error


def iomap_read(vm: Machine, a: Args) -> None:
    """cCmdWrapIOMapRead: at most 64 bytes, found by module name (wildcards allowed)."""
    count = a.u16(3)
    if count > MAX_IOM:
        a.put(4, b"")
        a.set8(0, Status.ERR_INVALID_SIZE)
        return
    status, data = vm.brick.read_io_map(a.name(1), a.u16(2), count)
    if status == 0:
        a.put(4, data)
    a.set8(0, status)


def iomap_write(vm: Machine, a: Args) -> None:
    data = a.data(3)
    if len(data) > MAX_IOM:
        a.set8(0, Status.ERR_INVALID_SIZE)
        return
    a.set8(0, vm.brick.write_io_map(a.name(1), a.u16(2), data))


def color_read(vm: Machine, a: Args) -> int:
    """cCmdColorSensorRead on a port without a colour sensor: ERR_COMM_CHAN_NOT_READY, which
    ends the program; colour sensors are not simulated."""
    for n in (3, 4, 5):
        a.put(n, bytes(10), 5)  # NO_OF_COLORS words each
    a.set8(0, Status.ERR_COMM_CHAN_NOT_READY)
    return Status.ERR_COMM_CHAN_NOT_READY


def sem_read(vm: Machine, a: Args) -> None:
    a.set8(0, vm.semaphores[a.u8(1) != 0])


def sem_write(vm: Machine, a: Args) -> None:
    which = a.u8(1) != 0
    value = vm.semaphores[which]
    value = value & ~a.u8(2) if a.u8(3) else value | a.u8(2)
    vm.semaphores[which] = value & 0xFF
    a.set8(0, value)


Wrapper = Callable[["Machine", Args], "int | None"]
WRAPPERS: tuple[Wrapper | None, ...] = (
    _open("r"), _open("w"), _open("a"), file_read, file_write, file_close, file_resolve,
    file_rename, file_delete, sound_file, sound_tone, sound_get, sound_set, draw_text,
    draw_point, draw_line, draw_circle, draw_rect, draw_picture, screen_mode, read_button,
    ls_write, ls_read, ls_status, random_number, start_tick, message_write, message_read,
    bt_status, bt_write, bt_read, keep_alive, iomap_read, iomap_write, color_read,
    None, None, ls_write, ls_read, ls_status, sem_read, sem_write, None, None, None,
    datalog_times, sleep_timeout, list_files,
)
assert len(WRAPPERS) == len(SYSCALLS)
