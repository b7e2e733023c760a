"""Polymorphic arithmetic, comparison and conversion (c_cmd.c `cCmdInterpPolyUnop2`,
`cCmdInterpPolyBinop`, `cCmdBinop`, `cCmdBinopFlt`, `cCmdUnop2`, `cCmdUnop2Flt`,
`cCmdCompare`, `cCmdCompareAggregates`, `cCmdMove`).

Integers are computed as the firmware's 32-bit ULONG arithmetic and truncated
by the destination's setter; if any operand is a float, the float path runs
(single precision) and an integer destination takes the value truncated.
Aggregates go element by element: the destination array takes the source's
length (the shorter of two), a scalar source is used for every element.
"""

from __future__ import annotations

import math
import operator

from .errors import Fault, Status
from .memory import AGGREGATES, Dataspace, f32, to_int
from .ops import EQ, GTEQ, LAST_INT, LTEQ, NEQ, TC, Op

M32 = 0xFFFFFFFF
SIGNED = (TC.SBYTE, TC.SWORD, TC.SLONG)
TESTS = (operator.lt, operator.gt, operator.le, operator.ge, operator.eq, operator.ne)  # LT..NEQ


def _s32(v: int) -> int:
    v &= M32
    return v - 0x100000000 if v & 0x80000000 else v


def compare(cc: int, a: int, b: int, ta: int, tb: int) -> int:
    """`cCmdCompare`: unsigned if either type code is odd (UBYTE, UWORD, ULONG), else signed."""
    if ta & 1 or tb & 1:
        return int(cc < 6 and TESTS[cc](a & M32, b & M32))
    return int(cc < 6 and TESTS[cc](_s32(a), _s32(b)))


def compare_float(cc: int, a: float, b: float) -> int:
    """`cCmdCompareFlt` (codes 6 and 7 are never true)."""
    return int(cc < 6 and TESTS[cc](a, b))


def _cdiv(a: int, b: int) -> int:
    """C division: the quotient truncates toward zero."""
    q = abs(a) // abs(b)
    return q if (a < 0) == (b < 0) else -q


def binop(op: int, cc: int, a: int, b: int, ta: int, tb: int) -> int:
    """`cCmdBinop` on integer operands as their getters read them (x/0 = 0, x%0 = x)."""
    if op == Op.ADD:
        return a + b
    if op == Op.SUB:
        return a - b
    if op == Op.MUL:
        return a * b
    if op in (Op.DIV, Op.MOD):
        if b & M32 == 0:
            return 0 if op == Op.DIV else a
        if ta in SIGNED and tb in SIGNED:  # mixed pairs divide unsigned, as C converts them
            a, b = _s32(a), _s32(b)
        else:
            a, b = a & M32, b & M32
        q = _cdiv(a, b)
        return q if op == Op.DIV else a - b * q
    if op == Op.AND:
        return a & b
    if op == Op.OR:
        return a | b
    if op == Op.XOR:
        return a ^ b
    if op == Op.CMP:
        return compare(cc, a, b, ta, tb)
    return 0  # cCmdBinop's default (NEG sent to the binop interpreter)


def binop_float(op: int, cc: int, a: float, b: float) -> float:
    """`cCmdBinopFlt` in single precision (x/0 = 0, x%0 = x; logic through SLONG)."""
    if op == Op.ADD:
        return f32(a + b)
    if op == Op.SUB:
        return f32(a - b)
    if op == Op.MUL:
        return f32(a * b)
    if op == Op.DIV:
        return 0.0 if b == 0 else f32(a / b)
    if op == Op.MOD:
        if b == 0:
            return a
        x, y = _s32(to_int(a)), _s32(to_int(b))
        return float(x - y * _cdiv(x, y)) if y else 0.0
    if op in (Op.AND, Op.OR, Op.XOR):
        x, y = _s32(to_int(a)), _s32(to_int(b))
        return f32(float(_s32(x & y if op == Op.AND else x | y if op == Op.OR else x ^ y)))
    if op == Op.CMP:
        return float(compare_float(cc, a, b))
    return 0.0


def unop(op: int, cc: int, a: int, ta: int) -> int:
    """`cCmdUnop2` (NOT is logical; SQRT has no integer case and gives 0)."""
    if op == Op.MOV:
        return a
    if op == Op.NEG:
        return -a
    if op == Op.NOT:
        return int(a & M32 == 0)
    if op == Op.TST:
        return compare(cc, a, 0, ta, ta)
    if op == Op.ABS:
        return abs(_s32(a))
    return 0


def unop_float(op: int, cc: int, a: float) -> float:
    """`cCmdUnop2Flt`."""
    if op == Op.MOV:
        return a
    if op == Op.NEG:
        return -a
    if op == Op.NOT:
        return float(a == 0)
    if op == Op.TST:
        return float(compare_float(cc, a, 0.0))
    if op == Op.ABS:
        return abs(a)
    if op == Op.SQRT:
        return f32(math.sqrt(a)) if a >= 0 else math.nan
    return 0.0


def poly_unop(ds: Dataspace, op: int, cc: int, d: int, do: int, s: int, so: int) -> None:
    """`cCmdInterpPolyUnop2`: MOV, NEG, NOT, TST, SQRT, ABS on scalars or aggregates."""
    types = ds.types
    t1, t2 = types[d], types[s]
    if t2 not in AGGREGATES:
        if t1 in AGGREGATES:
            return  # the setters of arrays and clusters are cCmdSetError: nothing is written
        if t1 == TC.FLOAT or t2 == TC.FLOAT:
            ds.set_float(d, unop_float(op, cc, f32(ds.get_float(s, so))), do)
        else:
            ds.set_int(d, unop(op, cc, ds.get_int(s, so), t2), do)
        return
    if t1 == TC.ARRAY and t2 == TC.ARRAY and types[d + 1] == types[s + 1] \
            and 0 < types[d + 1] <= LAST_INT:
        ds.copy_array(d, do, s, so)  # the integer-array fast path copies, whatever the opcode
        return
    if t2 == TC.ARRAY:
        k2 = ds.dv(s, so)
        count, so, step2 = ds.dv_count[k2], ds.dv_off[k2], ds.dv_size[k2]
    else:
        count, step2 = ds.offsets[s], 0
    if t1 == TC.ARRAY:
        if t2 != TC.ARRAY:
            raise Fault(Status.ERR_ARG, "an array destination needs an array source")
        ds.resize(d, count, do)
        if count == 0:
            return
        k1 = ds.dv(d, do)
        do, step1, advance = ds.dv_off[k1], ds.dv_size[k1], False
    elif t1 == TC.CLUSTER:
        count, step1, advance = ds.offsets[d], 0, True
    else:
        raise Fault(Status.ERR_ARG, "an aggregate cannot be stored into a scalar")
    d, s = d + 1, s + 1
    for _ in range(count):
        poly_unop(ds, op, cc, d, do, s, so)
        if t1 == TC.ARRAY:
            do += step1
        elif advance:
            d = ds.next_id(d)
        if t2 == TC.ARRAY:
            so += step2
        elif advance:
            s = ds.next_id(s)


def poly_binop(ds: Dataspace, op: int, cc: int, d: int, do: int, a: int, ao: int, b: int,
               bo: int) -> None:
    """`cCmdInterpPolyBinop`: arithmetic, logic and element-wise CMP."""
    types = ds.types
    t1, t2, t3 = types[d], types[a], types[b]
    if t2 not in AGGREGATES and t3 not in AGGREGATES:
        if t1 in AGGREGATES:
            return  # cCmdSetError, as in poly_unop
        if TC.FLOAT in (t1, t2, t3):
            ds.set_float(d, binop_float(op, cc, f32(ds.get_float(a, ao)),
                                        f32(ds.get_float(b, bo))), do)
        else:
            ds.set_int(d, binop(op, cc, ds.get_int(a, ao), ds.get_int(b, bo), t2, t3), do)
        return
    counts, steps = [], []
    for x, xo, t in ((a, ao, t2), (b, bo, t3)):
        if t == TC.ARRAY:
            k = ds.dv(x, xo)
            counts.append(ds.dv_count[k])
            steps.append((ds.dv_off[k], ds.dv_size[k]))
        else:
            counts.append(ds.offsets[x] if t == TC.CLUSTER else None)
            steps.append((xo, 0))
    (ao, sa), (bo, sb) = steps
    if t1 == TC.ARRAY:
        arrays = [c for c, t in zip(counts, (t2, t3), strict=True) if t == TC.ARRAY]
        if not arrays:
            raise Fault(Status.ERR_ARG, "an array result needs an array operand")
        count = min(arrays)
        ds.resize(d, count, do)
        k1 = ds.dv(d, do)
        do, s1, advance = ds.dv_off[k1], ds.dv_size[k1], False
    elif t1 == TC.CLUSTER:
        count, s1, advance = ds.offsets[d], 0, True
    else:
        raise Fault(Status.ERR_ARG, "an aggregate result cannot be stored into a scalar")
    d = d + 1
    a = a + 1 if t2 in AGGREGATES else a
    b = b + 1 if t3 in AGGREGATES else b
    for _ in range(count):
        poly_binop(ds, op, cc, d, do, a, ao, b, bo)
        if t1 == TC.ARRAY:
            do += s1
        elif advance:
            d = ds.next_id(d)
        if t2 == TC.ARRAY:
            ao += sa
        elif t2 == TC.CLUSTER and advance:
            a = ds.next_id(a)
        if t3 == TC.ARRAY:
            bo += sb
        elif t3 == TC.CLUSTER and advance:
            b = ds.next_id(b)


def compare_aggregates(ds: Dataspace, cc: int, a: int, ao: int, b: int, bo: int) -> int:
    """`cCmdCompareAggregates`: the first unequal element decides, then the lengths."""
    found = _compare(ds, cc, a, ao, b, bo)
    return found if found is not None else int(cc in (EQ, GTEQ, LTEQ))


def _compare(ds: Dataspace, cc: int, a: int, ao: int, b: int, bo: int) -> int | None:
    ta, tb = ds.types[a], ds.types[b]
    if ta in AGGREGATES and ta != tb:
        raise Fault(Status.ERR_ARG, "compared aggregates are of different kinds")
    if ta not in AGGREGATES:
        x, y = ds.get_int(a, ao), ds.get_int(b, bo)  # integer getters: floats round
        return compare(cc, x, y, ta, tb) if compare(NEQ, x, y, ta, tb) else None
    if ta == TC.ARRAY:
        ka, kb = ds.dv(a, ao), ds.dv(b, bo)
        na, nb = ds.dv_count[ka], ds.dv_count[kb]
        ao, bo = ds.dv_off[ka], ds.dv_off[kb]
    else:
        na, nb = ds.offsets[a], ds.offsets[b]
    if na != nb and cc in (EQ, NEQ):
        return int(cc == NEQ)
    a, b = a + 1, b + 1
    for _ in range(min(na, nb)):
        found = _compare(ds, cc, a, ao, b, bo)
        if found is not None:
            return found
        if ta == TC.ARRAY:
            ao, bo = ao + ds.dv_size[ka], bo + ds.dv_size[kb]
        else:
            a, b = ds.next_id(a), ds.next_id(b)
    return compare(cc, na, nb, TC.UWORD, TC.UWORD) if na != nb else None


def move(ds: Dataspace, d: int, s: int) -> None:
    """`cCmdMove`: a converting copy of whole entries (arrays are resized)."""
    t1, t2 = ds.types[d], ds.types[s]
    if 0 < t1 <= LAST_INT and 0 < t2 <= LAST_INT:
        ds.set_int(d, ds.get_int(s))
    elif t1 == TC.FLOAT and t2 == TC.FLOAT:
        ds.set_float(d, ds.get_float(s))
    else:
        poly_unop(ds, Op.MOV, 0, d, 0, s, 0)


def format_number(value: int | float, tc: int) -> bytes:
    """NUMTOSTRING (c_cmd.c cCmdInterpUnop2): %d / %u, and floats as %.2f without trailing
    zeros (%.1f, %.0f), or %.6g beyond what fits the display."""
    if tc == TC.FLOAT:
        x = float(value)
        if x > 9999999999999.99 or x < -999999999999.99:
            return f"{x:.6g}".encode()
        text = f"{x:.2f}"
        if text.endswith("00"):
            text = f"{x:.0f}"
        elif text.endswith("0"):
            text = f"{x:.1f}"
        return text.encode()
    return str(_s32(value) if tc in SIGNED else int(value) & M32).encode()

