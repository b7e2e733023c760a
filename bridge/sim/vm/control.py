"""Clumps, mutexes, time, syscalls and the IO fields (c_cmd.c `cCmdInterpUnop1`,
`cCmdInterpUnop2`, `cCmdIOGetSet`, `cCmdExecuteSetOut`, `cCmdInterpShortSubCall`)."""

from __future__ import annotations

import random
from typing import TYPE_CHECKING

from . import iomap, syscalls
from .errors import Fault, Status
from .instr import DONE, NA, ROTATE, STOP, SUSPEND, Instr, check, s16
from .ops import TC, Op

if TYPE_CHECKING:
    from .machine import Machine


def mutex(vm: Machine, op: int, m: int, nxt: int) -> Instr:
    """ACQUIRE / RELEASE (`cCmdAcquireMutex`, `cCmdReleaseMutex`)."""
    check(vm, Op(op).name, m)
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


def subcall(vm: Machine, callee: int, ret: int, nxt: int) -> Instr:
    """SUBCALL: the caller's ID goes into the return variable, the caller leaves the RunQ and
    the subroutine joins its tail."""
    check(vm, "SUBCALL", ret)
    at = vm.ds.offsets[ret]

    def run(pc: int) -> int:
        caller = vm.runq[0]
        vm.enqueue(callee)
        vm.ds.mem[at] = caller
        vm.runq.popleft()
        vm.next_pc = nxt
        return SUSPEND
    return run


def unop1(vm: Machine, pc0: int, cc: int, args: tuple[int, ...], opcode: int) -> Instr:
    """The one-argument instructions (`cCmdInterpUnop1`)."""
    a, nxt = args[0], pc0 + 2
    ds = vm.ds
    if opcode == Op.JMP:
        target = pc0 + s16(a)
        return lambda pc: target
    if opcode in (Op.ACQUIRE, Op.RELEASE):
        return mutex(vm, Op(opcode), a, nxt)
    if opcode == Op.SUBRET:
        check(vm, "SUBRET", a)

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
        check(vm, "GETTICK", a)

        def gettick(pc: int) -> int:
            ds.set_int(a, vm.tick & 0xFFFFFFFF)
            return nxt
        return gettick
    check(vm, "STOP", a, na=True)  # OP_STOP: unwired or non-zero ends the program

    def stop(pc: int) -> int:
        return STOP if a == NA or ds.get_int(a) & 0xFFFFFFFF else nxt
    return stop


def finclump(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_FINCLUMP: leave the RunQ, satisfy dependents begin..end (-1, -1: none)."""
    begin, end = s16(args[0]), s16(args[1])

    def run(pc: int) -> int:
        c = vm.runq.popleft()
        if begin >= 0 and end >= 0:
            for target in vm.dependents[c][begin:end + 1]:
                vm.schedule(target)
        return DONE
    return run


def wait(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_WAIT: 0 or unwired yields; otherwise the clump rests until Tick + ms."""
    d, ms = args
    check(vm, "WAIT", d, ms, na=True)
    ds, nxt = vm.ds, pc0 + 3

    def run(pc: int) -> int:
        n = ds.get_int(ms) & 0xFFFFFFFF if ms != NA else 0
        if d != NA:
            ds.set_int(d, vm.tick & 0xFFFFFFFF)
        vm.next_pc = nxt
        if n == 0:
            return ROTATE
        vm.sleep(vm.tick + n)
        return SUSPEND
    return run


def syscall(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_SYSCALL: the cluster's top-level members are the arguments (at most 16)."""
    number, cluster = args
    check(vm, "SYSCALL", cluster)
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

    def run(pc: int) -> int:
        status = wrapper(vm, argv)
        if status is not None and status < 0:
            raise Fault(status, f"syscall {syscalls.name(number)} failed")
        return nxt
    return run


def subcall_long(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    return subcall(vm, args[0] & 0xFF, args[1], pc0 + 3)  # (CLUMP_ID)Arg1


# -- input and output -------------------------------------------------------------------------

def io(vm: Machine, pc0: int, cc: int, args: tuple[int, ...], opcode: int) -> Instr:
    """GETIN, SETIN, GETOUT (`cCmdIOGetSet`); SETOUT at this size does nothing."""
    x, port, field = args
    nxt = pc0 + 4
    if opcode == Op.SETOUT:
        return lambda pc: nxt
    check(vm, Op(opcode).name, x, port)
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


def setout(vm: Machine, pc0: int, cc: int, args: tuple[int, ...]) -> Instr:
    """OP_SETOUT (`cCmdExecuteSetOut`): a port or a byte array of ports, then (field, source)
    pairs applied in order; ports 3 and up are skipped; a field past the table is ERR_INSTR."""
    size, port, *rest = args
    pairs = [(s16(f), s) for f, s in zip(rest[0::2], rest[1::2], strict=False)]
    check(vm, "SETOUT", port, *(s for _, s in pairs))
    ds, io, nxt = vm.ds, iomap.IO(vm.brick), pc0 + size // 2

    def run(pc: int) -> int:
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
    return run


class Random:
    """`cCmdWrapRandomNumber`: signed 16-bit values, reseeded from the tick every 22 calls."""

    def __init__(self) -> None:
        self.count, self.rng = 0, random.Random()

    def next(self, tick: int) -> int:
        if self.count == 0:
            self.rng.seed(tick)
        self.count = 0 if self.count > 20 else self.count + 1
        return self.rng.randint(-32768, 32767)
