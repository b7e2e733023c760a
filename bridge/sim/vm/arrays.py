"""Array and string instructions (c_cmd.c `cCmdInterpBinop`, `cCmdInterpUnop2`,
`cCmdInterpOther`): INDEX, ARRSIZE, ARRINIT, REPLACE, ARRSUBSET, ARRBUILD, STRCAT,
STRSUBSET, FLATTEN, UNFLATTEN, NUMTOSTRING, STRINGTONUM, STRTOBYTEARR, BYTEARRTOSTR."""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

from . import poly
from .errors import Fault, Status
from .instr import NA, Instr, check, is_scalar
from .memory import STRUCTS, f32
from .ops import TC, Op

if TYPE_CHECKING:
    from .machine import Machine


def index(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_INDEX: an index at or past the end is ERR_ARG, which ends the program."""
    d, arr, i = args
    check(vm, "INDEX", d, arr)
    check(vm, "INDEX", i, na=True)
    ds, nxt = vm.ds, pc0 + 4
    if ds.types[arr] != TC.ARRAY:
        raise Fault(Status.ERR_INSTR, f"INDEX of dataspace entry {arr}, which is not an array")
    elem = arr + 1
    fast = is_scalar(vm, d) and ds.types[elem] == ds.types[d] and ds.offsets[elem] == 0
    od, size = ds.offsets[d], STRUCTS[ds.types[d]].size if fast else 0

    def run(pc: int) -> int:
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
    return run


def arrsize(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    d, arr = args
    check(vm, "ARRSIZE", d, arr)
    ds, nxt = vm.ds, pc0 + 3

    def run(pc: int) -> int:
        ds.set_int(d, ds.count(arr))
        return nxt
    return run


def arrinit(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_ARRINIT: ``n`` copies of an element."""
    d, elem, n = args
    check(vm, "ARRINIT", d, elem)
    check(vm, "ARRINIT", n, na=True)
    ds, nxt = vm.ds, pc0 + 4

    def run(pc: int) -> int:
        count = ds.get_int(n) & 0xFFFF if n != NA else 0
        ds.resize(d, count)
        k = ds.dv(d)
        if is_scalar(vm, elem):
            value, et = ds.get_int(elem), d + 1
            for j in range(count):  # cCmdSetVal at the element itself
                ds.set_int(et, value, ds.elem(k, j) - ds.offsets[et])
        else:
            for j in range(count):
                poly.poly_unop(ds, Op.MOV, 0, d + 1, ds.elem(k, j), elem, 0)
        return nxt
    return run


def replace(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_REPLACE: a copy of the source with the value (or an array of values, clipped)
    written at the index; an index past the end leaves the copy as it is."""
    d, s, i, v = args[:4]
    check(vm, "REPLACE", d, s, v)
    check(vm, "REPLACE", i, na=True)
    ds, nxt = vm.ds, pc0 + len(args) + 1

    def run(pc: int) -> int:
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
    return run


def subset(vm: Machine, pc0: int, cc: int, args: tuple[int, ...], text: bool) -> Instr:
    """OP_ARRSUBSET and OP_STRSUBSET: an index past the end gives an empty result; the length
    is clipped; NA index = 0, NA length = the rest."""
    d, s, i, n = args[:4]
    check(vm, "STRSUBSET" if text else "ARRSUBSET", d, s)
    check(vm, "SUBSET", i, n, na=True)
    ds, nxt = vm.ds, pc0 + len(args) + 1

    def run(pc: int) -> int:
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
    return run


def arrbuild(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_ARRBUILD: sources of the destination's type are spliced in, others appended."""
    size, d, *srcs = args
    check(vm, "ARRBUILD", d, *srcs)
    ds, nxt = vm.ds, pc0 + size // 2
    spliced = [ds.same_type(d, s) for s in srcs]

    def run(pc: int) -> int:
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
    return run


# -- strings ----------------------------------------------------------------------------------

def strcat(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_STRCAT: each source without its NUL, then one NUL."""
    size, d, *srcs = args
    check(vm, "STRCAT", d, *srcs)
    ds, nxt = vm.ds, pc0 + size // 2

    def run(pc: int) -> int:
        parts = []
        for s in srcs:
            if ds.types[s + 1] != TC.UBYTE:
                raise Fault(Status.ERR_ARG, "STRCAT of something that is not a string")
            parts.append(ds.data(s)[:-1])
        ds.put(d, b"".join(parts) + b"\0")
        return nxt
    return run


def string_op(vm: Machine, pc0: int, cc: int, args: tuple[int, ...], opcode: int) -> Instr:
    """FLATTEN, NUMTOSTRING, STRTOBYTEARR, BYTEARRTOSTR."""
    d, s = args
    check(vm, Op(opcode).name, d, s)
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


def unflatten(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_UNFLATTEN: the type template is copied first; the bytes must fit it exactly."""
    d, err, s, template = args[:4]
    check(vm, "UNFLATTEN", d, err, s, template)
    ds, nxt = vm.ds, pc0 + len(args) + 1

    def run(pc: int) -> int:
        poly.move(ds, d, template)
        payload = ds.data(s)[:-1]
        if len(payload) == len(ds.flatten(template)):
            ds.unflatten(d, payload)
            ds.set_int(err, 0)
        else:
            ds.set_int(err, 1)
        return nxt
    return run


NUMBER = re.compile(rb"\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


def stringtonum(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_STRINGTONUM: sscanf %f from the offset; ``next`` is the index after the digits and at
    most one '.'; without a number the default (or 0) and next = 0."""
    d, nxt_out, s, off, default = args[:5]
    check(vm, "STRINGTONUM", d, nxt_out, s)
    check(vm, "STRINGTONUM", off, default, na=True)
    ds, nxt = vm.ds, pc0 + len(args) + 1

    def run(pc: int) -> int:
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
    return run
