"""Instruction decoding: each instruction of the code space becomes a Python closure once.

Encoding (c_cmd.h macros, `cCmdInterpFromClump`): bits 15-12 of the first word
are the size in bytes (0xE: variable, the size is the second word); bit 11 marks
a short instruction (bits 10-8 pick MOV, ACQUIRE, RELEASE or SUBCALL, bits 7-0
are a signed argument); otherwise bits 10-8 are the comparison code and bits
7-0 the opcode. Arguments are dataspace entry IDs unless an opcode takes an
immediate; 0xFFFF (NA) means "unwired". Branch offsets count words from the
branch instruction.

Each instruction becomes a closure (see `instr`); scalars in the static dataspace
get fast paths, everything else goes through `poly` and `memory` like c_cmd.c.
Array and string instructions are in `arrays`, clumps, time, syscalls and IO in
`control`; ``FACTORIES`` maps (size class, opcode) to the factory of each.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from . import arrays, control, poly
from .errors import Fault, Status
from .instr import NA, Instr, check, is_scalar, s16
from .memory import AGGREGATES, MASKS, STORE, STRUCTS
from .ops import (
    BINOP,
    DISPATCH,
    EQ,
    GTEQ,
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
    from .machine import Machine


def scalar_hints(vm: Machine) -> list[bool]:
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


def decode(vm: Machine, pc: int) -> Instr:
    """The closure for the instruction at ``pc`` (cached in ``vm.code``)."""
    words = vm.image.code
    w = words[pc]
    if w & 0x0800:
        arg = (w & 0xFF) - 0x100 if w & 0x80 else w & 0xFF
        op = _short(vm, pc, (w >> 8) & 7, arg)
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


# -- short instructions ------------------------------------------------------------------

def _short(vm: Machine, pc: int, code: int, arg: int) -> Instr:
    """`cCmdInterpShortMove` … `cCmdInterpShortSubCall`: arguments relative to word 1."""
    words = vm.image.code
    if code >= len(SHORT_OPS):
        raise Fault(Status.ERR_INSTR, f"short instruction {code} does not exist")
    op = SHORT_OPS[code]
    if op in (Op.ACQUIRE, Op.RELEASE):
        return control.mutex(vm, op, arg & 0xFFFF, pc + 1)
    if pc + 1 >= len(words):
        raise Fault(Status.ERR_INSTR, "a short instruction is cut off")
    w1 = words[pc + 1]
    target = (arg + s16(w1)) & 0xFFFF
    if op == Op.MOV:
        return _move(vm, target, w1, pc + 2)
    return control.subcall(vm, target & 0xFF, w1, pc + 2)  # a CLUMP_ID is a byte


# -- moves and arithmetic ---------------------------------------------------------------

def _move(vm: Machine, d: int, s: int, nxt: int) -> Instr:
    """`cCmdMove`."""
    check(vm, "MOV", d, s)
    ds = vm.ds
    mem, td, ts = ds.mem, ds.types[d], ds.types[s]
    od, os_ = ds.offsets[d], ds.offsets[s]
    if is_scalar(vm, d) and is_scalar(vm, s):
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


def _set(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_SET: the immediate, zero-extended, through the destination's integer setter."""
    d, imm = args
    check(vm, "SET", d)
    ds, nxt = vm.ds, pc0 + 3
    if not is_scalar(vm, d):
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


def _binop(vm: Machine, pc0: int, cc: int, args: tuple[int, ...], opcode: int) -> Instr:
    """ADD … XOR (`cCmdInterpPolyBinop`)."""
    d, a, b = args
    check(vm, Op(opcode).name, d, a, b)
    ds, nxt = vm.ds, pc0 + 4
    if all(is_scalar(vm, x) for x in (d, a, b)):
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


def _unop(vm: Machine, pc0: int, cc: int, args: tuple[int, ...], opcode: int) -> Instr:
    """NEG, NOT, TST, SQRT, ABS (`cCmdInterpPolyUnop2`; NOT via `cCmdInterpScalarUnop2` in
    scalar clumps, which reads a float rounded)."""
    d, s = args
    check(vm, Op(opcode).name, d, s)
    ds, nxt = vm.ds, pc0 + 3
    clump = _clump_of(vm, pc0)
    if opcode == Op.NOT and vm.scalar_unop[clump] and ds.types[s] not in AGGREGATES \
            and ds.types[d] not in AGGREGATES:
        def scalar_not(pc: int) -> int:
            ds.set_int(d, int(ds.get_int(s) & 0xFFFFFFFF == 0))
            return nxt
        return scalar_not

    if is_scalar(vm, d) and is_scalar(vm, s):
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


def _clump_of(vm: Machine, pc: int) -> int:
    for c, (start, end) in enumerate(zip(vm.start_pc, vm.end_pc, strict=True)):
        if start <= pc <= end:
            return c
    return 0


# -- comparisons and branches -------------------------------------------------------------

def _cmp(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_CMP: scalars, strings and aggregates into a boolean, or element-wise."""
    d, a, b = args
    check(vm, "CMP", d, a, b)
    ds, nxt, types = vm.ds, pc0 + 4, vm.ds.types
    if is_scalar(vm, a) and is_scalar(vm, b) and is_scalar(vm, d):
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


def _brcmp(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_BRCMP: integer getters (a float is rounded), aggregates compared as by CMP."""
    off, a, b = args
    check(vm, "BRCMP", a, b)
    ds, nxt, jump = vm.ds, pc0 + 4, pc0 + s16(off)
    if is_scalar(vm, a) and is_scalar(vm, b):
        mem, types = ds.mem, ds.types
        ga, gb = STRUCTS[types[a]].unpack_from, STRUCTS[types[b]].unpack_from
        oa, ob, ta, tb = ds.offsets[a], ds.offsets[b], types[a], types[b]

        def fast(pc: int) -> int:
            return jump if poly.compare(cc, ga(mem, oa)[0], gb(mem, ob)[0], ta, tb) else nxt
        return fast

    def general(pc: int) -> int:
        return jump if poly.compare_aggregates(ds, cc, a, 0, b, 0) else nxt
    return general


def _brtst(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_BRTST: the value, read signed, against 0; NA compares 0 with 0."""
    off, s = args
    nxt, jump = pc0 + 3, pc0 + s16(off)
    if s == NA:
        taken = jump if cc in (EQ, LTEQ, GTEQ) else nxt
        return lambda pc: taken
    check(vm, "BRTST", s)
    ds = vm.ds
    if is_scalar(vm, s):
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


def _jmp(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    target = pc0 + s16(args[0])
    return lambda pc: target


def _mov_long(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    return _move(vm, args[0], args[1], pc0 + 3)


def _f(fn: Callable[..., Instr], opcode: int) -> Callable[..., Instr]:
    return lambda vm, pc, cc, args: fn(vm, pc, cc, args, opcode)


FACTORIES: dict[tuple[int, int], Callable[[Machine, int, int, tuple[int, ...]], Instr]] = {
    **{(UNOP1, op): _f(control.unop1, op) for op in DISPATCH[UNOP1]},
    **{(UNOP2, op): _f(_unop, op) for op in (Op.NEG, Op.NOT, Op.TST, Op.SQRT, Op.ABS)},
    (UNOP2, Op.MOV): _mov_long, (UNOP2, Op.SET): _set, (UNOP2, Op.BRTST): _brtst,
    (UNOP2, Op.FINCLUMP): control.finclump, (UNOP2, Op.SUBCALL): control.subcall_long,
    (UNOP2, Op.ARRSIZE): arrays.arrsize, (UNOP2, Op.SYSCALL): control.syscall,
    (UNOP2, Op.WAIT): control.wait,
    **{(UNOP2, op): _f(arrays.string_op, op)
       for op in (Op.FLATTEN, Op.NUMTOSTRING, Op.STRTOBYTEARR, Op.BYTEARRTOSTR)},
    **{(BINOP, op): _f(_binop, op) for op in range(Op.XOR + 1)},
    **{(BINOP, op): _f(control.io, op) for op in (Op.SETIN, Op.SETOUT, Op.GETIN, Op.GETOUT)},
    (BINOP, Op.CMP): _cmp, (BINOP, Op.BRCMP): _brcmp, (BINOP, Op.INDEX): arrays.index,
    (BINOP, Op.ARRINIT): arrays.arrinit,
    (OTHER, Op.REPLACE): arrays.replace, (OTHER, Op.ARRSUBSET): _f(arrays.subset, False),
    (OTHER, Op.STRSUBSET): _f(arrays.subset, True), (OTHER, Op.SETOUT): control.setout,
    (OTHER, Op.ARRBUILD): arrays.arrbuild, (OTHER, Op.STRCAT): arrays.strcat,
    (OTHER, Op.UNFLATTEN): arrays.unflatten, (OTHER, Op.STRINGTONUM): arrays.stringtonum,
}
