"""The loader's flash file system, as LEGO firmware 1.29 keeps it.

A model of ``d_loader.c`` (sectors, the file table, handles, write buffers) and
of the requests ``c_loader.c`` ``cLoaderFileRq`` makes of it (which failures
close the handle; when the Loader IOMap's free-flash copy is refreshed). Facts
and their verification: research/system-commands.md §3. Pure Python, no I/O:
bytes live in ``File.data``, sectors in a bitmap (flashstore.py keeps it on disk).

Each request answers as the loader does: a status byte (protocol/status.py
names; 0 = success), the handle the reply carries, and what it returns. Where
the firmware reads outside its tables (handles >= 16 in WRITE, FIND NEXT,
CROP), the model answers as the method says, without the garbage.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from ..protocol.status import NAMES, describe
from .flashlayout import (
    DATA_FILE,
    EXACT,
    KINDS,
    LINEAR,
    MAX_FILES,
    NAME_MAX,
    SECTORS,
    File,
    free_space,
    header_bytes,
    is_sys_file_name,
    matches,
    occupied_sectors,
    reserved_sectors,
    search_key,
    upper,
)

HANDLES = 16  # MAX_HANDLES (modules.h), shared by USB, Bluetooth and the VM
WRITE_BUFFERS = 4  # MAX_WRITE_BUFFERS (d_loader.c)

# Handle states (d_loader.h enum): BUSY is open for reading (or a lookup in progress)
FREE, BUSY, DOWNLOADING, SEARCHING = range(4)
NOT_FOUND_INDEX = 0xFFFF  # FileIndex of a handle whose lookup found nothing (UWORD)

(OK, NO_MORE_HANDLES, NO_SPACE, NO_MORE_FILES, EOF_EXPECTED, END_OF_FILE, NOT_LINEAR,
 FILE_NOT_FOUND, HANDLE_CLOSED, NO_LINEAR_SPACE, UNDEFINED, FILE_BUSY, NO_WRITE_BUFFERS,
 APPEND_NOT_POSSIBLE, FILE_FULL, FILE_EXISTS, ILLEGAL_NAME, ILLEGAL_HANDLE) = (NAMES[n] for n in (
    "success", "no_more_handles", "no_space", "no_more_files", "end_of_file_expected",
    "end_of_file", "not_a_linear_file", "file_not_found", "handle_already_closed",
    "no_linear_space", "undefined_error", "file_is_busy", "no_write_buffers",
    "append_not_possible", "file_is_full", "file_exists", "illegal_file_name",
    "illegal_handle"))

# -- handles -------------------------------------------------------------------------

@dataclass
class Handle:
    status: int = FREE
    index: int = NOT_FOUND_INDEX  # FileIndex: a position in the file table
    search: tuple[bytes, int] = (b"", EXACT)  # SearchStr, SearchType: kept when freed
    file: File | None = None  # what it reads or writes
    remaining: int = 0  # DataLength: bytes left to write, or the size being read
    position: int = 0  # ReadLength
    buffer: int | None = None  # WriteBufNo


class Flash:
    """The user flash, its file table (newest first) and the loader's 16 handles."""

    def __init__(self, files: Mapping[str, bytes] | Iterable[tuple[str, bytes]] = ()) -> None:
        self.table: list[File] = []
        self.handles = [Handle() for _ in range(HANDLES)]
        self.buffers = [False] * WRITE_BUFFERS  # busy
        self.buffer_error = [False] * WRITE_BUFFERS  # DLERROR: wrote past the size
        self.used = bytearray(SECTORS)  # SectorTable over the user flash
        self.free_sectors = 0  # FreeSectors: booked down at OPEN WRITE, recounted at times
        self.free_user_flash = 0  # d_loader's FreeUserFlash, the figure OPEN WRITE checks
        # The Loader module's IOMap (c_loader.iom IOMAPLOADER): pFunc, then the copy of
        # FreeUserFlash that GET DEVICE INFO reports. Reading or writing it is IOMAP's.
        self.iomap = bytearray(8)
        self.generation = 0  # bumped whenever what survives a reboot changes
        self.boot()
        for name, data in files.items() if isinstance(files, Mapping) else files:
            self.store(name, data)
        self._publish()

    def boot(self) -> None:
        """Power on (``dLoaderInit``, ``cLoaderInit``): count the free sectors from the file
        table, refresh the IOMap copy. Handles and write buffers start free."""
        self._recount()
        self._publish()

    # -- what a user sees ------------------------------------------------------------

    @property
    def free_flash_copy(self) -> int:
        """Loader IOMap FreeUserFlash: refreshed at boot and after OPEN WRITE*, DELETE,
        DELETE USER FLASH and CROP (c_loader.c ``cLoaderFileRq``), not after CLOSE."""
        return int.from_bytes(self.iomap[4:8], "little")

    def files(self) -> list[tuple[str, int]]:
        """(name, FileSize) of every file, newest first: what FIND lists."""
        return [(f.name, f.file_size) for f in self.table]

    def get(self, name: str) -> File | None:
        """The file of that name, ignoring case (no handle taken)."""
        key = (upper(name), EXACT)
        return next((f for f in self.table if matches(f.name, key)), None)

    def store(self, name: str, data: bytes) -> None:
        """Write a whole file the way a client does (OPEN WRITE, WRITE, CLOSE); ValueError
        with the loader's reason if it cannot."""
        status, h = self.open_write(name, len(data),
                                    "linear" if is_sys_file_name(name) else "system")
        if status == OK:
            status, _ = self.write(h, data)
            self.close(h)
        if status != OK or self.get(name) is None:
            free = f", {self.free_user_flash} bytes free" if status == NO_SPACE else ""
            raise ValueError(f"cannot store {name!r} ({len(data)} bytes): "
                             f"{describe(status)[1].lower()} (0x{status:02X}{free})")

    # -- handles and lookups (dLoaderGetFreeHandle, dLoaderFind, dLoaderFindNext) ---------

    def _take_handle(self) -> int | None:
        for h, handle in enumerate(self.handles):
            if handle.status == FREE:
                handle.status = BUSY
                return h
        return None

    def _find(self, pattern: str, session: int) -> tuple[int, int]:
        """A new handle searching for ``pattern``: (status, handle)."""
        h = self._take_handle()
        if h is None:
            return NO_MORE_HANDLES, 0
        if len(pattern.encode("latin-1")) > NAME_MAX:
            return ILLEGAL_NAME, h
        handle = self.handles[h]
        handle.index, handle.status, handle.search = NOT_FOUND_INDEX, session, search_key(pattern)
        return self._find_next(h), h

    def _find_next(self, h: int) -> int:
        handle = self.handles[h]
        start = (handle.index + 1) & 0xFF  # a UBYTE loop counter: 0xFFFF + 1 starts at 0
        for i in range(start, min(len(self.table), MAX_FILES)):
            if matches(self.table[i].name, handle.search):
                handle.index = i
                return OK
        return FILE_NOT_FOUND

    def _take_buffer(self, h: int) -> bool:
        """dLoaderAllocateWriteBuffer: one of the 4 for handle h, its error flag cleared."""
        for b, busy in enumerate(self.buffers):
            if not busy:
                self.buffers[b], self.buffer_error[b], self.handles[h].buffer = True, False, b
                return True
        return False

    def _found(self, h: int) -> File:
        return self.table[self.handles[h].index]

    def _busy_elsewhere(self, h: int) -> bool:
        """dLoaderCheckFiles: another handle reads or writes the file at h's index."""
        index = self.handles[h].index
        return any(o.status in (BUSY, DOWNLOADING) and o.index == index
                   for i, o in enumerate(self.handles) if i != h)

    def _uploading(self, name: str) -> bool:
        """dLoaderCheckDownload: a handle is writing a file of this name (its search key)."""
        key = upper(name)
        return any(o.status == DOWNLOADING and o.search[0] == key for o in self.handles)

    # -- the file table (dLoaderInsertPtrTable, dLoaderDeleteFilePtr) ---------------------

    def _insert(self, file: File, h: int) -> None:
        self.table.insert(0, file)
        for handle in self.handles:
            if handle.status != FREE:
                handle.index = (handle.index + 1) & 0xFFFF  # UWORD: a lookup's 0xFFFF wraps to 0
        self.handles[h].index = 0
        self.generation += 1

    def _remove(self, index: int) -> None:
        del self.table[index]
        self._recount()
        for handle in self.handles:
            if handle.status != FREE and handle.index > index:
                handle.index -= 1  # a FIND handle on the deleted file now skips one
        self.generation += 1

    # -- sectors (dLoaderUpdateSectorTable, dLoaderFindFirstSector, ...) ----------------

    def _recount(self) -> None:
        """Rebuild the sector bitmap from the file table alone: the sectors of an upload in
        progress (not yet in the table) count as free again, as on the brick."""
        self.used = bytearray(SECTORS)
        for f in self.table:
            for s in f.sectors:
                self.used[s] = 1
        self.free_sectors = SECTORS - sum(self.used)
        self.free_user_flash = free_space(self.free_sectors)

    def _allocate(self, count: int, booked: int, linear: bool) -> list[int] | int:
        """``count`` sectors from the first free one, or for a linear file from the first
        run of ``booked`` free sectors; a status byte when there is no such place."""
        if linear:
            run = 0
            for start in range(SECTORS):
                run = run + 1 if not self.used[start] else 0
                if run == booked:
                    first = start - booked + 1
                    break
            else:
                return NO_LINEAR_SPACE
        else:
            first = next((s for s in range(SECTORS) if not self.used[s]), None)
            if first is None:
                return UNDEFINED
        taken = [s for s in range(first, SECTORS) if not self.used[s]][:count]
        if len(taken) < count:
            # The firmware allocates short here and books FreeSectors below 0 (2 bytes of
            # free-flash optimism at 112, 240 and 368 free sectors); the model refuses.
            return NO_SPACE
        for s in taken:
            self.used[s] = 1
        return taken

    def _publish(self) -> None:
        self.iomap[4:8] = self.free_user_flash.to_bytes(4, "little")

    # -- loader requests ----------------------------------------------------------------

    def open_write(self, name: str, size: int, kind: str = "system") -> tuple[int, int]:
        """OPEN WRITE (kind "system"), OPEN WRITE LINEAR ("linear"), OPEN WRITE DATA ("data"):
        (status, handle). The checks, in ``dLoaderCreateFileHeader``'s order: a handle, the
        name's length, the name taken (ignoring case, as a pattern) or being uploaded, the
        file count, a write buffer, then space: only here, never again at WRITE."""
        status, h = self._find(name, BUSY)
        if status == OK:
            status = FILE_EXISTS
        elif status == FILE_NOT_FOUND:
            status = self._create(h, name, size, KINDS[kind])
        if status != OK:
            self.close(h, failed=status)
            return status, h
        self._publish()  # c_loader.c: refreshed after a successful OPEN WRITE*
        return OK, h

    def _create(self, h: int, name: str, size: int, kind: int) -> int:
        if self._uploading(name):
            return FILE_EXISTS
        uploads = sum(o.status == DOWNLOADING and not o.file.is_data for o in self.handles
                      if o.file is not None)
        if len(self.table) + uploads >= MAX_FILES:  # dLoaderAvailFileNo
            return NO_MORE_FILES
        if not self._take_buffer(h):
            return NO_WRITE_BUFFERS
        handle = self.handles[h]
        if size > self.free_user_flash:
            return NO_SPACE
        header, booked = header_bytes(size), reserved_sectors(size)
        sectors = self._allocate(occupied_sectors(header, size), booked, bool(kind & LINEAR))
        if isinstance(sectors, int):
            return sectors
        file = File(name, kind, size, 0 if kind & DATA_FILE else size, header, sectors)
        handle.status, handle.file, handle.remaining = DOWNLOADING, file, size
        if file.is_data:
            self._insert(file, h)  # a data file is in the table from the start
        self.free_sectors -= booked
        self.free_user_flash = free_space(self.free_sectors)
        return OK

    def write(self, h: int, data: bytes) -> tuple[int, int]:
        """WRITE: (status, bytes written). Past the declared size only what fits is
        written and 0x84 sticks to the handle (``dLoaderWriteData``); the file is then
        dropped at CLOSE. A handle not open for writing: 0x93 (the firmware then reads
        its table out of bounds)."""
        if h >= HANDLES or self.handles[h].status != DOWNLOADING:
            return ILLEGAL_HANDLE, 0
        handle = self.handles[h]
        assert handle.file is not None and handle.buffer is not None
        count = len(data)
        if count > handle.remaining:
            count, self.buffer_error[handle.buffer] = handle.remaining, True
        handle.file.data += data[:count]
        handle.remaining -= count
        return (EOF_EXPECTED if self.buffer_error[handle.buffer] else OK), count

    def close(self, h: int, failed: int = OK) -> tuple[int, int]:
        """CLOSE any kind of handle (``dLoaderCloseHandle``): (status, handle). A system
        file enters the table only now, and only with exactly its size written (else it
        is dropped, still with 0x00); a data file keeps what was written. A handle >= 16
        answers 0x00; a free one 0x88. ``failed``: c_loader closing after a failed
        request, which never frees a handle when the failure was "no more handles"."""
        if h >= HANDLES or failed == NO_MORE_HANDLES:
            return OK, h
        handle = self.handles[h]
        if handle.status == FREE:
            return HANDLE_CLOSED, h
        if handle.status == DOWNLOADING and handle.file is not None:
            file = handle.file
            if file.is_data:
                file.data_size = file.file_size - handle.remaining
                self.generation += 1
            elif not self.buffer_error[handle.buffer] and handle.remaining == 0:
                self._insert(file, h)
            else:
                self._recount()  # "clean up the mess": its sectors are free again
        if handle.buffer is not None:
            self.buffers[handle.buffer], handle.buffer = False, None
        handle.status, handle.file = FREE, None
        return OK, h

    def open_read(self, name: str) -> tuple[int, int, int]:
        """OPEN READ: (status, handle, DataSize). A file whose FileSize is 0 answers 0x87
        with handle 0: c_loader then closes handle 0, whoever holds it, and the handle the
        lookup took stays taken (``dLoaderOpenRead``; research §7 pitfall 3)."""
        status, h = self._find(name, BUSY)
        if status != OK:
            self.close(h, failed=status)
            return status, h, 0
        file = self._found(h)
        if not file.file_size:
            self.close(0)
            return FILE_NOT_FOUND, 0, 0
        handle = self.handles[h]
        handle.file, handle.remaining, handle.position = file, file.data_size, 0
        return OK, h, file.data_size

    def open_read_linear(self, name: str) -> tuple[int, int, bytes]:
        """The VM's OPENREADLINEAR (c_loader.c, ``dLoaderGetFilePtr``; c_cmd.c starts programs
        so): (status, handle, content). The handle stays open while the program runs, so
        DELETE of a running program answers 0x8B. 0x86 if the file is not linear."""
        status, h = self._find(name, BUSY)
        if status == OK and not self._found(h).is_linear:
            status = NOT_LINEAR
        if status != OK:
            self.close(h, failed=status)
            return status, h, b""
        return OK, h, self._found(h).content

    def read(self, h: int, count: int) -> tuple[int, bytes]:
        """READ: (status, bytes read). 0x85 when the request asks for more than is left,
        with what there was; a READ ending exactly at the end is 0x00 (``dLoaderRead``)."""
        if h >= HANDLES or self.handles[h].status != BUSY:
            return ILLEGAL_HANDLE, b""
        handle = self.handles[h]
        content = handle.file.content if handle.file is not None else b""  # a lookup's handle
        data = content[handle.position : handle.position + max(0, min(
            count, handle.remaining - handle.position))]
        handle.position += len(data)
        return (END_OF_FILE if len(data) < count else OK), data

    def delete(self, name: str) -> int:
        """DELETE (``dLoaderDelete``): 0x8B while another handle reads or writes it; other
        handles stay open. The IOMap copy is refreshed whatever the outcome."""
        status, h = self._find(name, BUSY)
        if status == OK:
            if self._busy_elsewhere(h):
                status = FILE_BUSY
            else:
                self._remove(self.handles[h].index)
        self.close(h, failed=status)
        self._publish()
        return status

    def rename(self, old: str, new: str) -> int:
        """RENAMEFILE, a program's request (c_loader.c ``cLoaderFileRq``, d_loader.c
        ``dLoaderRenameFile``): 0x8F if ``new`` is found, else ``old`` must be found and not
        busy (0x8B). The file keeps its place in the table; no IOMap refresh."""
        status, h = self._find(new, SEARCHING)
        self.close(h, failed=status)
        if status != FILE_NOT_FOUND:
            return FILE_EXISTS if status == OK else status
        status, h = self._find(old, SEARCHING)
        if status == OK:
            if self._busy_elsewhere(h):
                status = FILE_BUSY
            else:
                self._found(h).name = new
                self.generation += 1
        self.close(h, failed=status)
        return status

    def find_first(self, pattern: str) -> tuple[int, int, File | None]:
        """FIND FIRST: (status, handle, file); the handle stays open on success."""
        status, h = self._find(pattern, SEARCHING)
        if status != OK:
            self.close(h, failed=status)
            return status, h, None
        return OK, h, self._found(h)

    def find_next(self, h: int) -> tuple[int, int, File | None]:
        """FIND NEXT: the handle is not checked (any state, even free, searches on with
        what it holds) and stays open at the end (0x87). A handle >= 16: 0x87."""
        if h >= HANDLES:
            return FILE_NOT_FOUND, h, None
        status = self._find_next(h)
        return status, h, self._found(h) if status == OK else None

    def open_append(self, name: str) -> tuple[int, int, int]:
        """OPEN APPEND DATA (``dLoaderOpenAppend``): (status, handle, bytes still free)."""
        status, h = self._find(name, BUSY)
        if status == OK:
            file = self._found(h)
            if self._uploading(name):
                status = FILE_BUSY
            elif not file.is_data:
                status = APPEND_NOT_POSSIBLE
            elif file.file_size <= file.data_size:
                status = FILE_FULL
            elif not self._take_buffer(h):
                status = NO_WRITE_BUFFERS
            else:
                handle = self.handles[h]
                del file.data[file.data_size:]  # carry on from DataSize
                handle.status, handle.file = DOWNLOADING, file
                handle.remaining = file.file_size - file.data_size
                return OK, h, handle.remaining
        self.close(h, failed=status)
        return status, h, 0

    def crop(self, h: int) -> tuple[int, int]:
        """CROP DATA FILE (``dLoaderCropDatafile``): CLOSE, then FileSize := DataSize for the
        file at the handle's index, whatever its type, freeing the spare sectors."""
        index = self.handles[h].index if h < HANDLES else NOT_FOUND_INDEX
        status, h = self.close(h)
        if status == OK and index < len(self.table):
            file = self.table[index]
            if file.file_size != file.data_size:
                file.file_size = file.data_size
                del file.sectors[occupied_sectors(file.header, file.file_size):]
                self._recount()
                self.generation += 1
        self._publish()
        return status, h

    def delete_all(self) -> None:
        """DELETE USER FLASH (``dLoaderDeleteAllFiles``): close all 16 handles, erase the
        user flash and the table. A running program is not stopped."""
        for h in range(HANDLES):
            self.close(h)
        self.table.clear()
        self._recount()
        self._publish()
        self.generation += 1
