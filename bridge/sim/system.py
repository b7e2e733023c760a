"""The simulated brick's system commands (type 0x01), as c_comm.c answers them.

``System.handle(telegram, link)`` is ``cCommInterpreteCmd``: one handler per
command of the table, files through the loader model (flash.py), modules and
IO maps through ``IoMaps``. What it keeps (research/system-commands.md §1-§5):

- reply lengths fixed per command whatever the status (errors padded with
  zeros); READ, READ IO MAP and POLL COMMAND carry as many bytes as asked,
  clamped per link: USB 58 / 55 / 59, Bluetooth 122 (more: one long reply) /
  119 / 121; BOOT and BLUETOOTH FACTORY RESET answer 0x8A unless over USB;
- handles opened over USB are closed when the cable is pulled (``usb_unplugged``);
  Bluetooth leaves them open, as the firmware does;
- an opcode c_comm.c has no case for (0x8A OPEN READ LINEAR is internal, 0xA3,
  the gaps) is answered with what its output buffer last held: ``02 op`` and as
  many stale bytes as the telegram had (only system replies are kept there);
- SET BRICK NAME shows at once in GET DEVICE INFO, which reports the Loader
  IOMap's free-flash copy (refreshed only at the commands flash.py names);
- the live parts of the IO maps: Display's screen (what a program draws), Loader's
  free flash, Command's ProgStatus and FileName (the runner's, runner.py); a
  program's IOMapRead/IOMapWrite find a module as c_cmd.c does (the one module search,
  shared with FIND FIRST MODULE).

Not modelled: Bluetooth telegrams over 128 bytes (the firmware's extended WRITE),
the Bluetooth update machine (so 0x94 "Bluetooth busy" never comes), SAM-BA
itself (after BOOT the brick answers nothing), live fields of the IO maps other
than those above.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from ..protocol import codec
from ..protocol.spec import BOOT_STRING, NO_REPLY, TELEGRAM_LIMITS
from ..protocol.status import NAMES
from . import flash as fl

if TYPE_CHECKING:
    from .flashstore import FlashStore

FIRMWARE = {"protocol_minor": 124, "protocol_major": 1, "firmware_minor": 29,
            "firmware_major": 1}  # c_loader.iom PROTOCOLVERSION 1.124, FIRMWAREVERSION 1.29
MODULE_NOT_FOUND, OUT_OF_BOUNDARY = NAMES["module_not_found"], NAMES["out_of_boundary"]

Reply = tuple[int, dict[str, Any]]


# -- IO maps (m_sched.c's module list, each module's HEADER and IOMap struct) --------

# Name, ModuleID and sizeof(IOMAP*) of the 1.29 structs, in m_sched.c's order (the
# order FIND FIRST MODULE lists them). Sizes from the .iom structs compiled for a
# 32-bit target; research/system-commands.md §2 agrees on Loader 8 and Display 1720.
# Command's enum ProgStatus is one byte: NXC's NBCCommon.h (offsets that programs use on
# bricks) puts Awake at 29 and SyncTick at 32824, so IOMAPCMD ends at 32828.
MODULES = (
    ("Comm", 0x00050001, 1896), ("Input", 0x00030001, 416), ("Button", 0x00040001, 36),
    ("Display", 0x000A0001, 1720), ("Loader", 0x00090001, 8), ("Low Speed", 0x000B0001, 167),
    ("Output", 0x00020001, 100), ("Sound", 0x00080001, 30), ("IOCtrl", 0x00060001, 2),
    ("Command", 0x00010001, 32828), ("Ui", 0x000C0001, 40),
)
DISPLAY_NORMAL = (119, 800)  # c_display.iom: offset of Normal[8][100], its size
# c_cmd.iom IOMAPCMD as NXC reaches it (NBCCommon.h CommandOffset*): FormatString at 0,
# OffsetDS 24, OffsetDVA 26, ProgStatus 28, Awake 29, FileName[20] at 32.
CMD_FORMAT, CMD_OFFSET_DS, CMD_PROG_STATUS, CMD_AWAKE, CMD_FILE_NAME = 0, 24, 28, 29, 32
COMMAND_ID, DISPLAY_ID = 0x00010001, 0x000A0001


@dataclass
class Module:
    name: str  # "<Name>.mod" (c_loader.c cLoaderGetModuleName)
    id: int
    iomap: bytearray


class IoMaps:
    """The eleven modules' IO maps. Display's screen and Loader's map are live views."""

    def __init__(self, loader: bytearray) -> None:
        self.modules = [Module(f"{name}.mod", mid, loader if name == "Loader" else
                               bytearray(size)) for name, mid, size in MODULES]
        self.by_id = {m.id: m for m in self.modules}
        offset, size = DISPLAY_NORMAL
        # The display memory a VM draws into: 8 pages of 100 columns, bit 0 the top row.
        self.display_normal = memoryview(self.by_id[DISPLAY_ID].iomap)[offset:offset + size]
        # cCmdInit: the format string, no dataspace yet (0xFFFF), PROG_IDLE, awake
        self.command = self.by_id[COMMAND_ID].iomap
        self.command[CMD_FORMAT:CMD_FORMAT + 13] = b"MindstormsNXT"
        self.command[CMD_OFFSET_DS:CMD_OFFSET_DS + 4] = b"\xff" * 4
        self.command[CMD_AWAKE] = 1


# -- the command interpreter ----------------------------------------------------------

@dataclass
class _ModuleSearch:  # c_loader.c VarsLoader: one module search at a time, for everyone
    open: bool = False
    index: int = 0
    key: tuple[bytes, int] = (b"", fl.EXACT)


class Named(Protocol):
    """What the system commands see of the brick (brick.py's SimBrick is one)."""

    name: str  # SET BRICK NAME writes it
    address: bytes


@dataclass
class System:
    brick: Named
    flash: fl.Flash
    store: FlashStore | None = None
    iomaps: IoMaps = field(init=False)
    usb_handles: set[int] = field(default_factory=set)  # dUsbInsertHandle
    # POLL COMMAND's buffers: 0 the USB poll buffer, 1 the high-speed port's (nothing
    # fills them yet: a program writes them through IO maps on a real brick).
    poll: dict[int, bytearray] = field(default_factory=lambda: {0: bytearray(), 1: bytearray()})
    in_samba: bool = False  # after BOOT: the brick has left the NXT protocol
    _search: _ModuleSearch = field(default_factory=_ModuleSearch)
    _out: dict[str, bytearray] = field(init=False)  # UsbOutBuf, BtOutBuf
    _link: str = "usb"
    _saved: tuple[int, str] = (-1, "")

    def __post_init__(self) -> None:
        self.iomaps = IoMaps(self.flash.iomap)
        self._out = {link: bytearray(size) for link, size in TELEGRAM_LIMITS.items()}
        self._handlers: dict[str, Callable[..., Reply]] = {
            c.name: getattr(self, "_" + c.name) for c in codec.BY_NAME.values() if c.system}
        self._saved = (self.flash.generation, self.brick.name)

    def handle(self, telegram: bytes, link: str) -> bytes | None:
        """The reply to a system telegram that arrived over ``link`` (None for 0x81)."""
        self._link = link
        cmd, wire = codec.decode_request(telegram)
        if cmd is None:  # no case in cCommInterpreteCmd: the reply keeps the stale buffer
            out = self._out[link]
            reply = bytes((0x02, telegram[1])) + bytes(out[2:min(len(telegram) + 2, len(out))])
        else:
            status, fields = self._handlers[cmd.name](**wire)
            reply = codec.encode_reply(cmd, status, **fields)
            self._out[link][:len(reply)] = reply[:len(self._out[link])]
        self._persist()
        return None if telegram[0] & NO_REPLY else reply

    def usb_unplugged(self) -> None:
        """The cable is pulled: close every handle opened over USB (c_comm.c cCommCtrl)."""
        for h in sorted(self.usb_handles):
            self.flash.close(h)
        self.usb_handles.clear()

    def find_file(self, pattern: str) -> str | None:
        """What STARTPROGRAM and PLAYSOUNDFILE do first (c_cmd.c cCmdHandleRemoteCommands):
        FIND FIRST, then CLOSE. The stored name, or None (no file, or no handle free)."""
        status, h, found = self.flash.find_first(pattern)
        if status != fl.OK or found is None:
            return None
        self.flash.close(h)
        return found.name

    def set_program_status(self, status: int, file_name: str | None = None) -> None:
        """Command.mod's ProgStatus (PROGRAM_STATUS) and, when the UI starts a file, the
        FileName it copies there (Functions.inl cUiFileRun)."""
        self.iomaps.command[CMD_PROG_STATUS] = status
        if file_name is not None:
            name = file_name.encode("latin-1")[:fl.NAME_MAX]
            self.iomaps.command[CMD_FILE_NAME:CMD_FILE_NAME + 20] = name.ljust(20, b"\0")

    # -- a program's IOMapRead / IOMapWrite (c_cmd.c cCmdWrapIOMapRead, …Write) ---------

    def _program_module(self, name: str) -> tuple[int, Module | None]:
        """FINDFIRSTMODULE by name (wildcards allowed, the first match), then
        CLOSEMODHANDLE: the one module search is closed, whoever opened it."""
        status, found = self._find_first_module(name.encode("latin-1"))
        self._close_module_handle(0)
        module = self.iomaps.by_id.get(found.get("module_id", -1)) if status == fl.OK else None
        return status, module

    def program_read_io_map(self, name: str, offset: int, count: int) -> tuple[int, bytes]:
        """(loader status byte, data) as c_loader.c IOMAPREAD answers a program."""
        status, module = self._program_module(name)
        if module is None:
            return status, b""
        if offset + count > len(module.iomap):
            return OUT_OF_BOUNDARY, b""
        return fl.OK, bytes(module.iomap[offset:offset + count])

    def program_write_io_map(self, name: str, offset: int, data: bytes) -> int:
        status, module = self._program_module(name)
        if module is None:
            return status
        if offset + len(data) > len(module.iomap):
            return OUT_OF_BOUNDARY
        module.iomap[offset:offset + len(data)] = data
        return fl.OK

    def _persist(self) -> None:
        now = (self.flash.generation, self.brick.name)
        if self.store is not None and now != self._saved:
            self._saved = now
            self.store.save(self.brick.name, self.flash)

    @property
    def _usb(self) -> bool:
        return self._link == "usb"

    def _opened(self, status: int, h: int) -> None:
        if status == fl.OK and self._usb:
            self.usb_handles.add(h)

    # -- one method per command: wire fields in, (status, reply fields) out -----------

    def _open_read(self, file_name: bytes) -> Reply:
        status, h, size = self.flash.open_read(_text(file_name))
        self._opened(status, h)
        return status, {"handle": h, "file_size": size}

    def _open(self, name: str, size: int, kind: str) -> Reply:
        status, h = self.flash.open_write(name, size, kind)
        self._opened(status, h)
        return status, {"handle": h}

    def _open_write(self, file_name: bytes, file_size: int) -> Reply:
        name = _text(file_name)
        return self._open(name, file_size, "linear" if fl.is_sys_file_name(name) else "system")

    def _open_write_linear(self, file_name: bytes, file_size: int) -> Reply:
        return self._open(_text(file_name), file_size, "linear")

    def _open_write_data(self, file_name: bytes, file_size: int) -> Reply:
        name = _text(file_name)
        if fl.is_sys_file_name(name):  # c_comm.c: a program can never be a data file
            return fl.ILLEGAL_NAME, {"handle": 0}
        return self._open(name, file_size, "data")

    def _open_append_data(self, file_name: bytes) -> Reply:
        status, h, available = self.flash.open_append(_text(file_name))
        self._opened(status, h)
        return status, {"handle": h, "available_size": available}

    def _read(self, handle: int, bytes_to_read: int) -> Reply:
        # USB clamps to its 64-byte buffer; Bluetooth streams a longer reply in one go.
        count = min(bytes_to_read, TELEGRAM_LIMITS["usb"] - 6) if self._usb else bytes_to_read
        status, data = self.flash.read(handle, count)
        return status, {"handle": handle, "bytes_read": bytes_to_read,  # the request's count
                        "data": data.ljust(count, b"\0")}

    def _write(self, handle: int, data: bytes) -> Reply:
        status, written = self.flash.write(handle, data)
        return status, {"handle": handle, "bytes_written": written}

    def _close(self, handle: int) -> Reply:
        if self._usb:
            self.usb_handles.discard(handle)
        status, h = self.flash.close(handle)
        return status, {"handle": h}

    def _crop_data_file(self, handle: int) -> Reply:
        status, h = self.flash.crop(handle)
        return status, {"handle": h}

    def _delete(self, file_name: bytes) -> Reply:
        status = self.flash.delete(_text(file_name))
        return status, {"file_name": file_name.split(b"\0", 1)[0]}  # the request's name

    def _found(self, status: int, h: int, file: fl.File | None) -> Reply:
        if file is None:
            return status, {"handle": h}  # the rest zeros
        return status, {"handle": h, "file_name": file.name.encode("latin-1"),
                        "file_size": file.file_size}

    def _find_first(self, file_name: bytes) -> Reply:
        status, h, file = self.flash.find_first(_text(file_name))
        self._opened(status, h)
        return self._found(status, h, file)

    def _find_next(self, handle: int) -> Reply:
        return self._found(*self.flash.find_next(handle))

    def _get_firmware_version(self) -> Reply:
        return fl.OK, dict(FIRMWARE)

    def _next_module(self) -> Reply:
        """c_loader.c cLoaderFindModule: the next module whose "<Name>.mod" matches."""
        s = self._search
        for i in range(s.index, len(self.iomaps.modules)):
            module = self.iomaps.modules[i]
            if fl.matches(module.name, s.key):
                s.index = i + 1
                return fl.OK, {"handle": 0, "module_name": module.name.encode(),
                               "module_id": module.id, "module_size": 0,  # "not used so far"
                               "io_map_size": len(module.iomap)}
        return MODULE_NOT_FOUND, {}

    def _find_first_module(self, module_name: bytes) -> Reply:
        if self._search.open:  # even a search that found nothing holds the one slot
            return fl.NO_MORE_HANDLES, {}
        self._search = _ModuleSearch(True, 0, fl.search_key(_text(module_name)))
        return self._next_module()

    def _find_next_module(self, handle: int) -> Reply:
        return self._next_module()  # the handle is ignored

    def _close_module_handle(self, handle: int) -> Reply:
        self._search.open = False
        return fl.OK, {"handle": 0}

    def _read_io_map(self, module_id: int, offset: int, bytes_to_read: int) -> Reply:
        count = min(bytes_to_read, TELEGRAM_LIMITS[self._link] - 9)
        module = self.iomaps.by_id.get(module_id)
        fields: dict[str, Any] = {"module_id": module_id, "bytes_read": 0, "data": bytes(count)}
        if module is None:
            return MODULE_NOT_FOUND, fields
        if offset + count > len(module.iomap):
            return OUT_OF_BOUNDARY, fields
        fields.update(bytes_read=count, data=bytes(module.iomap[offset:offset + count]))
        return fl.OK, fields

    def _write_io_map(self, module_id: int, offset: int, bytes_to_write: int,
                      data: bytes) -> Reply:
        module = self.iomaps.by_id.get(module_id)
        if module is None:
            return MODULE_NOT_FOUND, {"module_id": module_id}
        if offset + bytes_to_write > len(module.iomap):
            return OUT_OF_BOUNDARY, {"module_id": module_id}
        # The count is never checked against the telegram: bytes past it are what the
        # buffer held (zeros here).
        module.iomap[offset:offset + bytes_to_write] = data.ljust(bytes_to_write, b"\0")
        return fl.OK, {"module_id": module_id, "bytes_written": bytes_to_write}

    def _boot(self, boot_string: bytes) -> Reply:
        if not self._usb or boot_string[:len(BOOT_STRING)] != BOOT_STRING:
            return fl.UNDEFINED, {}
        self.in_samba = True  # IOCtrl PowerOn = BOOT: SAM-BA, gone until reflashed
        return fl.OK, {"answer": b"Yes"}

    def _set_brick_name(self, brick_name: bytes) -> Reply:
        # cCommInsertBtName: up to 15 bytes, to the first NUL, straight into BrickData.Name
        self.brick.name = brick_name.split(b"\0", 1)[0][:15].decode("latin-1")
        return fl.OK, {}

    def _get_bt_address(self) -> Reply:
        return fl.OK, {"bt_address": self.brick.address + b"\0"}

    def _get_device_info(self) -> Reply:
        # Link quality is never updated (0); free flash is the Loader IOMap's copy.
        return fl.OK, {"brick_name": self.brick.name.encode("latin-1"),
                       "bt_address": self.brick.address + b"\0", "signal_strength": 0,
                       "free_flash": self.flash.free_flash_copy}

    def _delete_user_flash(self) -> Reply:
        self.flash.delete_all()
        self.usb_handles.clear()
        return fl.OK, {}

    def _poll_command_length(self, buffer_number: int) -> Reply:
        pending = len(self.poll[0 if buffer_number == 0 else 1])
        return fl.OK, {"buffer_number": buffer_number, "command_length": pending}

    def _poll_command(self, buffer_number: int, command_length: int) -> Reply:
        # SIZE_OF_USBDATA - 5 is 59, not 57: its macro's "1 + 1" lacks parentheses.
        most = 59 if self._usb else TELEGRAM_LIMITS["bluetooth"] - 7
        if command_length > most:
            return fl.UNDEFINED, {"buffer_number": buffer_number, "command_length": 0}
        buffer = self.poll[0 if buffer_number == 0 else 1]
        data = bytes(buffer[:command_length])
        del buffer[:command_length]
        return fl.OK, {"buffer_number": buffer_number, "command_length": len(data),
                       "data": data.ljust(command_length, b"\0")}

    def _bluetooth_factory_reset(self) -> Reply:
        # Over USB the BC4 chip is reset (no pairings to forget here); over Bluetooth 0x8A.
        return (fl.OK if self._usb else fl.UNDEFINED), {}


def _text(field_bytes: bytes) -> str:
    return field_bytes.split(b"\0", 1)[0].decode("latin-1")
