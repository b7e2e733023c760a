"""Instruction decoding: each instruction of the code space becomes a Python closure once.

Encoding (c_cmd.h macros, `cCmdInterpFromClump`): bits 15-12 of the first word
are the size in bytes (0xE: variable, the size is the second word); bit 11 marks
a short instruction (bits 10-8 pick MOV, ACQUIRE, RELEASE or SUBCALL, bits 7-0
are a signed argument); otherwise bits 10-8 are the comparison code and bits
7-0 the opcode. Arguments are dataspace entry IDs unless an opcode takes an
immediate; 0xFFFF (NA) means "unwired". Branch offsets count words from the
branch instruction.

A closure takes its program counter and returns the next one, or a negative
signal (DONE, SUSPEND, ROTATE, STOP) after it has moved clumps between queues;
a failing instruction raises ``Fault``. Scalars in the static dataspace get
fast paths; everything else goes through `poly` and `memory` like c_cmd.c.
"""

from __future__ import annotations

import random
import re
from collections.abc import Callable
from typing import TYPE_CHECKING

from . import iomap, poly, syscalls
from .errors import Fault, Status
from .memory import AGGREGATES, MASKS, STORE, STRUCTS, f32
from .ops import (
    BINOP,
    DISPATCH,
    EQ,
    GTEQ,
    LAST_INT,
    LTEQ,
    OTHER,
    SHORT_OPS,
    TC,
    UNOP1,
    UNOP2,
    VARIABLE_SIZE,
    Op,
    describe,
)

if TYPE_CHECKING:
    from .vm import VM

DONE, SUSPEND, ROTATE, STOP, TIMES_UP = -1, -2, -3, -4, -5  # CLUMP_DONE, CLUMP_SUSPEND, …
NA = 0xFFFF
Instr = Callable[[int], int]


def _s16(w: int) -> int:
    return w - 0x10000 if w & 0x8000 else w


def scalar_hints(vm: VM) -> list[bool]:
    """Per clump: does it get `cCmdInterpScalarUnop2`? (`cCmdActivateProgram` scans each clump:
    a NOT or BRTST of an aggregate sends the whole clump to the polymorphic unop.) Only NOT of
    a float differs between the two: the scalar one reads it rounded."""
    words, types = vm.image.code, vm.ds.types
    hints = []
    for start, end in zip(vm.start_pc, vm.end_pc, strict=True):
        pc, scalar = start, True
        while scalar and pc < end:
            w = words[pc]
            size = w >> 12
            if size == VARIABLE_SIZE and pc + 1 < len(words):
                size = words[pc + 1]
            if not w & 0x0800 and size == 6 and w & 0xFF in (Op.NOT, Op.BRTST) \
                    and pc + 2 < len(words) and words[pc + 2] < len(types):
                scalar = types[words[pc + 2]] not in AGGREGATES
            pc += max(1, size // 2)
        hints.append(scalar)
    return hints


def decode(vm: VM, pc: int) -> Instr:
    """The closure for the instruction at ``pc`` (cached in ``vm.code``)."""
    words = vm.image.code
    w = words[pc]
    if w & 0x0800:
        arg = (w & 0xFF) - 0x100 if w & 0x80 else w & 0xFF
        op, nwords = _short(vm, pc, (w >> 8) & 7, arg)
    else:
        nibble, opcode, cc = w >> 12, w & 0xFF, (w >> 8) & 7
        size = nibble
        if nibble == VARIABLE_SIZE:
            if pc + 1 >= len(words):
                raise Fault(Status.ERR_INSTR, "a variable-size instruction is cut off")
            size = words[pc + 1]
        # dispatch goes by the size nibble: variable-size instructions are always "other"
        group = nibble if nibble in (UNOP1, UNOP2, BINOP) else OTHER \
            if nibble in (10, 12, 14, VARIABLE_SIZE) else None
        if group is None or opcode not in DISPATCH[group]:
            raise Fault(Status.ERR_INSTR, _unknown(opcode, size, group))
        nwords = max(1, size // 2)
        if pc + nwords > len(words):
            raise Fault(Status.ERR_INSTR, "an instruction runs past the end of the code")
        try:
            op = FACTORIES[(group, opcode)](vm, pc, cc, words[pc + 1:pc + nwords])
        except (ValueError, IndexError):  # too few argument words for the opcode
            raise Fault(Status.ERR_INSTR, f"{Op(opcode).name} of {size} bytes lacks arguments")\
                from None
    vm.code[pc] = op
    return op


def _unknown(opcode: int, size: int, group: int | None) -> str:
    """Why `cCmdInterpFromClump`'s dispatch ends in ERR_INSTR for this instruction."""
    if opcode not in Op._value2member_map_:
        return describe(opcode)
    if not any(opcode in ops for ops in DISPATCH.values()):
        return f"{Op(opcode).name} is not implemented by firmware 1.29"
    if group is None:
        return f"{Op(opcode).name} with an instruction size of {size} bytes does not exist"
    return f"{Op(opcode).name} is not an instruction of {size} bytes"


def _check(vm: VM, name: str, *ids: int, na: bool = False) -> None:
    n = len(vm.ds.types)
    for i in ids:
        if i >= n and not (na and i == NA):
            raise Fault(Status.ERR_INSTR, f"{name} refers to dataspace entry {i}, which "
                                          f"does not exist ({n} entries)")


def _scalar(vm: VM, i: int) -> bool:
    t = vm.ds.types[i]
    return 0 < t <= LAST_INT


# -- short instructions ------------------------------------------------------------------

def _short(vm: VM, pc: int, code: int, arg: int) -> tuple[Instr, int]:
    """`cCmdInterpShortMove` … `cCmdInterpShortSubCall`: arguments relative to word 1."""
    words = vm.image.code
    if code >= len(SHORT_OPS):
        raise Fault(Status.ERR_INSTR, f"short instruction {code} does not exist")
    op = SHORT_OPS[code]
    if op in (Op.ACQUIRE, Op.RELEASE):
        return _mutex(vm, op, arg & 0xFFFF, pc + 1), 1
    if pc + 1 >= len(words):
        raise Fault(Status.ERR_INSTR, "a short instruction is cut off")
    w1 = words[pc + 1]
    target = (arg + _s16(w1)) & 0xFFFF
    if op == Op.MOV:
        return _move(vm, target, w1, pc + 2), 2
    return _subcall(vm, target, w1, pc + 2), 2


# -- moves and arithmetic ---------------------------------------------------------------

def _move(vm: VM, d: int, s: int, nxt: int) -> Instr:
    """`cCmdMove`."""
    _check(vm, "MOV", d, s)
    ds = vm.ds
    mem, td, ts = ds.mem, ds.types[d], ds.types[s]
    od, os_ = ds.offsets[d], ds.offsets[s]
    if _scalar(vm, d) and _scalar(vm, s):
        if td == ts:
            n = STRUCTS[td].size

            def same(pc: int) -> int:
                mem[od:od + n] = mem[os_:os_ + n]
                return nxt
            return same
        get, put, mask = STRUCTS[ts].unpack_from, STORE[td].pack_into, MASKS[td]

        def convert(pc: int) -> int:
            put(mem, od, get(mem, os_)[0] & mask)
            return nxt
        return convert
    if td == ts == TC.FLOAT:
        def floats(pc: int) -> int:
            mem[od:od + 4] = mem[os_:os_ + 4]
            return nxt
        return floats

    def general(pc: int) -> int:
        poly.move(ds, d, s)
        return nxt
    return general


def _set(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_SET: the immediate, zero-extended, through the destination's integer setter."""
    d, imm = args
    _check(vm, "SET", d)
    ds, nxt = vm.ds, pc0 + 3
    if not _scalar(vm, d):
        def other(pc: int) -> int:
            ds.set_int(d, imm)
            return nxt
        return other
    mem, od, put, value = ds.mem, ds.offsets[d], STORE[ds.types[d]].pack_into, \
        imm & MASKS[ds.types[d]]

    def fast(pc: int) -> int:
        put(mem, od, value)
        return nxt
    return fast


FAST_BINOPS = {Op.ADD: int.__add__, Op.SUB: int.__sub__, Op.MUL: int.__mul__,
               Op.AND: int.__and__, Op.OR: int.__or__, Op.XOR: int.__xor__}


def _binop(vm: VM, pc0: int, cc: int, args: tuple[int, ...], opcode: int) -> Instr:
    """ADD … XOR (`cCmdInterpPolyBinop`)."""
    d, a, b = args
    _check(vm, Op(opcode).name, d, a, b)
    ds, nxt = vm.ds, pc0 + 4
    if all(_scalar(vm, x) for x in (d, a, b)):
        mem = ds.mem
        od, oa, ob = ds.offsets[d], ds.offsets[a], ds.offsets[b]
        ga, gb = STRUCTS[ds.types[a]].unpack_from, STRUCTS[ds.types[b]].unpack_from
        put, mask = STORE[ds.types[d]].pack_into, MASKS[ds.types[d]]
        fn = FAST_BINOPS.get(opcode)
        if fn is not None:
            def fast(pc: int) -> int:
                put(mem, od, fn(ga(mem, oa)[0], gb(mem, ob)[0]) & mask)
                return nxt
            return fast
        ta, tb = ds.types[a], ds.types[b]

        def scalar(pc: int) -> int:
            put(mem, od, poly.binop(opcode, cc, ga(mem, oa)[0], gb(mem, ob)[0], ta, tb) & mask)
            return nxt
        return scalar

    def general(pc: int) -> int:
        poly.poly_binop(ds, opcode, cc, d, 0, a, 0, b, 0)
        return nxt
    return general


def _unop(vm: VM, pc0: int, cc: int, args: tuple[int, ...], opcode: int) -> Instr:
    """NEG, NOT, TST, SQRT, ABS (`cCmdInterpPolyUnop2`; NOT via `cCmdInterpScalarUnop2` in
    scalar clumps, which reads a float rounded)."""
    d, s = args
    _check(vm, Op(opcode).name, d, s)
    ds, nxt = vm.ds, pc0 + 3
    clump = _clump_of(vm, pc0)
    if opcode == Op.NOT and vm.scalar_unop[clump] and ds.types[s] not in AGGREGATES \
            and ds.types[d] not in AGGREGATES:
        def scalar_not(pc: int) -> int:
            ds.set_int(d, int(ds.get_int(s) & 0xFFFFFFFF == 0))
            return nxt
        return scalar_not

    if _scalar(vm, d) and _scalar(vm, s):
        mem, get, os_, ts = ds.mem, STRUCTS[ds.types[s]].unpack_from, ds.offsets[s], ds.types[s]
        put, od, mask = STORE[ds.types[d]].pack_into, ds.offsets[d], MASKS[ds.types[d]]

        def fast(pc: int) -> int:
            put(mem, od, poly.unop(opcode, cc, get(mem, os_)[0], ts) & mask)
            return nxt
        return fast

    def general(pc: int) -> int:
        poly.poly_unop(ds, opcode, cc, d, 0, s, 0)
        return nxt
    return general


def _clump_of(vm: VM, pc: int) -> int:
    for c, (start, end) in enumerate(zip(vm.start_pc, vm.end_pc, strict=True)):
        if start <= pc <= end:
            return c
    return 0


# -- comparisons and branches -------------------------------------------------------------

def _cmp(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_CMP: scalars, strings and aggregates into a boolean, or element-wise."""
    d, a, b = args
    _check(vm, "CMP", d, a, b)
    ds, nxt, types = vm.ds, pc0 + 4, vm.ds.types
    if _scalar(vm, a) and _scalar(vm, b) and _scalar(vm, d):
        mem, ga, gb = ds.mem, STRUCTS[types[a]].unpack_from, STRUCTS[types[b]].unpack_from
        oa, ob, od, put = ds.offsets[a], ds.offsets[b], ds.offsets[d], STORE[types[d]].pack_into
        ta, tb = types[a], types[b]

        def fast(pc: int) -> int:
            put(mem, od, poly.compare(cc, ga(mem, oa)[0], gb(mem, ob)[0], ta, tb))
            return nxt
        return fast
    if types[a] in AGGREGATES and types[b] in AGGREGATES and types[d] not in AGGREGATES:
        def aggregates(pc: int) -> int:
            ds.set_int(d, poly.compare_aggregates(ds, cc, a, 0, b, 0))
            return nxt
        return aggregates

    def elementwise(pc: int) -> int:
        poly.poly_binop(ds, Op.CMP, cc, d, 0, a, 0, b, 0)
        return nxt
    return elementwise


def _brcmp(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_BRCMP: integer getters (a float is rounded), aggregates compared as by CMP."""
    off, a, b = args
    _check(vm, "BRCMP", a, b)
    ds, nxt, jump = vm.ds, pc0 + 4, pc0 + _s16(off)
    if _scalar(vm, a) and _scalar(vm, b):
        mem, types = ds.mem, ds.types
        ga, gb = STRUCTS[types[a]].unpack_from, STRUCTS[types[b]].unpack_from
        oa, ob, ta, tb = ds.offsets[a], ds.offsets[b], types[a], types[b]

        def fast(pc: int) -> int:
            return jump if poly.compare(cc, ga(mem, oa)[0], gb(mem, ob)[0], ta, tb) else nxt
        return fast

    def general(pc: int) -> int:
        return jump if poly.compare_aggregates(ds, cc, a, 0, b, 0) else nxt
    return general


def _brtst(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_BRTST: the value, read signed, against 0; NA compares 0 with 0."""
    off, s = args
    nxt, jump = pc0 + 3, pc0 + _s16(off)
    if s == NA:
        taken = jump if cc in (EQ, LTEQ, GTEQ) else nxt
        return lambda pc: taken
    _check(vm, "BRTST", s)
    ds = vm.ds
    if _scalar(vm, s):
        mem, get, os_ = ds.mem, STRUCTS[ds.types[s]].unpack_from, ds.offsets[s]
        test = poly.TESTS[cc] if cc < 6 else None
        if test is None:
            return lambda pc: nxt
        if ds.types[s] == TC.ULONG:
            def unsigned(pc: int) -> int:  # BRTST compares SLONG, whatever the type
                return jump if test(poly._s32(get(mem, os_)[0]), 0) else nxt
            return unsigned

        def fast(pc: int) -> int:
            return jump if test(get(mem, os_)[0], 0) else nxt
        return fast

    def general(pc: int) -> int:
        return jump if poly.compare(cc, ds.get_int(s), 0, TC.SLONG, TC.SLONG) else nxt
    return general


def _jmp(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    target = pc0 + _s16(args[0])
    return lambda pc: target


# -- arrays ---------------------------------------------------------------------------------

def _index(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_INDEX: an index at or past the end is ERR_ARG, which ends the program."""
    d, arr, i = args
    _check(vm, "INDEX", d, arr)
    _check(vm, "INDEX", i, na=True)
    ds, nxt = vm.ds, pc0 + 4
    if ds.types[arr] != TC.ARRAY:
        raise Fault(Status.ERR_INSTR, f"INDEX of dataspace entry {arr}, which is not an array")
    elem = arr + 1
    fast = _scalar(vm, d) and ds.types[elem] == ds.types[d] and ds.offsets[elem] == 0
    od, size = ds.offsets[d], STRUCTS[ds.types[d]].size if fast else 0

    def index(pc: int) -> int:
        n = ds.get_int(i) & 0xFFFFFFFF if i != NA else 0
        k = ds.dv(arr)
        if n >= ds.dv_count[k]:
            raise Fault(Status.ERR_ARG, f"index {n} is out of range: the array has "
                                        f"{ds.dv_count[k]} elements")
        at = ds.dv_off[k] + ds.dv_size[k] * n
        if fast:
            ds.mem[od:od + size] = ds.mem[at:at + size]
        else:
            poly.poly_unop(ds, Op.MOV, 0, d, 0, elem, at)
        return nxt
    return index


def _arrsize(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    d, arr = args
    _check(vm, "ARRSIZE", d, arr)
    ds, nxt = vm.ds, pc0 + 3

    def arrsize(pc: int) -> int:
        ds.set_int(d, ds.count(arr))
        return nxt
    return arrsize


def _arrinit(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_ARRINIT: ``n`` copies of an element."""
    d, elem, n = args
    _check(vm, "ARRINIT", d, elem)
    _check(vm, "ARRINIT", n, na=True)
    ds, nxt = vm.ds, pc0 + 4

    def arrinit(pc: int) -> int:
        count = ds.get_int(n) & 0xFFFF if n != NA else 0
        ds.resize(d, count)
        k = ds.dv(d)
        if _scalar(vm, elem):
            value, et = ds.get_int(elem), d + 1
            for j in range(count):  # cCmdSetVal at the element itself
                ds.set_int(et, value, ds.elem(k, j) - ds.offsets[et])
        else:
            for j in range(count):
                poly.poly_unop(ds, Op.MOV, 0, d + 1, ds.elem(k, j), elem, 0)
        return nxt
    return arrinit


def _replace(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_REPLACE: a copy of the source with the value (or an array of values, clipped)
    written at the index; an index past the end leaves the copy as it is."""
    d, s, i, v = args[:4]
    _check(vm, "REPLACE", d, s, v)
    _check(vm, "REPLACE", i, na=True)
    ds, nxt = vm.ds, pc0 + len(args) + 1

    def replace(pc: int) -> int:
        if d != s:
            poly.move(ds, d, s)
        k = ds.dv(d)
        n = ds.get_int(i) & 0xFFFFFFFF if i != NA else 0
        count = ds.dv_count[k]
        if n >= count:
            return nxt
        if ds.types[v] != TC.ARRAY:
            poly.poly_unop(ds, Op.MOV, 0, d + 1, ds.elem(k, n), v, 0)
            return nxt
        kv = ds.dv(v)
        for j in range(min(count - n, ds.dv_count[kv])):
            poly.poly_unop(ds, Op.MOV, 0, d + 1, ds.elem(k, n + j), v + 1, ds.elem(kv, j))
        return nxt
    return replace


def _subset(vm: VM, pc0: int, cc: int, args: tuple[int, ...], text: bool) -> Instr:
    """OP_ARRSUBSET and OP_STRSUBSET: an index past the end gives an empty result; the length
    is clipped; NA index = 0, NA length = the rest."""
    d, s, i, n = args[:4]
    _check(vm, "STRSUBSET" if text else "ARRSUBSET", d, s)
    _check(vm, "SUBSET", i, n, na=True)
    ds, nxt = vm.ds, pc0 + len(args) + 1

    def subset(pc: int) -> int:
        count = ds.count(s) - (1 if text else 0)
        start = ds.get_int(i) & 0xFFFFFFFF if i != NA else 0
        length = ds.get_int(n) & 0xFFFFFFFF if n != NA else (count - start) & 0xFFFF
        if text:
            if start > count:
                ds.put(d, b"\0")
                return nxt
            ds.put(d, ds.data(s)[start:start + min(length, count - start)] + b"\0")
            return nxt
        if start > count:
            ds.resize(d, 0)
            return nxt
        take = min(length, count - start)
        ds.resize(d, take)
        kd, ks = ds.dv(d), ds.dv(s)
        for j in range(take):
            poly.poly_unop(ds, Op.MOV, 0, d + 1, ds.elem(kd, j), s + 1, ds.elem(ks, start + j))
        return nxt
    return subset


def _arrbuild(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_ARRBUILD: sources of the destination's type are spliced in, others appended."""
    size, d, *srcs = args
    _check(vm, "ARRBUILD", d, *srcs)
    ds, nxt = vm.ds, pc0 + size // 2
    spliced = [ds.same_type(d, s) for s in srcs]

    def arrbuild(pc: int) -> int:
        total = sum(ds.count(s) if whole else 1 for s, whole in zip(srcs, spliced, strict=True))
        ds.resize(d, total)
        kd, j = ds.dv(d), 0
        for s, whole in zip(srcs, spliced, strict=True):
            if not whole:
                poly.poly_unop(ds, Op.MOV, 0, d + 1, ds.elem(kd, j), s, 0)
                j += 1
                continue
            ks = ds.dv(s)
            for e in range(ds.dv_count[ks]):
                poly.poly_unop(ds, Op.MOV, 0, d + 1, ds.elem(kd, j), s + 1, ds.elem(ks, e))
                j += 1
        return nxt
    return arrbuild


# -- strings ----------------------------------------------------------------------------------

def _strcat(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_STRCAT: each source without its NUL, then one NUL."""
    size, d, *srcs = args
    _check(vm, "STRCAT", d, *srcs)
    ds, nxt = vm.ds, pc0 + size // 2

    def strcat(pc: int) -> int:
        parts = []
        for s in srcs:
            if ds.types[s + 1] != TC.UBYTE:
                raise Fault(Status.ERR_ARG, "STRCAT of something that is not a string")
            parts.append(ds.data(s)[:-1])
        ds.put(d, b"".join(parts) + b"\0")
        return nxt
    return strcat


def _string_op(vm: VM, pc0: int, cc: int, args: tuple[int, ...], opcode: int) -> Instr:
    """FLATTEN, NUMTOSTRING, STRTOBYTEARR, BYTEARRTOSTR."""
    d, s = args
    _check(vm, Op(opcode).name, d, s)
    ds, nxt = vm.ds, pc0 + 3

    def run(pc: int) -> int:
        if opcode == Op.FLATTEN:
            ds.put(d, ds.flatten(s) + b"\0")
        elif opcode == Op.NUMTOSTRING:
            ds.put(d, poly.format_number(ds.get(s), ds.types[s]) + b"\0")
        elif opcode == Op.STRTOBYTEARR:
            data = ds.data(s)
            if data:  # an empty source leaves the destination as it was
                ds.put(d, data[:-1])
        else:
            ds.put(d, ds.data(s) + b"\0")
        return nxt
    return run


def _unflatten(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_UNFLATTEN: the type template is copied first; the bytes must fit it exactly."""
    d, err, s, template = args[:4]
    _check(vm, "UNFLATTEN", d, err, s, template)
    ds, nxt = vm.ds, pc0 + len(args) + 1

    def unflatten(pc: int) -> int:
        poly.move(ds, d, template)
        payload = ds.data(s)[:-1]
        if len(payload) == len(ds.flatten(template)):
            ds.unflatten(d, payload)
            ds.set_int(err, 0)
        else:
            ds.set_int(err, 1)
        return nxt
    return unflatten


NUMBER = re.compile(rb"\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


def _stringtonum(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_STRINGTONUM: sscanf %f from the offset; ``next`` is the index after the digits and at
    most one '.'; without a number the default (or 0) and next = 0."""
    d, nxt_out, s, off, default = args[:5]
    _check(vm, "STRINGTONUM", d, nxt_out, s)
    _check(vm, "STRINGTONUM", off, default, na=True)
    ds, nxt = vm.ds, pc0 + len(args) + 1

    def stringtonum(pc: int) -> int:
        text = ds.text(s)
        start = ds.get_int(off) & 0xFFFFFFFF if off != NA else 0
        found = NUMBER.match(text, start) if start <= len(text) else None
        if found:
            value = f32(float(found.group(0)))
            j = start
            while j < len(text) and not 48 <= text[j] <= 57:
                j += 1
            dot = False
            while j < len(text) and (48 <= text[j] <= 57 or (text[j] == 46 and not dot)):
                dot = dot or text[j] == 46
                j += 1
        else:  # the default as the ULONG its getter returns
            value, j = float(ds.get_int(default) & 0xFFFFFFFF if default != NA else 0), 0
        ds.set_float(d, value)
        ds.set_int(nxt_out, j)
        return nxt
    return stringtonum


# -- clumps, mutexes, time -----------------------------------------------------------------

def _mutex(vm: VM, op: int, m: int, nxt: int) -> Instr:
    """ACQUIRE / RELEASE (`cCmdAcquireMutex`, `cCmdReleaseMutex`)."""
    _check(vm, op.name if isinstance(op, Op) else "mutex", m)
    if vm.ds.types[m] != TC.MUTEX:
        raise Fault(Status.ERR_INSTR, f"{Op(op).name} of dataspace entry {m}, not a mutex")
    if op == Op.ACQUIRE:
        def acquire(pc: int) -> int:
            if vm.acquire(m):
                return nxt
            vm.next_pc = nxt
            return SUSPEND
        return acquire

    def release(pc: int) -> int:
        vm.release(m)
        return nxt
    return release


def _subcall(vm: VM, callee: int, ret: int, nxt: int) -> Instr:
    """SUBCALL: the caller's ID goes into the return variable, the caller leaves the RunQ and
    the subroutine joins its tail."""
    _check(vm, "SUBCALL", ret)
    at = vm.ds.offsets[ret]

    def subcall(pc: int) -> int:
        caller = vm.runq[0]
        vm.enqueue(callee)
        vm.ds.mem[at] = caller
        vm.runq.popleft()
        vm.next_pc = nxt
        return SUSPEND
    return subcall


def _unop1(vm: VM, pc0: int, cc: int, args: tuple[int, ...], opcode: int) -> Instr:
    """The one-argument instructions (`cCmdInterpUnop1`)."""
    a, nxt = args[0], pc0 + 2
    ds = vm.ds
    if opcode == Op.JMP:
        return _jmp(vm, pc0, cc, args)
    if opcode in (Op.ACQUIRE, Op.RELEASE):
        return _mutex(vm, Op(opcode), a, nxt)
    if opcode == Op.SUBRET:
        _check(vm, "SUBRET", a)

        def subret(pc: int) -> int:
            vm.runq.popleft()
            vm.enqueue(ds.mem[ds.offsets[a]])
            return DONE
        return subret
    if opcode == Op.FINCLUMPIMMED:
        def exit_to(pc: int) -> int:
            vm.runq.popleft()
            vm.schedule(a)
            return DONE
        return exit_to
    if opcode == Op.GETTICK:
        _check(vm, "GETTICK", a)

        def gettick(pc: int) -> int:
            ds.set_int(a, vm.tick & 0xFFFFFFFF)
            return nxt
        return gettick
    _check(vm, "STOP", a, na=True)  # OP_STOP: unwired or non-zero ends the program

    def stop(pc: int) -> int:
        return STOP if a == NA or ds.get_int(a) & 0xFFFFFFFF else nxt
    return stop


def _finclump(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_FINCLUMP: leave the RunQ, satisfy dependents begin..end (-1, -1: none)."""
    begin, end = _s16(args[0]), _s16(args[1])

    def finclump(pc: int) -> int:
        c = vm.runq.popleft()
        if begin >= 0 and end >= 0:
            for target in vm.dependents[c][begin:end + 1]:
                vm.schedule(target)
        return DONE
    return finclump


def _wait(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_WAIT: 0 or unwired yields; otherwise the clump rests until Tick + ms."""
    d, ms = args
    _check(vm, "WAIT", d, ms, na=True)
    ds, nxt = vm.ds, pc0 + 3

    def wait(pc: int) -> int:
        n = ds.get_int(ms) & 0xFFFFFFFF if ms != NA else 0
        if d != NA:
            ds.set_int(d, vm.tick & 0xFFFFFFFF)
        vm.next_pc = nxt
        if n == 0:
            return ROTATE
        vm.sleep(vm.tick + n)
        return SUSPEND
    return wait


def _syscall(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_SYSCALL: the cluster's top-level members are the arguments (at most 16)."""
    number, cluster = args
    _check(vm, "SYSCALL", cluster)
    if number >= len(syscalls.WRAPPERS):
        raise Fault(Status.ERR_INSTR, f"syscall {number} does not exist in firmware 1.29 "
                                      "(IDs 0-47; higher ones are enhanced-firmware calls)")
    members = vm.ds.members(cluster) if vm.ds.types[cluster] == TC.CLUSTER else []
    if len(members) > 16:
        raise Fault(Status.ERR_INSTR, f"syscall {number} with {len(members)} arguments")
    wrapper, nxt = syscalls.WRAPPERS[number], pc0 + 3
    if wrapper is None:
        raise Fault(Status.ERR_INSTR, f"syscall {number} ({syscalls.name(number)}) is not "
                                      "simulated")
    argv = syscalls.Args(vm, members)

    def syscall(pc: int) -> int:
        status = wrapper(vm, argv)
        if status is not None and status < 0:
            raise Fault(status, f"syscall {syscalls.name(number)} failed")
        return nxt
    return syscall


def _subcall_long(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    return _subcall(vm, args[0], args[1], pc0 + 3)


def _mov_long(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    return _move(vm, args[0], args[1], pc0 + 3)


# -- input and output -------------------------------------------------------------------------

def _io(vm: VM, pc0: int, cc: int, args: tuple[int, ...], opcode: int) -> Instr:
    """GETIN, SETIN, GETOUT (`cCmdIOGetSet`); SETOUT at this size does nothing."""
    x, port, field = args
    nxt = pc0 + 4
    if opcode == Op.SETOUT:
        return lambda pc: nxt
    _check(vm, Op(opcode).name, x, port)
    ds, io = vm.ds, iomap.IO(vm.brick)
    if opcode == Op.GETOUT:
        def getout(pc: int) -> int:
            ds.set_int(x, io.get(iomap.getout_word(ds.get_int(port), field)))
            return nxt
        return getout
    if opcode == Op.GETIN:
        def getin(pc: int) -> int:
            ds.set_int(x, io.get(iomap.getin_word(ds.get_int(port), field)))
            return nxt
        return getin

    def setin(pc: int) -> int:
        io.set(iomap.getin_word(ds.get_int(port), field), ds.get_int(x))
        return nxt
    return setin


def _setout(vm: VM, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_SETOUT (`cCmdExecuteSetOut`): a port or a byte array of ports, then (field, source)
    pairs applied in order; ports 3 and up are skipped; a field past the table is ERR_INSTR."""
    size, port, *rest = args
    pairs = [(_s16(f), s) for f, s in zip(rest[0::2], rest[1::2], strict=False)]
    _check(vm, "SETOUT", port, *(s for _, s in pairs))
    ds, io, nxt = vm.ds, iomap.IO(vm.brick), pc0 + size // 2

    def setout(pc: int) -> int:
        if ds.types[port] == TC.ARRAY:
            k = ds.dv(port)
            ports = [ds.get_int(port + 1, ds.elem(k, j)) for j in range(ds.dv_count[k])]
        else:
            ports = [ds.get_int(port)]
        for p in ports:
            p &= 0xFFFFFFFF
            if p >= 3:
                continue
            for field, src in pairs:
                index = (p * 15 + field) & 0xFFFFFFFF
                if index >= 45:
                    raise Fault(Status.ERR_INSTR, f"SETOUT of output field {field}")
                io.set_output(index // 15, index % 15, ds.get_int(src))
        return nxt
    return setout


class Random:
    """`cCmdWrapRandomNumber`: signed 16-bit values, reseeded from the tick every 22 calls."""

    def __init__(self) -> None:
        self.count, self.rng = 0, random.Random()

    def next(self, tick: int) -> int:
        if self.count == 0:
            self.rng.seed(tick)
        self.count = 0 if self.count > 20 else self.count + 1
        return self.rng.randint(-32768, 32767)


def _f(fn: Callable[..., Instr], opcode: int) -> Callable[..., Instr]:
    return lambda vm, pc, cc, args: fn(vm, pc, cc, args, opcode)


FACTORIES: dict[tuple[int, int], Callable[[VM, int, int, tuple[int, ...]], Instr]] = {
    **{(UNOP1, op): _f(_unop1, op) for op in DISPATCH[UNOP1]},
    **{(UNOP2, op): _f(_unop, op) for op in (Op.NEG, Op.NOT, Op.TST, Op.SQRT, Op.ABS)},
    (UNOP2, Op.MOV): _mov_long, (UNOP2, Op.SET): _set, (UNOP2, Op.BRTST): _brtst,
    (UNOP2, Op.FINCLUMP): _finclump, (UNOP2, Op.SUBCALL): _subcall_long,
    (UNOP2, Op.ARRSIZE): _arrsize, (UNOP2, Op.SYSCALL): _syscall, (UNOP2, Op.WAIT): _wait,
    **{(UNOP2, op): _f(_string_op, op) for op in (Op.FLATTEN, Op.NUMTOSTRING, Op.STRTOBYTEARR,
                                                  Op.BYTEARRTOSTR)},
    **{(BINOP, op): _f(_binop, op) for op in range(Op.XOR + 1)},
    **{(BINOP, op): _f(_io, op) for op in (Op.SETIN, Op.SETOUT, Op.GETIN, Op.GETOUT)},
    (BINOP, Op.CMP): _cmp, (BINOP, Op.BRCMP): _brcmp, (BINOP, Op.INDEX): _index,
    (BINOP, Op.ARRINIT): _arrinit,
    (OTHER, Op.REPLACE): _replace, (OTHER, Op.ARRSUBSET): _f(_subset, False),
    (OTHER, Op.STRSUBSET): _f(_subset, True), (OTHER, Op.SETOUT): _setout,
    (OTHER, Op.ARRBUILD): _arrbuild, (OTHER, Op.STRCAT): _strcat,
    (OTHER, Op.UNFLATTEN): _unflatten, (OTHER, Op.STRINGTONUM): _stringtonum,
}
