"""How LEGO firmware 1.29's loader lays files out in the user flash and finds them by name.

The geometry and size arithmetic of ``d_loader.h`` / ``d_loader.c`` (sectors, headers,
what a size books and takes, the free space the loader believes in), the file types,
the names that make linear files, a file as the table holds it, and how FIND patterns
match (research/system-commands.md §3). Pure functions and data; the requests that use
them, with their handles and statuses, are flash.py's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# -- geometry (d_loader.h) -----------------------------------------------------------

SECTOR = 256  # SECTORSIZE
USER_FLASH = (0x122100, 0x13FE00)  # STARTOFUSERFLASH .. STARTOFFILETABLE
SECTORS = (USER_FLASH[1] - USER_FLASH[0]) // SECTOR  # 477 sectors, 122,112 bytes
MAX_FILES = 127  # FILETABLE_SIZE - 1: the table's last entry is its version (d_loader.c)
HEADER = 36  # HEADERFIXEDSIZE: name[20], start, FileSize, DataSize, checksum, type
NAME_MAX = 19  # FILENAME_LENGTH (modules.h)

# FileType bits (d_loader.h): what OPEN WRITE, OPEN WRITE LINEAR and OPEN WRITE DATA make
SYSTEM_FILE, DATA_FILE, LINEAR, NONLINEAR = 0x01, 0x02, 0x04, 0x08
KINDS = {"system": SYSTEM_FILE | NONLINEAR, "linear": SYSTEM_FILE | LINEAR,
         "data": DATA_FILE | NONLINEAR}

# Search types (d_loader.h FULLNAME, NAME, EXTENTION, WILDCARD)
EXACT, PREFIX, CONTAINS, EVERYTHING = range(1, 5)


# -- sizes ---------------------------------------------------------------------------

def reserved_sectors(size: int) -> int:
    """Sectors OPEN WRITE books for a file of ``size`` bytes (``dLoaderCreateFileHeader``):
    the 36-byte header, 2 bytes of sector table per sector after the first, the data."""
    return -(-(size + HEADER - 2) // (SECTOR - 2))


def header_bytes(size: int) -> int:
    """The header flashed before the data (``HeaderByteSize``): rounded up to 4 bytes."""
    raw = HEADER + 2 * (reserved_sectors(size) - 1)
    return raw + -raw % 4


def occupied_sectors(header: int, size: int) -> int:
    """Sectors a file really takes (``dLoaderAllocateHeader``, ``dLoaderUpdateSectorTable``).

    The header's rounding can push the data one sector past ``reserved_sectors``
    (at 480 of the 122,200 possible sizes, e.g. 473 bytes: 2 booked, 3 taken).
    """
    return max(1, -(-(header + size) // SECTOR))


def free_space(sectors: int) -> int:
    """The largest file the loader believes ``sectors`` free sectors hold
    (``dLoaderCalcFreeFileSpace``): their bytes less the header such a file needs, whose
    sector table is one entry shorter when it ends within 4 bytes of a sector's end.
    1.29 leaves the value uninitialised for 0 sectors; HEAD (and this model) says 0."""
    if not sectors:
        return 0
    entries = sectors - 1
    if (HEADER + 2 * entries) % SECTOR < 4:
        entries -= 1
    header = HEADER + 2 * entries
    return sectors * SECTOR - (header + -header % 4)


def is_sys_file_name(name: str) -> bool:
    """OPEN WRITE makes a linear file of this name (c_comm.c ``cCommCheckSysFileType``):
    ".RXE", ".SYS" or ".RTM" anywhere in the upper-cased name from its second character."""
    tail = upper(name)[1:]
    return any(ext in tail for ext in (b".RXE", b".SYS", b".RTM"))


def upper(name: str) -> bytes:
    return name.encode("latin-1").upper()  # C toupper: ASCII letters only


# -- files and names -------------------------------------------------------------

@dataclass
class File:
    name: str  # as given; every comparison ignores case
    kind: int  # FileType: SYSTEM_FILE or DATA_FILE, with LINEAR or NONLINEAR
    file_size: int  # FileSize: the bytes reserved
    data_size: int  # DataSize: the bytes a reader sees
    header: int  # header_bytes at creation (CROP keeps it)
    sectors: list[int] = field(default_factory=list)
    data: bytearray = field(default_factory=bytearray)

    @property
    def is_data(self) -> bool:
        return bool(self.kind & DATA_FILE)

    @property
    def is_linear(self) -> bool:
        return bool(self.kind & LINEAR)

    @property
    def content(self) -> bytes:
        return bytes(self.data[: self.data_size])


def search_key(pattern: str) -> tuple[bytes, int]:
    """How FIND patterns match (d_loader.c ``dLoaderInsertSearchStr``): "*.*" anywhere
    matches everything; else ".*" the prefix before the last character; else "*." the 4
    characters after the first, anywhere in the name; else the whole name. No case."""
    raw = pattern.encode("latin-1")
    if b"*.*" in raw:
        return raw, EVERYTHING
    if b".*" in raw:
        return raw[:-1].upper(), PREFIX
    if b"*." in raw:
        return raw[1:5].upper(), CONTAINS
    return raw.upper(), EXACT


def matches(name: str, key: tuple[bytes, int]) -> bool:
    """d_loader.c ``dLoaderCheckName``: the upper-cased name against a search key."""
    text, kind = key
    key = upper(name)
    if kind == EVERYTHING:
        return True
    if kind == PREFIX:
        return key.startswith(text)
    if kind == CONTAINS:
        return text in key
    return key == text
