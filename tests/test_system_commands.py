"""The simulated brick's replies to system commands, byte-exact, per research/system-commands.md.

§1-§2 give the layouts and reply lengths (from c_comm.c cCommInterpreteCmd), §4 the
per-link sizes, §5 what nxt-python, nxt-push and nxt-screenshot send and get. Each
test drives ``SimBrick.handle`` with real telegrams over a named link ("usb" or
"bluetooth", as an endpoint tags them) on a ManualClock.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from nxtfleet.bridge.protocol import (
    BY_NAME,
    StatusError,
    command,
    decode_reply,
    encode_request,
)
from nxtfleet.bridge.sim import flash as fl
from nxtfleet.bridge.sim import flashlayout as layout
from nxtfleet.bridge.sim.brick import SimBrick
from nxtfleet.bridge.sim.clock import ManualClock
from nxtfleet.bridge.sim.flashstore import FlashStore, FlashStoreError
from nxtfleet.bridge.sim.system import COMMAND_ID, MODULES
from nxtfleet.bridge.sim.wire import Wire

PROGRAMS = Path(__file__).resolve().parent.parent / "programs"
PROGRAM_SIZES = {n: (PROGRAMS / n).stat().st_size
                 for n in ("echo.rxe", "idle.rxe", "report.rxe")}
PROG_STATUS = 28  # Command.mod's ProgStatus (NXC's CommandOffsetProgStatus)
PROG_IDLE, PROG_RUNNING, PROG_ERROR = 0, 2, 3


def h(text: str) -> bytes:
    return bytes.fromhex(text)


def blob(size: int) -> bytes:
    """``size`` bytes of a file whose content does not matter, only that it comes back."""
    return bytes(i * 7 % 256 for i in range(size))


def sectors(size: int) -> int:
    """Sectors a file of ``size`` bytes books: ceil((size + 34) / 254) (research §3)."""
    return -(-(size + 34) // 254)


def le32(value: int) -> bytes:
    return value.to_bytes(4, "little")


def name20(text: str) -> bytes:
    return text.encode().ljust(20, b"\0")


class Sim:
    def __init__(self, name: str = "SYS", **brick: Any) -> None:
        self.brick = SimBrick(name, clock=ManualClock(), program_start_delay=0, **brick)
        self.flash = self.brick.system.flash

    def raw(self, telegram: bytes, link: str = "usb") -> bytes | None:
        return self.brick.handle(telegram, link)

    def call(self, name: str, link: str = "usb", **fields: Any) -> dict[str, Any]:
        reply = self.raw(encode_request(name, link_type=link, **fields), link)
        assert reply is not None
        return decode_reply(command(name), reply)

    def status(self, name: str, link: str = "usb", **fields: Any) -> int:
        reply = self.raw(encode_request(name, link_type=link, **fields), link)
        assert reply is not None
        return reply[2]

    def upload(self, name: str, data: bytes, link: str = "usb", chunk: int = 60) -> None:
        """What nxt-push does (research §5): DELETE, OPEN WRITE, WRITEs, CLOSE."""
        self.call("delete", link, file_name=name) if self.flash.get(name) else None
        handle = self.call("open_write", link, file_name=name, file_size=len(data))["handle"]
        for i in range(0, len(data), chunk):
            assert self.call("write", link, handle=handle, data=data[i:i + chunk]) == {
                "handle": handle, "bytes_written": len(data[i:i + chunk])}
        assert self.call("close", link, handle=handle) == {"handle": handle}


@pytest.fixture
def sim() -> Sim:
    return Sim()


# -- reply lengths never shrink (§1) -------------------------------------------------------

VALID: dict[str, dict[str, Any]] = {
    "open_read": {"file_name": "echo.rxe"}, "open_write": {"file_name": "n.txt", "file_size": 4},
    "read": {"handle": 0, "bytes_to_read": 10}, "write": {"handle": 0, "data": b"abcd"},
    "close": {"handle": 0}, "delete": {"file_name": "idle.rxe"},
    "find_first": {"file_name": "*.*"}, "find_next": {"handle": 0},
    "get_firmware_version": {}, "open_write_linear": {"file_name": "l.ric", "file_size": 8},
    "open_write_data": {"file_name": "d.rdt", "file_size": 8},
    "open_append_data": {"file_name": "d.rdt"}, "crop_data_file": {"handle": 0},
    "find_first_module": {"module_name": "*.*"}, "find_next_module": {"handle": 0},
    "close_module_handle": {"handle": 0},
    "read_io_map": {"module_id": 0x000A0001, "offset": 119, "bytes_to_read": 32},
    "write_io_map": {"module_id": 0x000A0001, "offset": 119, "data": b"\xff"},
    "boot": {}, "set_brick_name": {"brick_name": "renamed"}, "get_bt_address": {},
    "get_device_info": {}, "delete_user_flash": {}, "poll_command_length": {"buffer_number": 0},
    "poll_command": {"buffer_number": 0, "command_length": 8}, "bluetooth_factory_reset": {},
}
SIZES = {"open_read": 8, "open_write": 4, "read": 16, "write": 6, "close": 4, "delete": 23,
         "find_first": 28, "find_next": 28, "get_firmware_version": 7, "open_write_linear": 4,
         "open_write_data": 4, "open_append_data": 8, "crop_data_file": 4,
         "find_first_module": 34, "find_next_module": 34, "close_module_handle": 4,
         "read_io_map": 41, "write_io_map": 9, "boot": 7, "set_brick_name": 3,
         "get_bt_address": 10, "get_device_info": 33, "delete_user_flash": 3,
         "poll_command_length": 5, "poll_command": 13, "bluetooth_factory_reset": 3}


def test_valid_covers_every_system_command() -> None:
    assert set(VALID) == {n for n, c in BY_NAME.items() if c.system} == set(SIZES)


@pytest.mark.parametrize("link", ["usb", "bluetooth"])
def test_every_reply_has_its_length_in_sequence_whatever_the_status(link: str) -> None:
    """The table's order runs into errors on purpose (handles closed, files gone, the
    module search held, BOOT over Bluetooth): the lengths stay."""
    sim = Sim()
    statuses = set()
    for _ in range(2):  # the second round mostly fails
        for name, fields in VALID.items():
            telegram = encode_request(name, link_type=link, **fields)
            if name == "boot" and link == "usb":
                telegram = telegram[:-2]  # a wrong string: 8A (the right one ends the brick)
            reply = sim.raw(telegram, link)
            assert reply is not None and reply[:2] == bytes([0x02, BY_NAME[name].opcode])
            assert len(reply) == SIZES[name], name
            statuses.add(reply[2])
    assert {0x00, 0x87, 0x8A} <= statuses and len(statuses) >= 5


@pytest.mark.parametrize("name", sorted(VALID))
def test_no_reply_for_0x81_but_the_command_runs(sim: Sim, name: str) -> None:
    telegram = encode_request(name, reply=False, **VALID[name])
    assert telegram[0] == 0x81 and sim.raw(telegram) is None


def test_a_no_reply_set_brick_name_renames(sim: Sim) -> None:  # leJOS sends it so
    assert sim.raw(encode_request("set_brick_name", reply=False, brick_name="quiet")) is None
    assert sim.call("get_device_info")["brick_name"] == "quiet"


def test_versions() -> None:
    assert Sim().raw(h("01 88")) == h("02 88 00 7c 01 1d 01")


# -- nxt-push, nxt-python's file API (§5) ------------------------------------------------

def test_nxt_push_over_usb_byte_by_byte(sim: Sim) -> None:
    program = blob(300)
    assert sim.raw(h("01 85") + name20("prog.rxe")) == h("02 85 87") + name20("prog.rxe")
    assert sim.raw(h("01 81") + name20("prog.rxe") + h("2c 01 00 00")) == h("02 81 00 00")
    for i in range(5):
        assert sim.raw(h("01 83 00") + program[60 * i:60 * i + 60]) == h("02 83 00 00 3c 00")
    assert sim.raw(h("01 84 00")) == h("02 84 00 00")
    assert sim.flash.files()[0] == ("prog.rxe", 300)
    assert sim.flash.get("prog.rxe").is_linear and sim.flash.get("prog.rxe").content == program


def test_read_over_usb_gives_58_of_60_and_echoes_60(sim: Sim) -> None:
    data = bytes(range(100))
    sim.upload("d.bin", data)
    assert sim.raw(h("01 80") + name20("d.bin")) == h("02 80 00 00 64 00 00 00")
    reply = sim.raw(h("01 82 00 3c 00"))
    assert reply == h("02 82 00 00 3c 00") + data[:58] and len(reply) == 64
    reply = sim.raw(h("01 82 00 2a 00"))  # the exact rest: 42
    assert reply == h("02 82 00 00 2a 00") + data[58:]
    assert sim.raw(h("01 82 00 01 00")) == h("02 82 85 00 01 00 00")  # at the end: 85
    assert sim.raw(h("01 84 00")) == h("02 84 00 00")


def test_read_over_bluetooth_gives_118_and_zero_pads_past_the_end(sim: Sim) -> None:
    data = bytes(range(200))
    sim.upload("d.bin", data, "bluetooth", chunk=118)
    h0 = sim.call("open_read", "bluetooth", file_name="d.bin")["handle"]
    reply = sim.raw(h("01 82") + bytes([h0]) + h("76 00"), "bluetooth")
    assert reply == h("02 82 00") + bytes([h0]) + h("76 00") + data[:118]
    reply = sim.raw(h("01 82") + bytes([h0]) + h("76 00"), "bluetooth")  # 82 left of 118
    assert reply[:6] == h("02 82 85") + bytes([h0]) + h("76 00") and len(reply) == 124
    assert reply[6:] == data[118:] + bytes(36)


def test_a_long_read_over_bluetooth_is_one_long_reply(sim: Sim) -> None:
    sim.upload("d.bin", bytes(range(200)), "bluetooth", chunk=118)
    h0 = sim.call("open_read", "bluetooth", file_name="d.bin")["handle"]
    reply = sim.raw(h("01 82") + bytes([h0]) + h("c8 00"), "bluetooth")  # 200 > 122
    assert len(reply) == 206 and reply[6:] == bytes(range(200))


def test_write_over_bluetooth_takes_125_bytes(sim: Sim) -> None:
    handle = sim.flash.open_write("b.bin", 125)[1]
    reply = sim.raw(h("01 83") + bytes([handle]) + bytes(125), "bluetooth")
    assert reply == h("02 83 00") + bytes([handle]) + h("7d 00")


def test_find_files_as_nxt_python_does(sim: Sim) -> None:
    first = sim.raw(h("01 86") + name20("*.*"))
    assert first == h("02 86 00 00") + name20("report.rxe") + le32(PROGRAM_SIZES["report.rxe"])
    assert sim.raw(h("01 87 00")) == h("02 87 00 00") + name20("idle.rxe") + le32(
        PROGRAM_SIZES["idle.rxe"])  # newest first
    assert sim.raw(h("01 87 00")) == h("02 87 00 00") + name20("echo.rxe") + le32(
        PROGRAM_SIZES["echo.rxe"])
    assert sim.raw(h("01 87 00")) == h("02 87 87 00") + bytes(24)  # the end: zeros after
    assert sim.raw(h("01 84 00")) == h("02 84 00 00")  # still open: nxt-python's CLOSE works
    assert sim.raw(h("01 86") + name20("*.txt")) == h("02 86 87 00") + bytes(24)
    assert sim.raw(h("01 84 00")) == h("02 84 88 00")  # a FIND that found nothing closed


@pytest.mark.parametrize(("telegram", "reply"), [
    (h("01 80") + name20("none.txt"), h("02 80 87 00 00 00 00 00")),
    (h("01 8b") + name20("p.rxe") + h("0a 00 00 00"), h("02 8b 92 00")),  # a program as data
    (h("01 81") + b"x" * 20 + h("0a 00 00 00"), h("02 81 92 00")),  # no NUL: too long
    (h("01 81") + name20("ECHO.RXE") + h("0a 00 00 00"), h("02 81 8f 00")),
    (h("01 81") + name20("big.bin") + h("00 00 02 00"), h("02 81 82 00")),
    (h("01 83 05 61"), h("02 83 93 05 00 00")),  # not open for writing
    (h("01 83 20 61"), h("02 83 93 20 00 00")),
    (h("01 84 10"), h("02 84 00 10")),  # a handle >= 16: 00
    (h("01 84 03"), h("02 84 88 03")),
    (h("01 82 09 04 00"), h("02 82 93 09 04 00 00 00 00 00")),
    (h("01 8c") + name20("echo.rxe"), h("02 8c 8d 00 00 00 00 00")),
    (h("01 8d 07"), h("02 8d 88 07")),
])
def test_error_replies_keep_their_length_and_layout(sim: Sim, telegram: bytes,
                                                    reply: bytes) -> None:
    assert sim.raw(telegram) == reply


# -- modules and IO maps (§2 Modules; nxt-screenshot §5) ----------------------------------

def test_find_modules_lists_the_eleven_in_scheduler_order(sim: Sim) -> None:
    found = [sim.call("find_first_module", module_name="*.*")]
    while True:
        try:
            found.append(sim.call("find_next_module", handle=0))
        except StatusError as e:
            assert e.status == 0x90
            break
    assert [(m["module_name"], m["module_id"], m["io_map_size"]) for m in found] == [
        (f"{n}.mod", i, size) for n, i, size in MODULES]
    assert [m["module_name"] for m in found][:5] == [
        "Comm.mod", "Input.mod", "Button.mod", "Display.mod", "Loader.mod"]
    assert {m["handle"] for m in found} == {0} and {m["module_size"] for m in found} == {0}
    sizes = {m["module_name"]: m["io_map_size"] for m in found}
    assert sizes["Loader.mod"] == 8 and sizes["Display.mod"] == 1720  # research §2
    assert sizes["Command.mod"] == 32824 + 4  # NXC's CommandOffsetSyncTick, then a ULONG


def test_one_module_search_at_a_time_even_a_failed_one(sim: Sim) -> None:
    """nxt-python's find_modules sends no CLOSE MODULE HANDLE after a 90 (§5)."""
    assert sim.raw(h("01 90") + name20("Nothing.mod")) == h("02 90 90 00") + bytes(30)
    assert sim.status("find_first_module", module_name="Display.mod") == 0x81
    assert sim.raw(h("01 92 07")) == h("02 92 00 00")
    reply = sim.raw(h("01 90") + name20("DISPLAY.MOD"))
    assert reply == h("02 90 00 00") + name20("Display.mod") + h("01 00 0a 00 00 00 00 00 b8 06")


def test_nxt_screenshot_reads_the_display_memory(sim: Sim) -> None:
    screen = sim.brick.system.iomaps.display_normal
    assert len(screen) == 800
    screen[:] = bytes(i % 251 for i in range(800))  # what a program drew
    got = b""
    for i in range(25):
        reply = sim.raw(h("01 94 01 00 0a 00") + (119 + 32 * i).to_bytes(2, "little")
                        + h("20 00"))
        assert len(reply) == 41 and reply[:9] == h("02 94 00 01 00 0a 00 20 00")
        got += reply[9:]
    assert got == bytes(screen)


@pytest.mark.parametrize(("link", "asked", "length"), [
    ("usb", 60, 64), ("usb", 55, 64), ("bluetooth", 130, 128), ("bluetooth", 100, 109)])
def test_read_io_map_clamps_per_link(sim: Sim, link: str, asked: int, length: int) -> None:
    telegram = h("01 94 01 00 0a 00 00 00") + asked.to_bytes(2, "little")
    reply = sim.raw(telegram, link)
    assert len(reply) == length and reply[2] == 0
    assert int.from_bytes(reply[7:9], "little") == length - 9


@pytest.mark.parametrize(("telegram", "reply"), [
    (h("01 94 01 00 09 00 04 00 08 00"), h("02 94 91 01 00 09 00 00 00") + bytes(8)),  # past 8
    (h("01 94 07 00 07 00 00 00 04 00"), h("02 94 90 07 00 07 00 00 00") + bytes(4)),
    (h("01 95 07 00 07 00 00 00 01 00 ff"), h("02 95 90 07 00 07 00 00 00")),
    (h("01 95 01 00 09 00 07 00 02 00 ff ff"), h("02 95 91 01 00 09 00 00 00")),
])
def test_io_map_errors(sim: Sim, telegram: bytes, reply: bytes) -> None:
    assert sim.raw(telegram) == reply


def test_write_io_map_of_the_loader_changes_what_device_info_reports(sim: Sim) -> None:
    """GET DEVICE INFO reads the Loader IOMap's copy: a write there shows (as on a brick)."""
    assert sim.raw(h("01 95 01 00 09 00 04 00 04 00 10 27 00 00")) == h(
        "02 95 00 01 00 09 00 04 00")
    assert sim.call("get_device_info")["free_flash"] == 10_000
    assert sim.status("delete", file_name="nothing") == 0x87  # any DELETE refreshes it
    assert sim.call("get_device_info")["free_flash"] == sim.flash.free_user_flash


def test_write_io_map_draws_on_the_display(sim: Sim) -> None:
    assert sim.call("write_io_map", module_id=0x000A0001, offset=119 + 100,
                    data=b"\xff\x81") == {"module_id": 0x000A0001, "bytes_written": 2}
    assert bytes(sim.brick.system.iomaps.display_normal[100:102]) == b"\xff\x81"


# -- brick name, address, free flash -------------------------------------------------------

def test_set_brick_name_shows_in_device_info_at_once(sim: Sim) -> None:
    assert sim.raw(h("01 98") + b"ROBOT\0") == h("02 98 00")  # an unpadded name works
    info = sim.raw(h("01 9b"))
    assert info[3:18] == b"ROBOT".ljust(15, b"\0")
    sim.raw(h("01 98") + b"0123456789abcdefXYZ")  # no NUL: 15 characters kept
    assert sim.raw(h("01 9b"))[3:18] == b"0123456789abcde"  # 15: no NUL left (§7 pitfall 10)
    assert sim.brick.name == "0123456789abcde"


def test_get_bt_address(sim: Sim) -> None:
    assert sim.raw(h("01 9a")) == h("02 9a 00") + sim.brick.address + h("00")


def test_device_info_free_flash_follows_the_flash(sim: Sim) -> None:
    free = 477 - sum(sectors(size) for size in PROGRAM_SIZES.values())  # the shipped programs
    default = layout.free_space(free)
    assert sim.call("get_device_info")["free_flash"] == default
    sim.upload("a.bin", bytes(1000))
    assert sim.call("get_device_info")["free_flash"] == layout.free_space(free - 5)
    sim.call("delete", file_name="a.bin")
    assert sim.call("get_device_info")["free_flash"] == default


def test_delete_user_flash_erases_everything(sim: Sim) -> None:
    assert sim.raw(h("01 a0")) == h("02 a0 00")
    assert sim.call("get_device_info")["free_flash"] == 121_124
    assert sim.status("find_first", file_name="*.*") == 0x87
    assert sim.status("start_program", file_name="echo.rxe") == 0xC0


# -- POLL, BOOT, factory reset, unknown opcodes ---------------------------------------------

@pytest.mark.parametrize(("link", "asked", "reply"), [
    ("usb", 59, h("02 a2 00 00 00") + bytes(59)),  # SIZE_OF_USBDATA - 5 = 59 (§ note)
    ("usb", 60, h("02 a2 8a 00 00")),
    ("bluetooth", 121, h("02 a2 00 00 00") + bytes(121)),
    ("bluetooth", 122, h("02 a2 8a 00 00")),
])
def test_poll_command_clamps_per_link(sim: Sim, link: str, asked: int, reply: bytes) -> None:
    assert sim.raw(h("01 a2 00") + bytes([asked]), link) == reply


def test_poll_buffers(sim: Sim) -> None:
    assert sim.raw(h("01 a1 00")) == h("02 a1 00 00 00")
    sim.brick.system.poll[1] += b"hello"
    assert sim.raw(h("01 a1 01")) == h("02 a1 00 01 05")
    assert sim.raw(h("01 a2 01 03")) == h("02 a2 00 01 03") + b"hel"
    assert sim.raw(h("01 a2 01 04")) == h("02 a2 00 01 02") + b"lo\0\0"


def test_boot_only_over_usb_and_then_the_brick_is_gone(sim: Sim) -> None:
    samba = h("01 97") + b"Let's dance: SAMBA\0"
    assert sim.raw(samba, "bluetooth") == h("02 97 8a 00 00 00 00")
    assert sim.raw(h("01 97") + b"Let's dance: SAMBO\0") == h("02 97 8a 00 00 00 00")
    assert sim.raw(samba) == h("02 97 00") + b"Yes\0"
    assert sim.raw(h("01 88")) is None and sim.raw(h("00 0b")) is None


def test_bluetooth_factory_reset_only_over_usb(sim: Sim) -> None:
    assert sim.raw(h("01 a4"), "bluetooth") == h("02 a4 8a")
    assert sim.raw(h("01 a4")) == h("02 a4 00")


@pytest.mark.parametrize("opcode", [0x8A, 0x8E, 0x93, 0xA3, 0xA5, 0xFF])
def test_unknown_system_opcodes_echo_the_stale_output_buffer(sim: Sim, opcode: int) -> None:
    assert sim.raw(h("01 88")) == h("02 88 00 7c 01 1d 01")  # what the USB buffer holds
    assert sim.raw(bytes([0x01, opcode])) == bytes([0x02, opcode]) + h("00 7c")
    assert sim.raw(bytes([0x01, opcode]) + h("00 00 00")) == bytes([0x02, opcode]) + h(
        "00 7c 01 1d 01")
    sim.raw(h("01 9a"), "bluetooth")  # the Bluetooth buffer is another one
    assert sim.raw(bytes([0x01, opcode]), "bluetooth") == bytes([0x02, opcode]) + h("00 00")
    assert sim.raw(bytes([0x81, opcode])) is None


# -- links: what USB cleans up, what Bluetooth leaks (§1, §7 pitfall 1) ------------------------

@pytest.mark.parametrize(("link", "retry"), [("usb", 0x00), ("bluetooth", 0x8F)])
def test_a_pulled_usb_cable_closes_its_handles_bluetooth_keeps_them(link: str,
                                                                    retry: int) -> None:
    sim = Sim()
    wire = Wire(sim.brick)
    handle = sim.call("open_write", link, file_name="up.rxe", file_size=500)["handle"]
    sim.call("write", link, handle=handle, data=bytes(50))
    wire.drop()  # the link is gone mid-upload
    wire.restore()
    assert sim.status("open_write", link, file_name="up.rxe", file_size=500) == retry
    assert sim.status("find_first", link, file_name="up.rxe") == 0x87


# -- programs in the flash --------------------------------------------------------------------

def prog_status(sim: Sim) -> int:
    """Command.mod's ProgStatus, read as a host reads it (READ IO MAP)."""
    return sim.call("read_io_map", module_id=COMMAND_ID, offset=PROG_STATUS,
                    bytes_to_read=1)["data"][0]


def test_an_uploaded_rxe_runs_on_the_vm(sim: Sim) -> None:
    sim.upload("mine.rxe", (PROGRAMS / "echo.rxe").read_bytes())
    assert prog_status(sim) == PROG_IDLE
    assert sim.call("start_program", file_name="mine.rxe") == {}
    sim.brick.advance()
    assert sim.call("get_current_program_name") == {"file_name": "mine.rxe"}
    assert prog_status(sim) == PROG_RUNNING
    sim.call("message_write", inbox=1, message="executed")
    sim.brick.clock.advance(0.01)
    assert sim.call("message_read", remote_inbox=11)["message"] == b"executed"


def test_a_file_that_is_not_a_program_ends_with_prog_error(sim: Sim) -> None:
    sim.upload("notes.rxe", b"just text")  # linear, but no RXE header
    sim.upload("data.txt", (PROGRAMS / "idle.rxe").read_bytes())  # a program, not linear
    for name, why in (("notes.rxe", "not a program the firmware runs"),
                      ("data.txt", "cannot open data.txt: not a linear file")):
        assert sim.status("start_program", file_name=name) == 0x00  # the file exists
        sim.brick.clock.advance(0.01)
        assert sim.status("get_current_program_name") == 0xEC
        assert prog_status(sim) == PROG_ERROR  # through the end-of-program display
        ending = sim.brick.runner.ending
        assert (ending.program, ending.status, why in ending.error) == (name, 3, True)
        sim.brick.clock.advance(1.0)
        assert prog_status(sim) == PROG_IDLE
        assert all(handle.status == fl.FREE for handle in sim.flash.handles)


def test_a_running_program_is_busy_for_delete(sim: Sim) -> None:
    """cCmdActivateProgram keeps its file open (OPENREADLINEAR) until the program is
    dropped: DELETE answers 0x8B meanwhile (research §3)."""
    sim.call("start_program", file_name="idle.rxe")
    sim.brick.clock.advance(0.01)
    assert sim.status("delete", file_name="idle.rxe") == 0x8B
    assert sim.status("open_write", file_name="idle.rxe", file_size=10) == 0x8F
    sim.call("stop_program")
    sim.brick.clock.advance(0.01)
    assert sim.call("delete", file_name="idle.rxe") == {"file_name": "idle.rxe"}


def test_programs_are_found_ignoring_case_and_a_deleted_one_is_gone(sim: Sim) -> None:
    assert sim.status("start_program", file_name="ECHO.RXE") == 0x00
    sim.brick.advance()
    assert sim.call("get_current_program_name") == {"file_name": "ECHO.RXE"}  # as sent
    sim.call("stop_program")
    sim.brick.clock.advance(0.01)  # the program's file is closed when it is dropped
    sim.call("delete", file_name="echo.rxe")
    assert sim.status("start_program", file_name="echo.rxe") == 0xC0


def test_the_preloaded_files_are_a_parameter() -> None:
    sim = Sim(flash=fl.Flash({"line.rxe": blob(2048), "notes.txt": b"hi"}))
    assert sim.flash.files() == [("notes.txt", 2), ("line.rxe", 2048)]
    assert sim.status("start_program", file_name="echo.rxe") == 0xC0
    assert sim.status("start_program", file_name="line.rxe") == 0x00


# -- persistence (nxtfleet sim --flash DIR) ----------------------------------------------------

def test_the_flash_and_name_survive_a_restart(tmp_path: Path) -> None:
    store = FlashStore(tmp_path / "brick")
    sim = Sim()
    sim.brick.system.store = store
    sim.upload("kept.rxe", blob(700))
    sim.call("set_brick_name", brick_name="renamed")
    handle = sim.call("open_write", file_name="partial.txt", file_size=100)["handle"]
    sim.call("write", handle=handle, data=b"lost")  # never closed: lost at the restart
    name, flash = store.load()
    assert name == "renamed"
    again = Sim(flash=flash)
    assert again.flash.files() == [("kept.rxe", 700), *((n, PROGRAM_SIZES[n]) for n in (
        "report.rxe", "idle.rxe", "echo.rxe"))]
    assert again.flash.get("kept.rxe").content == blob(700)
    assert again.status("open_write", file_name="partial.txt", file_size=100) == 0x00


@pytest.mark.parametrize(("content", "fragment"), [
    ("{", "not readable as a flash image"), ("[]", "not a flash image"),
    ('{"format": "nxtfleet-flash/1", "brick_name": "x", "files": [{}]}', "not a flash image"),
    ('{"format": "nxtfleet-flash/1", "brick_name": "' + "n" * 16 + '", "files": []}',
     "at most 15 characters"),
    ('{"format": "other", "files": []}', "not a flash image"),
])
def test_a_bad_flash_image_is_refused_with_a_reason(tmp_path: Path, content: str,
                                                    fragment: str) -> None:
    (tmp_path / "flash.json").write_text(content)
    with pytest.raises(FlashStoreError, match=fragment):
        FlashStore(tmp_path).load()
    assert (tmp_path / "flash.json").read_text() == content  # never overwritten


def test_a_new_name_is_what_nxtfleet_scan_finds_on_usb() -> None:
    """nxtfleet scan asks each NXT on USB GET DEVICE INFO (bridge/link/usb.py find_bricks)."""
    from nxtfleet.bridge.client import Brick
    from nxtfleet.bridge.link import open_link
    from nxtfleet.bridge.link.usb import find_bricks
    from nxtfleet.bridge.sim.usb_backend import SimUsbBackend

    backend = SimUsbBackend([Wire(SimBrick("before"))])
    with Brick(open_link("usb:before", backend=backend)) as brick:
        brick.set_brick_name(brick_name="after")
    assert [b["name"] for b in find_bricks(backend, names=True)] == ["after"]
