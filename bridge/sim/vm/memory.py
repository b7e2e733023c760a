"""The dataspace: typed scalars at fixed offsets, arrays behind dope vectors.

One ``bytearray`` is the dataspace as the firmware keeps it (c_cmd.c): the
static part, then array storage that grows at the end and is compacted when the
32 KB memory pool runs out (`cCmdDVArrayAlloc`, `cCmdDSCompact`). A location is
a TOC entry plus a byte offset, as in `cCmdDSPtr`: top-level entries use offset
0; an array element's members use the element's offset in the dataspace. Dope
vectors (offset, element size, count) live in Python lists rather than in the
DVA bytes; their indexes, which the dataspace holds, are the firmware's.

Deliberate differences, all where the firmware leaves the result undefined:
new array elements are zeroed (the pool holds stale bytes), and the walk that
gives nested arrays their dope vectors visits every member (cCmdAllocSubArray-
DopeVectors skips members after an array inside a cluster).
"""

from __future__ import annotations

import math
import struct

from .errors import Fault, RxeError, Status
from .ops import SIZES, TC
from .rxe import DEFAULT_DEFAULT, POOL_MAX_SIZE, Image, pool_start

NOT_AN_OFFSET = 0xFFFF
DV_GROWTH = 25  # DV_ARRAY_GROWTH_COUNT
DV_RECORD = 10  # bytes per dope vector in the DVA
FORMATS = {TC.UBYTE: "<B", TC.SBYTE: "<b", TC.UWORD: "<H", TC.SWORD: "<h", TC.ULONG: "<I",
           TC.SLONG: "<i", TC.ARRAY: "<H", TC.MUTEX: "<I", TC.FLOAT: "<f"}
STRUCTS = {tc: struct.Struct(f) for tc, f in FORMATS.items()}
STORE = {tc: struct.Struct(f.upper()) for tc, f in FORMATS.items() if tc != TC.FLOAT}
MASKS = {TC.UBYTE: 0xFF, TC.SBYTE: 0xFF, TC.UWORD: 0xFFFF, TC.SWORD: 0xFFFF,
         TC.ULONG: 0xFFFFFFFF, TC.SLONG: 0xFFFFFFFF}
AGGREGATES = (TC.ARRAY, TC.CLUSTER)


def to_int(value: float) -> int:
    """A float stored into an integer: truncated, through SLONG (research: IMP), 32-bit wrap.

    NaN gives 0 and infinities saturate; the firmware leaves both undefined.
    """
    if value != value:
        return 0
    if math.isinf(value):
        return 0x7FFFFFFF if value > 0 else -0x80000000
    return int(value)


def rounded(value: float) -> int:
    """`cCmdGetFloat`: a float read by an integer getter rounds half away from zero."""
    return to_int(value + 0.5 if value >= 0 else value - 0.5)


def f32(value: float) -> float:
    """A value as the ARM's single-precision float holds it."""
    try:
        return struct.unpack("<f", struct.pack("<f", value))[0]
    except OverflowError:
        return math.copysign(math.inf, value)


class Dataspace:
    """The running program's memory, inflated from an ``Image`` (`cCmdActivateProgram`)."""

    def __init__(self, image: Image) -> None:
        self.types = [e.type for e in image.toc]
        self.offsets = [e.offset for e in image.toc]
        self.flags = [e.flags for e in image.toc]
        self._next: dict[int, int | None] = {}
        if any(t > TC.FLOAT for t in self.types):
            raise RxeError("a dataspace entry has an unknown type code", Status.ERR_INSTR)
        self.limit = POOL_MAX_SIZE - pool_start(len(image.clumps))
        self.mem = bytearray(image.ds_size)
        self.static_size = image.static_size
        used = 0
        i = 0 if self.types else None
        try:
            while i is not None:
                used = self._inflate(image.static_defaults, used, i)
                i = self.next_id(i)
        except (IndexError, TypeError, struct.error, RecursionError) as e:
            raise RxeError(f"the dataspace table is inconsistent: {e}") from None
        if used != len(image.static_defaults):
            raise RxeError(f"the dataspace takes {used} bytes of static defaults, "
                           f"the file has {len(image.static_defaults)}")
        self.mem[image.static_size:image.static_size + len(image.dynamic_defaults)] = \
            image.dynamic_defaults
        self._load_dva(image.dva_offset)

    # -- activation ---------------------------------------------------------

    def _inflate(self, defaults: bytes, used: int, i: int) -> int:
        """`cCmdInflateDSDefaults`: clusters recurse, arrays take their DV index."""
        if self.types[i] == TC.CLUSTER:
            for member in self.members(i):
                used = self._inflate(defaults, used, member)
            return used
        size = SIZES[self.types[i]]
        at = self.offsets[i]
        if at < 0 or at + size > len(self.mem):
            raise RxeError(f"dataspace entry {i} lies outside the dataspace")
        if self.flags[i] & DEFAULT_DEFAULT:
            self.mem[at:at + size] = bytes(size)
            return used
        if used + size > len(defaults):
            raise RxeError("the static defaults end before the dataspace does")
        self.mem[at:at + size] = defaults[used:used + size]
        return used + size

    def _load_dva(self, dva_offset: int) -> None:
        """Read the dope vectors out of the DVA and grow it as activation does."""
        if dva_offset + DV_RECORD > len(self.mem):
            raise RxeError("the dope-vector array lies outside the dataspace")
        off, esize, count = struct.unpack_from("<3H", self.mem, dva_offset)
        if off != dva_offset or esize != DV_RECORD or dva_offset + DV_RECORD * count > len(
                self.mem):
            raise RxeError("the dope-vector array is not where its own dope vector says")
        self.dv_off, self.dv_size, self.dv_count, self.dv_cap = [], [], [], []
        for k in range(count):
            off, esize, n = struct.unpack_from("<3H", self.mem, dva_offset + DV_RECORD * k)
            if off != NOT_AN_OFFSET and off + esize * n > len(self.mem):
                raise RxeError(f"dope vector {k} points outside the dataspace")
            self.dv_off.append(off)
            self.dv_size.append(esize)
            self.dv_count.append(n)
            self.dv_cap.append(esize * n)
        self.free: list[int] = []
        self._grow_dva(min(count // 2, 200))  # cCmdActivateProgram primes the free list

    def _grow_dva(self, extra: int) -> None:
        """`cCmdGrowDopeVectorArray`: the DVA is an array too, and moves to the end."""
        old = len(self.dv_off)
        self.dv_resize(0, old + extra)
        for lst, fill in ((self.dv_off, NOT_AN_OFFSET), (self.dv_size, 0), (self.dv_count, 0),
                          (self.dv_cap, 0)):
            lst.extend([fill] * extra)
        self.dv_count[0] = old + extra
        self.free.extend(range(old + extra - 1, old - 1, -1))

    # -- the TOC ----------------------------------------------------------------

    def next_id(self, i: int) -> int | None:
        """`cCmdNextDSElement`: the entry after ``i`` and everything nested in it."""
        if i not in self._next:
            n: int | None = i + 1
            if n >= len(self.types):
                n = None
            elif self.types[i] == TC.ARRAY:
                n = self.next_id(n)
            elif self.types[i] == TC.CLUSTER:
                for _ in range(self.offsets[i]):
                    if n is None:
                        break
                    n = self.next_id(n)
            self._next[i] = n
        return self._next[i]

    def members(self, i: int) -> list[int]:
        """The member entries of cluster ``i``."""
        out, m = [], i + 1
        for _ in range(self.offsets[i]):
            if m is None or m >= len(self.types):
                raise Fault(Status.ERR_ARG, f"cluster {i} runs past the end of the dataspace")
            out.append(m)
            m = self.next_id(m)
        return out

    def same_type(self, a: int, b: int) -> bool:
        """`cCmdCompareDSType`: two entries describe the same type."""
        if self.types[a] != self.types[b]:
            return False
        if self.types[a] == TC.CLUSTER:
            ma, mb = self.members(a), self.members(b)
            return len(ma) == len(mb) and all(map(self.same_type, ma, mb))
        if self.types[a] == TC.ARRAY:
            return self.same_type(a + 1, b + 1)
        return True

    def elem_size(self, i: int) -> int:
        """`cCmdCalcArrayElemSize`: the element of array ``i``, each scalar aligned to its size."""
        size = align = 0
        for t in self._flat_types(i + 1):
            s = SIZES[t]
            size += -size % s if s else 0
            size += s
            align = max(align, s)
        return size + (-size % align if align else 0)

    def _flat_types(self, i: int) -> list[int]:
        if self.types[i] == TC.CLUSTER:
            return [t for m in self.members(i) for t in self._flat_types(m)]
        return [self.types[i]]

    # -- scalars ----------------------------------------------------------------

    def get(self, i: int, base: int = 0) -> int | float:
        """The value at entry ``i``: ints as their type reads them, floats as floats."""
        t = self.types[i]
        return STRUCTS[t].unpack_from(self.mem, self.offsets[i] + base)[0]

    def get_int(self, i: int, base: int = 0) -> int:
        """`cCmdGetVal`: integer getters; a float rounds (`cCmdGetFloat`), others read 0."""
        t = self.types[i]
        if 0 < t <= TC.SLONG:
            return STRUCTS[t].unpack_from(self.mem, self.offsets[i] + base)[0]
        if t == TC.FLOAT:
            return rounded(STRUCTS[t].unpack_from(self.mem, self.offsets[i] + base)[0])
        return 0  # cCmdGetError

    def get_float(self, i: int, base: int = 0) -> float:
        """`cCmdGetValFlt`."""
        t = self.types[i]
        if 0 < t <= TC.SLONG or t == TC.FLOAT:
            return float(STRUCTS[t].unpack_from(self.mem, self.offsets[i] + base)[0])
        return 0.0

    def set_int(self, i: int, value: int, base: int = 0) -> None:
        """`cCmdSetVal`: truncated to the type. A float destination gets the value converted
        (the firmware's setter table has no float entry: undefined there)."""
        t = self.types[i]
        if t in MASKS:
            STORE[t].pack_into(self.mem, self.offsets[i] + base, value & MASKS[t])
        elif t == TC.FLOAT:
            STRUCTS[t].pack_into(self.mem, self.offsets[i] + base, f32(value))

    def set_float(self, i: int, value: float, base: int = 0) -> None:
        """`cCmdSetValFlt`: a float stored into an integer truncates (through SLONG)."""
        t = self.types[i]
        if t == TC.FLOAT:
            STRUCTS[t].pack_into(self.mem, self.offsets[i] + base, f32(value))
        elif t in MASKS:
            STORE[t].pack_into(self.mem, self.offsets[i] + base, to_int(value) & MASKS[t])

    # -- arrays -----------------------------------------------------------------

    def dv(self, i: int, base: int = 0) -> int:
        """`cCmdGetDVIndex`: the dope vector of array ``i``."""
        k = STRUCTS[TC.ARRAY].unpack_from(self.mem, self.offsets[i] + base)[0]
        if not 0 < k < len(self.dv_off):
            raise Fault(Status.ERR_ARG, f"array entry {i} holds no valid dope vector ({k})")
        return k

    def count(self, i: int, base: int = 0) -> int:
        return self.dv_count[self.dv(i, base)]

    def elem(self, k: int, index: int) -> int:
        """ARRAY_ELEM_OFFSET: where element ``index`` of dope vector ``k`` starts."""
        return self.dv_off[k] + self.dv_size[k] * index

    def data(self, i: int, base: int = 0) -> bytes:
        """The bytes of array ``i`` (a string includes its NUL)."""
        k = self.dv(i, base)
        if not self.dv_count[k]:
            return b""
        at = self.dv_off[k]
        return bytes(self.mem[at:at + self.dv_count[k] * self.dv_size[k]])

    def text(self, i: int, base: int = 0) -> bytes:
        """A string's characters up to its first NUL."""
        return self.data(i, base).split(b"\0", 1)[0]

    def put(self, i: int, payload: bytes, base: int = 0) -> None:
        """Resize byte array ``i`` to ``payload`` and copy it in."""
        self.resize(i, len(payload), base)
        if payload:
            at = self.dv_off[self.dv(i, base)]
            self.mem[at:at + len(payload)] = payload

    def copy_array(self, d: int, do: int, s: int, so: int) -> None:
        """Array ``d`` becomes a byte copy of array ``s`` (same scalar element type)."""
        payload, count = self.data(s, so), self.count(s, so)
        self.resize(d, count, do)
        if payload:
            at = self.dv_off[self.dv(d, do)]
            self.mem[at:at + len(payload)] = payload

    def resize(self, i: int, count: int, base: int = 0) -> None:
        """`cCmdDSArrayAlloc`: resize array ``i``, giving nested arrays dope vectors."""
        k = self.dv(i, base)
        old = self.dv_count[k]
        if old == count:
            return
        self.dv_resize(k, count)
        e = i + 1
        if self.types[e] not in AGGREGATES:
            return
        for index in range(count, old):
            self._free_nested(e, self.elem(k, index))
        for index in range(old, count):
            self._alloc_nested(e, self.elem(k, index))

    def dv_resize(self, k: int, count: int) -> None:
        """`cCmdDVArrayAlloc`: shrink in place; grow in place or move to the end of the pool."""
        if count > 0xFFFF:
            raise Fault(Status.ERR_MEM, f"an array of {count} elements does not fit the pool")
        size = count * self.dv_size[k]
        if size > self.dv_cap[k] or (self.dv_off[k] == NOT_AN_OFFSET and size):
            at = self._allocate(size)
            old = self.dv_count[k] * self.dv_size[k]
            if old and self.dv_off[k] != NOT_AN_OFFSET:
                src = self.dv_off[k]
                self.mem[at:at + old] = self.mem[src:src + old]
            self.dv_off[k], self.dv_cap[k] = at, size
        self.dv_count[k] = count

    def _allocate(self, size: int) -> int:
        """Room for ``size`` bytes at the 4-aligned end of the dataspace, compacting once."""
        for attempt in range(2):
            at = len(self.mem) + -len(self.mem) % 4
            if at + size < self.limit:
                self.mem.extend(bytes(at + size - len(self.mem)))
                return at
            if attempt == 0:
                self.compact()
        raise Fault(Status.ERR_MEM, f"out of memory: {size} more bytes do not fit the "
                                    f"{POOL_MAX_SIZE}-byte pool")

    def compact(self) -> None:
        """`cCmdDSCompact`: pack every live array after the static part, in offset order."""
        mem = bytearray(self.mem[:self.static_size])
        for k in sorted((k for k, o in enumerate(self.dv_off) if o != NOT_AN_OFFSET),
                        key=self.dv_off.__getitem__):
            mem.extend(bytes(-len(mem) % 4))
            size = self.dv_count[k] * self.dv_size[k]
            at = self.dv_off[k]
            self.dv_off[k], self.dv_cap[k] = len(mem), size
            mem.extend(self.mem[at:at + size])
        self.mem[:] = mem

    def alloc_dv(self, esize: int) -> int:
        """`cCmdAllocDopeVector`: a fresh empty dope vector from the free list."""
        if not self.free:
            self._grow_dva(DV_GROWTH)
        k = self.free.pop()
        self.dv_off[k], self.dv_size[k], self.dv_count[k], self.dv_cap[k] = \
            NOT_AN_OFFSET, esize, 0, 0
        return k

    def free_dv(self, k: int) -> None:
        """`cCmdFreeDopeVector`."""
        self.dv_off[k], self.dv_size[k], self.dv_count[k], self.dv_cap[k] = NOT_AN_OFFSET, 0, 0, 0
        self.free.append(k)

    def _alloc_nested(self, e: int, at: int) -> None:
        if self.types[e] == TC.CLUSTER:
            for m in self.members(e):
                self._alloc_nested(m, at)
        elif self.types[e] == TC.ARRAY:
            k = self.alloc_dv(self.elem_size(e))
            STORE[TC.ARRAY].pack_into(self.mem, self.offsets[e] + at, k)

    def _free_nested(self, e: int, at: int) -> None:
        """`cCmdFreeSubArrayDopeVectors`."""
        if self.types[e] == TC.CLUSTER:
            for m in self.members(e):
                self._free_nested(m, at)
        elif self.types[e] == TC.ARRAY:
            k = self.dv(e, at)
            if self.types[e + 1] in AGGREGATES:
                for index in range(self.dv_count[k]):
                    self._free_nested(e + 1, self.elem(k, index))
            self.free_dv(k)

    # -- flattening ---------------------------------------------------------------

    def flatten(self, i: int, base: int = 0) -> bytes:
        """`cCmdFlattenToByteArray`: the raw bytes of scalars, arrays' elements in order."""
        t = self.types[i]
        if t == TC.ARRAY:
            k = self.dv(i, base)
            if self.types[i + 1] not in AGGREGATES:
                return self.data(i, base)
            return b"".join(self.flatten(i + 1, self.elem(k, n)) for n in range(self.dv_count[k]))
        if t == TC.CLUSTER:
            return b"".join(self.flatten(m, base) for m in self.members(i))
        at = self.offsets[i] + base
        return bytes(self.mem[at:at + SIZES[t]])

    def unflatten(self, i: int, payload: bytes, used: int = 0, base: int = 0) -> int:
        """`cCmdUnflattenFromByteArray` into an already sized destination; bytes consumed."""
        t = self.types[i]
        if t == TC.ARRAY:
            k = self.dv(i, base)
            if self.types[i + 1] not in AGGREGATES:
                size = self.dv_count[k] * self.dv_size[k]
                at = self.dv_off[k]
                self.mem[at:at + size] = payload[used:used + size]
                return used + size
            for n in range(self.dv_count[k]):
                used = self.unflatten(i + 1, payload, used, self.elem(k, n))
            return used
        if t == TC.CLUSTER:
            for m in self.members(i):
                used = self.unflatten(m, payload, used, base)
            return used
        at, size = self.offsets[i] + base, SIZES[t]
        self.mem[at:at + size] = payload[used:used + size]
        return used + size
