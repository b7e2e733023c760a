"""The flash file system model against the facts of research/system-commands.md §3 and §7.

Those facts were verified by compiling LEGO's d_loader.c and c_loader.c on a host
over an emulated flash; each case below names the one it checks. Where this
model follows the code against the note, the case says so.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nxtfleet.bridge.protocol import STATUS
from nxtfleet.bridge.sim import flash as fl
from nxtfleet.bridge.sim import flashlayout as layout
from nxtfleet.bridge.sim.flash import Flash
from nxtfleet.bridge.sim.flashstore import restore, snapshot

Check = Callable[[Flash], None]


def upload(flash: Flash, name: str, data: bytes, kind: str = "system") -> int:
    """OPEN WRITE*, WRITE in 61-byte pieces, CLOSE: the OPEN status (0 when stored)."""
    status, h = flash.open_write(name, len(data), kind)
    if status:
        return status
    for i in range(0, len(data), 61):
        assert flash.write(h, data[i:i + 61]) == (fl.OK, len(data[i:i + 61]))
    assert flash.close(h) == (fl.OK, h)
    return fl.OK


def names(flash: Flash) -> list[str]:
    return [n for n, _ in flash.files()]


def fill_handles(flash: Flash, count: int = fl.HANDLES) -> list[int]:
    """Take ``count`` handles with open FIND searches (a file must exist)."""
    if not flash.table:
        upload(flash, "seed.txt", b"s")
    handles = []
    for _ in range(count):
        status, h, _ = flash.find_first("*.*")
        assert status == fl.OK
        handles.append(h)
    return handles


def open_writes(flash: Flash, count: int) -> list[int]:
    return [flash.open_write(f"w{i}.txt", 10)[1] for i in range(count)]


# -- geometry ---------------------------------------------------------------------------

def test_user_flash_is_477_sectors_and_an_empty_one_reports_121124_bytes() -> None:
    assert layout.SECTORS == 477 and layout.SECTORS * layout.SECTOR == 122_112
    flash = Flash()
    assert flash.free_sectors == 477
    assert flash.free_user_flash == flash.free_flash_copy == 121_124


@pytest.mark.parametrize(("size", "sectors"), [
    (0, 1), (1, 1), (220, 1), (221, 2), (1000, 5), (10_000, 40), (121_124, 477)])
def test_sectors_booked_per_file(size: int, sectors: int) -> None:
    assert layout.reserved_sectors(size) == sectors
    flash = Flash()
    status, _ = flash.open_write("f.txt", size)
    assert status == fl.OK and flash.free_sectors == 477 - sectors


def test_a_file_takes_a_sector_more_than_booked_where_the_header_rounds_up() -> None:
    """473 bytes: 2 sectors booked, 3 taken (dLoaderAllocateHeader uses the rounded header);
    the free figure is one sector optimistic until the next recount (here: a DELETE)."""
    assert (layout.reserved_sectors(473), layout.header_bytes(473)) == (2, 40)
    assert layout.occupied_sectors(40, 473) == 3
    flash = Flash()
    assert upload(flash, "a.txt", bytes(473)) == fl.OK
    assert flash.free_sectors == 475 and sum(flash.used) == 3
    upload(flash, "b.txt", b"b")
    flash.delete("b.txt")
    assert flash.free_sectors == 474


@pytest.mark.parametrize(("sectors", "space"), [
    (0, 0), (1, 220), (2, 472), (111, 28_160), (112, 28_416), (113, 28_668),
    (240, 60_928), (368, 93_440), (477, 121_124)])
def test_free_flash_formula(sectors: int, space: int) -> None:
    """256·n - roundup4(36 + 2(n - 1)), with one table entry fewer at n = 112, 240, 368 (where
    the figure is 2 bytes more than a file can have); 0 when full (HEAD; 1.29 reads garbage)."""
    assert layout.free_space(sectors) == space


@pytest.mark.parametrize("sectors", [112, 240, 368])
def test_the_free_figure_is_2_bytes_too_generous_at_these_counts(sectors: int) -> None:
    largest = max(s for s in range(sectors * 256) if layout.reserved_sectors(s) <= sectors)
    assert layout.free_space(sectors) - largest == 2


def test_a_whole_flash_file_fits_exactly() -> None:
    flash = Flash()
    assert upload(flash, "big.bin", bytes(121_124)) == fl.OK
    assert flash.free_sectors == 0 and flash.free_user_flash == 0
    assert flash.open_write("more.txt", 1)[0] == fl.NO_SPACE
    assert flash.open_write("empty.txt", 0)[0] == fl.UNDEFINED  # no sector at all: 0x8A


# -- kinds of file ----------------------------------------------------------------------

@pytest.mark.parametrize(("name", "kind", "file_type"), [
    ("a.txt", "system", 0x09), ("a.txt", "linear", 0x05), ("a.txt", "data", 0x0A)])
def test_file_types(name: str, kind: str, file_type: int) -> None:
    flash = Flash()
    upload(flash, name, b"abc", kind)
    assert flash.get(name).kind == file_type


@pytest.mark.parametrize(("name", "linear"), [
    ("prog.rxe", True), ("PROG.RXE", True), ("x.sys", True), ("x.rtm", True),
    ("a.rxe.bak", True), ("x.rxee", True),  # ".RXE" anywhere, from the second character
    (".rxe", False), ("prog.ric", False), ("prog.txt", False)])
def test_open_write_makes_rxe_sys_rtm_names_linear(name: str, linear: bool) -> None:
    assert layout.is_sys_file_name(name) is linear


def test_a_linear_file_is_one_run_from_the_low_end() -> None:
    flash = Flash()
    upload(flash, "a.txt", bytes(300))  # 2 sectors: 0, 1
    upload(flash, "b.txt", b"b")  # 2
    flash.delete("a.txt")  # 0 and 1 are free again
    upload(flash, "p.rxe", bytes(1000), "linear")  # 5 sectors: the first run of 5
    assert flash.get("p.rxe").sectors == [3, 4, 5, 6, 7]
    upload(flash, "c.txt", bytes(600))  # non-linear: the first free ones
    assert flash.get("c.txt").sectors == [0, 1, 8]


# -- handles and write buffers ------------------------------------------------------------

def test_16_handles_shared_by_everything() -> None:
    flash = Flash()
    fill_handles(flash)
    assert flash.find_first("*.*")[0] == fl.NO_MORE_HANDLES
    assert flash.delete("seed.txt") == fl.NO_MORE_HANDLES  # a handle comes before the name
    assert flash.open_read("seed.txt")[0] == fl.NO_MORE_HANDLES
    assert flash.open_write("new.txt", 1)[0] == fl.NO_MORE_HANDLES
    assert flash.close(15) == (fl.OK, 15)  # none was freed by the failures
    assert flash.find_first("*.*")[:2] == (fl.OK, 15)


def test_4_write_buffers_a_5th_open_for_writing_is_8c() -> None:
    flash = Flash()
    assert [flash.open_write(f"w{i}.txt", 10)[0] for i in range(4)] == [fl.OK] * 4
    assert flash.open_write("w4.txt", 10)[0] == fl.NO_WRITE_BUFFERS
    assert flash.open_write("w5.txt", 10, "data")[0] == fl.NO_WRITE_BUFFERS
    flash.close(0)
    assert flash.open_write("w4.txt", 10)[0] == fl.OK


def test_the_128th_file_is_83_and_an_upload_in_progress_counts() -> None:
    flash = Flash()
    for i in range(126):
        assert upload(flash, f"f{i}.txt", b"x") == fl.OK
    status, h = flash.open_write("last.txt", 1)  # the 127th, in progress
    assert status == fl.OK
    assert flash.open_write("other.txt", 1)[0] == fl.NO_MORE_FILES
    assert flash.open_write("data.txt", 1, "data")[0] == fl.NO_MORE_FILES
    flash.write(h, b"x")
    flash.close(h)
    assert len(flash.table) == 127 and flash.open_write("128.txt", 1)[0] == fl.NO_MORE_FILES


# -- OPEN WRITE's checks, in order ---------------------------------------------------------

def _full_table(flash: Flash) -> None:
    """127 entries, 4 of them data files being written (so no write buffer either)."""
    for i in range(123):
        upload(flash, f"f{i}.txt", b"x")
    for i in range(4):
        assert flash.open_write(f"d{i}.txt", 1, "data")[0] == fl.OK


ORDER: list[tuple[str, Callable[[Flash], None], str, int, int]] = [
    # what is set up, the name, the size, the status: each beats the checks after it
    ("no handle, name too long", fill_handles, "x" * 20, 1, fl.NO_MORE_HANDLES),
    ("name too long, no buffers", lambda f: open_writes(f, 4), "x" * 20, 1, fl.ILLEGAL_NAME),
    ("name taken, no buffers", lambda f: (upload(f, "seed.txt", b"s"), open_writes(f, 4)),
     "SEED.TXT", 1, fl.FILE_EXISTS),
    ("being uploaded, no buffers", lambda f: open_writes(f, 4), "W0.txt", 1, fl.FILE_EXISTS),
    ("table full, no buffers", _full_table, "new.txt", 1, fl.NO_MORE_FILES),
    ("no buffers, no space", lambda f: open_writes(f, 4), "new.txt", 200_000,
     fl.NO_WRITE_BUFFERS),
    ("no space", lambda f: None, "new.txt", 121_125, fl.NO_SPACE),
]


@pytest.mark.parametrize(("setup", "name", "size", "status"), [o[1:] for o in ORDER],
                         ids=[o[0] for o in ORDER])
def test_open_write_checks_in_order(setup: Check, name: str, size: int, status: int) -> None:
    flash = Flash()
    setup(flash)
    before = (flash.files(), flash.free_sectors, sum(h.status != fl.FREE for h in flash.handles))
    assert flash.open_write(name, size)[0] == status
    after = (flash.files(), flash.free_sectors, sum(h.status != fl.FREE for h in flash.handles))
    assert after == before  # a refused OPEN WRITE leaves nothing behind, not even a handle


def test_names_differing_only_in_case_collide_and_case_is_kept() -> None:
    flash = Flash()
    upload(flash, "Prog.RXE", b"x")
    assert flash.open_write("prog.rxe", 1)[0] == fl.FILE_EXISTS
    assert names(flash) == ["Prog.RXE"] and flash.get("PROG.rxe").name == "Prog.RXE"


def test_nothing_is_ever_overwritten() -> None:
    flash = Flash()
    upload(flash, "a.txt", b"old")
    assert flash.open_write("a.txt", 3)[0] == fl.FILE_EXISTS
    assert flash.get("a.txt").content == b"old"


def test_a_linear_file_needs_a_free_run_even_with_space_to_spare() -> None:
    """Fragmentation: 89 with plenty of free flash (research §7 pitfall 7)."""
    flash = Flash()
    for i in range(60):  # 1 sector, then 6, sixty times
        upload(flash, f"s{i}.txt", b"")
        upload(flash, f"big{i}.txt", bytes(1400))
    upload(flash, "rest.txt", bytes(flash.free_user_flash))
    for i in range(60):
        flash.delete(f"s{i}.txt")  # 60 free sectors, no two adjacent
    assert flash.free_sectors == 60 and flash.free_user_flash > 15_000
    assert flash.open_write("p.rxe", 300, "linear")[0] == fl.NO_LINEAR_SPACE
    assert flash.open_write("p.txt", 300)[0] == fl.OK  # non-linear: fine


# -- finishing a file -----------------------------------------------------------------

@pytest.mark.parametrize(("written", "status"), [
    (b"12345", fl.OK),  # exactly the size: kept
    (b"123", fl.OK),  # short: CLOSE says 0x00 and drops it
    (b"123456", fl.EOF_EXPECTED),  # overlong: only what fits, 0x84 sticks
])
def test_a_system_file_appears_only_at_close_with_exactly_its_size(
        written: bytes, status: int) -> None:
    flash = Flash()
    _, h = flash.open_write("f.txt", 5)
    assert flash.find_first("f.txt")[0] == fl.FILE_NOT_FOUND  # not in the table yet
    assert flash.write(h, written)[0] == status
    if len(written) > 5:
        assert flash.write(h, b"7") == (fl.EOF_EXPECTED, 0)
    assert flash.close(h) == (fl.OK, h)
    kept = len(written) == 5
    assert names(flash) == (["f.txt"] if kept else [])
    assert flash.free_sectors == 477 - kept  # a dropped file's sector is free again


def test_write_past_the_size_writes_only_what_fits() -> None:
    flash = Flash()
    _, h = flash.open_write("f.txt", 5)
    assert flash.write(h, b"123") == (fl.OK, 3)
    assert flash.write(h, b"4567") == (fl.EOF_EXPECTED, 2)


def test_a_data_file_is_listed_from_open_with_its_reserved_size() -> None:
    flash = Flash()
    status, h = flash.open_write("log.rdt", 1000, "data")
    assert status == fl.OK and flash.files() == [("log.rdt", 1000)]
    flash.write(h, b"hello")
    assert flash.get("log.rdt").data_size == 0  # DataSize is written at CLOSE
    flash.close(h)
    assert flash.get("log.rdt").content == b"hello"
    status, h, available = flash.open_append("LOG.RDT")
    assert (status, available) == (fl.OK, 995)
    flash.write(h, b" world")
    flash.close(h)
    assert flash.get("log.rdt").content == b"hello world"


def test_crop_trims_the_reserved_size_and_frees_the_spare_sectors() -> None:
    flash = Flash()
    _, h = flash.open_write("log.rdt", 10_000, "data")
    flash.write(h, bytes(100))
    assert flash.free_sectors == 437
    assert flash.crop(h) == (fl.OK, h)
    assert flash.files() == [("log.rdt", 100)] and flash.free_sectors == 476
    assert flash.free_flash_copy == layout.free_space(476)  # CROP refreshes the copy


@pytest.mark.parametrize(("setup", "status"), [
    (lambda f: upload(f, "log.rdt", b"x", "system"), fl.APPEND_NOT_POSSIBLE),
    (lambda f: upload(f, "log.rdt", b"xyz", "data"), fl.FILE_FULL),
    (lambda f: f.open_write("log.rdt", 10, "data"), fl.FILE_BUSY),  # being written
    (lambda f: None, fl.FILE_NOT_FOUND),
    (lambda f: (f.open_write("log.rdt", 10, "data"), f.close(0), open_writes(f, 4)),
     fl.NO_WRITE_BUFFERS),
], ids=["system file", "full", "being written", "missing", "no buffer"])
def test_open_append_data_errors(setup: Check, status: int) -> None:
    flash = Flash()
    setup(flash)
    before = sum(h.status != fl.FREE for h in flash.handles)
    assert flash.open_append("log.rdt")[0] == status
    assert sum(h.status != fl.FREE for h in flash.handles) == before


# -- reading --------------------------------------------------------------------------

@pytest.mark.parametrize(("asks", "statuses", "got"), [
    ([10], [fl.OK], b"0123456789"),  # ends exactly at the end: 0x00
    ([10, 1], [fl.OK, fl.END_OF_FILE], b"0123456789"),  # starts at the end: 0x85
    ([4, 4, 2], [fl.OK, fl.OK, fl.OK], b"0123456789"),
    # Asks past the end: dLoaderRead stops there with 0x85 and what there was (the
    # research note says 0x85 comes only at the end; the code gives it here too).
    ([8, 5], [fl.OK, fl.END_OF_FILE], b"0123456789"),
    ([0], [fl.OK], b""),
])
def test_read(asks: list[int], statuses: list[int], got: bytes) -> None:
    flash = Flash()
    upload(flash, "f.txt", b"0123456789")
    status, h, size = flash.open_read("f.txt")
    assert (status, size) == (fl.OK, 10)
    results = [flash.read(h, n) for n in asks]
    assert [s for s, _ in results] == statuses
    assert b"".join(d for _, d in results) == got


def test_read_of_a_handle_not_open_for_reading_is_93() -> None:
    flash = Flash()
    upload(flash, "f.txt", b"x")
    _, h = flash.open_write("g.txt", 5)
    assert flash.read(h, 1) == (fl.ILLEGAL_HANDLE, b"")
    assert flash.read(15, 1) == (fl.ILLEGAL_HANDLE, b"")
    assert flash.read(200, 1) == (fl.ILLEGAL_HANDLE, b"")


def test_open_read_of_a_0_byte_file_leaks_a_handle_and_closes_handle_0() -> None:
    """Research §7 pitfall 3: 87, the lookup's handle stays taken, handle 0 is closed."""
    flash = Flash()
    upload(flash, "empty.txt", b"")
    upload(flash, "f.txt", b"data")
    assert flash.open_read("f.txt")[:2] == (fl.OK, 0)  # someone's handle 0
    assert flash.open_read("empty.txt") == (fl.FILE_NOT_FOUND, 0, 0)
    assert flash.handles[0].status == fl.FREE  # closed under its owner's feet
    assert flash.handles[1].status == fl.BUSY  # leaked
    assert flash.read(0, 1)[0] == fl.ILLEGAL_HANDLE


# -- FIND -----------------------------------------------------------------------------

def test_find_lists_newest_first_and_the_handle_stays_open_at_the_end() -> None:
    flash = Flash()
    for name in ("a.txt", "b.txt", "c.txt"):
        upload(flash, name, name.encode())
    status, h, f = flash.find_first("*.*")
    listed = [f.name]
    while True:
        status, h2, f = flash.find_next(h)
        assert h2 == h
        if status != fl.OK:
            break
        listed.append(f.name)
    assert status == fl.FILE_NOT_FOUND and listed == ["c.txt", "b.txt", "a.txt"]
    assert flash.close(h) == (fl.OK, h)  # still open after the 87: nxt-python closes it


def test_find_first_that_finds_nothing_frees_its_handle() -> None:
    flash = Flash()
    assert flash.find_first("*.*")[0] == fl.FILE_NOT_FOUND
    assert all(h.status == fl.FREE for h in flash.handles)


FILES = ["Prog.rxe", "Song.rso", "prog.txt", "data.log", "a.rxe.bak"]


@pytest.mark.parametrize(("pattern", "found"), [
    ("*.*", FILES), ("x*.*y", FILES),  # "*.*" anywhere: everything
    ("prog.*", ["Prog.rxe", "prog.txt"]),  # the prefix "PROG."
    ("PROG.*", ["Prog.rxe", "prog.txt"]),
    ("*.rxe", ["Prog.rxe", "a.rxe.bak"]),  # ".RXE" anywhere in the name
    ("*.rx", ["Prog.rxe", "a.rxe.bak"]),
    ("*.r", ["Prog.rxe", "Song.rso", "a.rxe.bak"]),  # both .rso and .rxe
    ("a*.rxe", []),  # the 4 characters after the first: "*.RX"
    ("prog.rxe", ["Prog.rxe"]), ("PROG.RXE", ["Prog.rxe"]),  # exact, ignoring case
    ("*", []), ("prog", []), ("", []),
])
def test_find_patterns(pattern: str, found: list[str]) -> None:
    flash = Flash()
    for name in reversed(FILES):  # listed newest first: FILES' order
        upload(flash, name, b"x")
    assert [name for name in FILES if layout.matches(name, layout.search_key(pattern))] == found
    status, h, f = flash.find_first(pattern)
    listed = []
    while status == fl.OK:
        listed.append(f.name)
        status, _, f = flash.find_next(h)
    assert listed == found


def test_a_pattern_longer_than_19_characters_is_92() -> None:
    assert Flash().find_first("*" * 20)[0] == fl.ILLEGAL_NAME


# -- DELETE ---------------------------------------------------------------------------

def _reading(flash: Flash) -> int:
    upload(flash, "f.rxe", b"MindstormsNXT\0")
    return flash.open_read("f.rxe")[1]


def _writing(flash: Flash) -> int:
    return flash.open_write("f.rxe", 10, "linear")[1]  # not listed yet: DELETE finds nothing


def _writing_data(flash: Flash) -> int:
    return flash.open_write("f.rdt", 10, "data")[1]


def _appending(flash: Flash) -> int:
    h = flash.open_write("f2.rdt", 10, "data")[1]
    flash.write(h, b"x")
    flash.close(h)
    return flash.open_append("f2.rdt")[1]


def _running(flash: Flash) -> int:  # c_cmd.c keeps a running program's file open
    upload(flash, "f.rxe", b"MindstormsNXT\0", "linear")
    status, h, content = flash.open_read_linear("f.rxe")
    assert (status, content) == (fl.OK, b"MindstormsNXT\0")
    return h


@pytest.mark.parametrize(("holder", "name", "status"), [
    (_reading, "f.rxe", fl.FILE_BUSY), (_writing_data, "f.rdt", fl.FILE_BUSY),
    (_appending, "f2.rdt", fl.FILE_BUSY), (_running, "f.rxe", fl.FILE_BUSY),
    (_writing, "f.rxe", fl.FILE_NOT_FOUND)])
def test_delete_is_8b_while_another_handle_reads_or_writes_it(
        holder: Callable[[Flash], int], name: str, status: int) -> None:
    flash = Flash()
    h = holder(flash)
    before = names(flash)
    assert flash.delete(name) == status
    assert flash.handles[h].status != fl.FREE  # DELETE never closes another handle
    assert names(flash) == before
    flash.close(h)
    assert flash.delete(name) == fl.OK or status == fl.FILE_NOT_FOUND
    assert name not in names(flash)


def test_a_find_handle_does_not_block_delete_but_the_next_find_next_skips_one() -> None:
    """Collecting names first matters: a find, delete, next loop deletes every other file."""
    flash = Flash()
    for i in range(6):
        upload(flash, f"f{i}.txt", b"x")
    status, h, f = flash.find_first("*.*")
    while status == fl.OK:
        assert flash.delete(f.name) == fl.OK
        status, _, f = flash.find_next(h)
    assert names(flash) == ["f4.txt", "f2.txt", "f0.txt"]


def test_handles_follow_their_files_when_the_table_shifts() -> None:
    """Handles hold table positions (FileIndex): inserts and deletes move them along."""
    flash = Flash()
    upload(flash, "old.txt", b"o")
    h = flash.open_read("old.txt")[1]  # index 0
    upload(flash, "mid.txt", b"m")  # old.txt is index 1 now
    upload(flash, "new.txt", b"n")  # 2
    assert flash.delete("new.txt") == fl.OK  # old.txt back to 1
    assert flash.delete("old.txt") == fl.FILE_BUSY  # still seen as open
    assert flash.delete("mid.txt") == fl.OK
    assert flash.read(h, 1) == (fl.OK, b"o")


def test_delete_refreshes_the_free_flash_copy_and_close_does_not() -> None:
    """GET DEVICE INFO's figure reads low after an aborted upload until a DELETE."""
    flash = Flash()
    upload(flash, "keep.txt", b"k")
    copy = flash.free_flash_copy
    _, h = flash.open_write("big.txt", 10_000)
    assert flash.free_flash_copy == flash.free_user_flash < copy  # refreshed at OPEN WRITE
    flash.write(h, b"only a part")
    flash.close(h)  # dropped: short
    assert names(flash) == ["keep.txt"] and flash.free_user_flash == copy
    assert flash.free_flash_copy < copy  # not refreshed at CLOSE
    assert flash.delete("nothing.txt") == fl.FILE_NOT_FOUND
    assert flash.free_flash_copy == copy  # any DELETE refreshes it


def test_a_refused_open_write_does_not_refresh_the_copy() -> None:
    flash = Flash()
    _, h = flash.open_write("big.txt", 10_000)
    flash.close(h)
    low = flash.free_flash_copy
    assert flash.open_write("huge.txt", 200_000)[0] == fl.NO_SPACE
    assert flash.free_flash_copy == low


def test_an_aborted_bluetooth_upload_keeps_its_name_until_its_handle_closes() -> None:
    """Research §7 pitfall 1: the retry gives 8F although FIND shows nothing."""
    flash = Flash()
    _, h = flash.open_write("prog.rxe", 500, "linear")
    flash.write(h, bytes(100))  # ... and the link went
    assert flash.find_first("prog.rxe")[0] == fl.FILE_NOT_FOUND
    assert flash.open_write("prog.rxe", 500, "linear")[0] == fl.FILE_EXISTS
    flash.close(h)
    assert flash.open_write("prog.rxe", 500, "linear")[0] == fl.OK


# -- close, handles out of range ---------------------------------------------------------

@pytest.mark.parametrize(("handle", "status"), [(16, fl.OK), (255, fl.OK), (3, fl.HANDLE_CLOSED)])
def test_close_of_a_free_or_out_of_range_handle(handle: int, status: int) -> None:
    assert Flash().close(handle) == (status, handle)


def test_find_next_does_not_check_its_handle() -> None:
    flash = Flash()
    assert flash.find_next(16) == (fl.FILE_NOT_FOUND, 16, None)
    upload(flash, "a.txt", b"a")
    upload(flash, "b.txt", b"b")
    h = flash.find_first("*.*")[1]
    flash.close(h)
    assert flash.find_next(h)[2].name == "a.txt"  # a closed handle searches on


# -- DELETE USER FLASH -------------------------------------------------------------------

def test_delete_user_flash_closes_every_handle_and_erases_every_file() -> None:
    flash = Flash({"echo.rxe": b"MindstormsNXT\0", "idle.rxe": b"MindstormsNXT\0"})
    flash.open_read("echo.rxe")
    flash.open_write("up.txt", 50)
    flash.find_first("*.*")
    flash.delete_all()
    assert flash.files() == [] and all(h.status == fl.FREE for h in flash.handles)
    assert not any(flash.buffers)
    assert flash.free_user_flash == flash.free_flash_copy == 121_124


# -- persistence ----------------------------------------------------------------------

def test_snapshot_and_restore_keep_what_survives_a_power_cycle() -> None:
    flash = Flash()
    upload(flash, "p.rxe", b"MindstormsNXT\0rest", "linear")
    _, h = flash.open_write("log.rdt", 500, "data")
    flash.write(h, b"kept")
    flash.close(h)
    _, h = flash.open_write("lost.txt", 10)  # in progress: not in the table
    back = restore(snapshot(flash))
    assert back.files() == [("log.rdt", 500), ("p.rxe", 18)]
    assert back.get("log.rdt").content == b"kept" and back.get("p.rxe").is_linear
    assert back.free_sectors == 477 - 1 - 3  # the upload in progress is gone after a boot
    assert back.free_flash_copy == back.free_user_flash
    assert all(h.status == fl.FREE for h in back.handles)


@pytest.mark.parametrize("image", [
    None, [{}], [{"name": "a", "kind": 9, "file_size": 1, "data_size": 2, "header": 36,
                 "sectors": [0], "data": "00"}],
    [{"name": "a", "kind": 3, "file_size": 1, "data_size": 1, "header": 36, "sectors": [0],
      "data": "00"}],
    [{"name": "a", "kind": 9, "file_size": 1, "data_size": 1, "header": 36, "sectors": [477],
      "data": "00"}],
    [{"name": n, "kind": 9, "file_size": 1, "data_size": 1, "header": 36, "sectors": [0],
      "data": "00"} for n in ("a", "b")],  # the same sector twice
    [{"name": "x" * 20, "kind": 9, "file_size": 1, "data_size": 1, "header": 36,
      "sectors": [0], "data": "00"}],
    [{"name": "a", "kind": 9, "file_size": 1, "data_size": 1, "header": 36, "sectors": [0],
      "data": "zz"}],
])
def test_restore_refuses_an_inconsistent_image(image: object) -> None:
    with pytest.raises(ValueError, match="not a flash image"):
        restore(image)  # type: ignore[arg-type]


# -- any sequence of requests ---------------------------------------------------------------

OPS = st.one_of(
    st.tuples(st.just("open_write"), st.sampled_from(["a.txt", "B.TXT", "p.rxe", "*.*", "c"]),
              st.integers(0, 130_000), st.sampled_from(["system", "linear", "data"])),
    st.tuples(st.just("write"), st.integers(0, 17), st.binary(max_size=300)),
    st.tuples(st.just("close"), st.integers(0, 17)),
    st.tuples(st.just("crop"), st.integers(0, 17)),
    st.tuples(st.just("read"), st.integers(0, 17), st.integers(0, 300)),
    st.tuples(st.just("open_read"), st.sampled_from(["a.txt", "p.rxe", "*.*"])),
    st.tuples(st.just("open_append"), st.sampled_from(["a.txt", "b.txt"])),
    st.tuples(st.just("delete"), st.sampled_from(["a.txt", "b.txt", "p.rxe", "*.*"])),
    st.tuples(st.just("find_first"), st.sampled_from(["*.*", "*.txt", "a.*"])),
    st.tuples(st.just("find_next"), st.integers(0, 17)),
    st.tuples(st.just("delete_all")),
)


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(st.lists(OPS, max_size=40))
def test_any_sequence_keeps_the_flash_consistent(ops: list[tuple]) -> None:
    flash = Flash()
    for op, *args in ops:
        result = getattr(flash, "delete_all" if op == "delete_all" else op)(*args)
        status = result if isinstance(result, int) else (result or (0,))[0]
        assert status in STATUS  # a status the loader has
        assert len(flash.table) <= layout.MAX_FILES and sum(flash.buffers) <= fl.WRITE_BUFFERS
        busy = [h for h in flash.handles if h.buffer is not None]
        assert sorted(h.buffer for h in busy) == [b for b, on in enumerate(flash.buffers) if on]
        for f in flash.table:  # (an upload's sectors may be freed by a recount: not these)
            assert len(f.content) == f.data_size <= f.file_size
            assert f.sectors and all(flash.used[s] for s in f.sectors)
    back = restore(snapshot(flash))
    assert back.files() == flash.files()
    assert [f.content for f in back.table] == [f.content for f in flash.table]
