"""The .rxe file format: header, dataspace table of contents, defaults, clumps, code.

``parse`` reads a file the way `cCmdReadFileHeader` and `cCmdActivateProgram`
(c_cmd.c) do and returns an immutable ``Image``; it raises ``RxeError`` with the
firmware's status (ERR_VER, ERR_FILE) for every file the firmware would refuse.
All fields are little-endian; each section starts at an even offset.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from .errors import RxeError, Status

FORMAT = b"MindstormsNXT\0"  # VM_FORMAT_STRING, compared with strncmp (stops at the NUL)
HEADER_SIZE = 38
OLDEST_MINOR, CURRENT_MAJOR = 4, 1  # VM_OLDEST_COMPATIBLE_VERSION 0x0004, FIRMWAREVERSION 0x011D
NOT_A_CLUMP = 0xFF
POOL_MAX_SIZE = 32768
CLUMP_RECORD_SIZE = 28  # sizeof(CLUMP_REC) on the ARM: what each clump takes from the pool
DEFAULT_DEFAULT = 0x01  # TOC flag: no default in the file, zero-filled


@dataclass(frozen=True, slots=True)
class Entry:
    """A dataspace TOC entry: type code, flags, and DSOffset (a member count for a cluster)."""

    type: int
    flags: int
    offset: int


@dataclass(frozen=True, slots=True)
class Clump:
    fire_count: int  # InitFireCount: upstream dependencies to satisfy before it runs
    dependents: tuple[int, ...]
    start: int  # word index of the first instruction in the code space
    end: int  # word index of the last word (CodeEnd)


@dataclass(frozen=True, slots=True)
class Image:
    """A program as the loader found it; ``memory.Dataspace`` brings it to life."""

    version: tuple[int, int]
    toc: tuple[Entry, ...]
    ds_size: int  # DataspaceSize: static part plus dynamic defaults
    static_size: int  # DSStaticSize
    static_defaults: bytes  # consumed entry by entry at activation
    dynamic_defaults: bytes  # copied to dataspace offset static_size (arrays, the DVA)
    dv_head: int
    dv_tail: int
    dva_offset: int  # DopeVectorOffset: where the dope-vector array starts in the dataspace
    clumps: tuple[Clump, ...]
    code: tuple[int, ...]  # 16-bit code words


def pool_start(clump_count: int) -> int:
    """Where the dataspace starts in the pool: after the clump records, aligned to 4."""
    return (clump_count * CLUMP_RECORD_SIZE + 3) & ~3


def _even(offset: int) -> int:
    return offset + offset % 2


def parse(data: bytes) -> Image:
    """The program in ``data``, or RxeError as `cCmdActivateProgram` would refuse it."""
    data = bytes(data)
    if len(data) < HEADER_SIZE:
        raise RxeError(f"not an .rxe program: {len(data)} bytes, shorter than its header")
    if data[:len(FORMAT)] != FORMAT:
        raise RxeError("not an .rxe program: no 'MindstormsNXT' format string", Status.ERR_VER)
    major, minor = data[14], data[15]
    if minor < OLDEST_MINOR or major > CURRENT_MAJOR:
        raise RxeError(f"file format version {major}.{minor} is not one firmware 1.29 runs "
                       f"(needs minor >= {OLDEST_MINOR}, major <= {CURRENT_MAJOR})",
                       Status.ERR_VER)
    (ds_count, ds_size, static_size, defaults_size, dynamic_at, dynamic_size, dv_head,
     dv_tail, dva_offset, clump_count, code_count) = struct.unpack_from("<11H", data, 16)
    if not 0 < clump_count < NOT_A_CLUMP:
        raise RxeError(f"clump count {clump_count} is outside 1..254")
    if code_count == 0:
        raise RxeError("the code space is empty")
    toc_at = _even(HEADER_SIZE)
    defaults_at = _even(toc_at + 4 * ds_count)
    clumps_at = _even(defaults_at + defaults_size)
    deps_at = clumps_at + 4 * clump_count
    if deps_at > len(data):
        raise RxeError("the file ends inside its clump records")
    records = [struct.unpack_from("<BBH", data, clumps_at + 4 * i) for i in range(clump_count)]
    code_at = _even(deps_at + sum(deps for _, deps, _ in records))
    if code_at != len(data) - 2 * code_count:
        raise RxeError(f"sections end at byte {code_at}, but {code_count} code words need "
                       f"the code to start at {len(data) - 2 * code_count}")
    if ds_size == 0:
        raise RxeError("the dataspace is empty")
    if pool_start(clump_count) + ds_size > POOL_MAX_SIZE:
        raise RxeError(f"a dataspace of {ds_size} bytes does not fit the "
                       f"{POOL_MAX_SIZE}-byte memory pool")
    if dynamic_at + dynamic_size != defaults_size or static_size + dynamic_size > ds_size:
        raise RxeError("the defaults do not add up to the dataspace the header describes")
    toc = tuple(Entry(*struct.unpack_from("<BBh", data, toc_at + 4 * i)) for i in range(ds_count))
    code = struct.unpack_from(f"<{code_count}H", data, code_at)
    clumps, deps = [], deps_at
    for i, (fire, count, start) in enumerate(records):
        end = records[i + 1][2] - 1 if i + 1 < clump_count else code_count - 1
        if start >= code_count:
            raise RxeError(f"clump {i} starts at word {start}, past the code ({code_count} words)")
        dependents = tuple(data[deps:deps + count])
        if any(d >= clump_count for d in dependents):
            raise RxeError(f"clump {i} names a dependent clump that does not exist")
        clumps.append(Clump(fire, dependents, start, end))
        deps += count
    if not any(c.fire_count == 0 for c in clumps):
        raise RxeError("no clump can start: every clump waits for another")
    return Image(version=(major, minor), toc=toc, ds_size=ds_size, static_size=static_size,
                 static_defaults=data[defaults_at:defaults_at + dynamic_at],
                 dynamic_defaults=data[defaults_at + dynamic_at:defaults_at + defaults_size],
                 dv_head=dv_head, dv_tail=dv_tail, dva_offset=dva_offset,
                 clumps=tuple(clumps), code=tuple(code))
