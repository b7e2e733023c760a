"""The VM: clump scheduling and time slices of LEGO firmware 1.29 (c_cmd.c `cCmdCtrl`,
`cCmdInterpFromClump`, the queue functions `cCmdEnQClump` … `cCmdCheckRestQ`).

Time is the brick's 1 ms tick. In each tick the other modules run first
(``Brick.tick``: output updates, input validity, low-speed transfers), then the
sleeping clumps whose time has come join the RunQ, then the RunQ head runs for up
to 20 instructions before it goes to the tail; a clump that waits, calls, blocks
or finishes hands over at once. On the brick the slice ends when the
millisecond is over; here it ends after ``budget`` instructions (default
``BUDGET``, an estimate of the firmware's speed: research rxe.md §7). When every
clump sleeps, the VM skips to the next wake-up without per-tick work.
"""

from __future__ import annotations

import logging
import struct
from collections import deque
from dataclasses import dataclass
from enum import IntEnum

from . import control, interp
from .device import Brick, Files
from .display import Screen
from .errors import Fault, RxeError, Status
from .files import FlashFiles
from .instr import DONE, ROTATE, STOP, TIMES_UP
from .memory import Dataspace
from .rxe import Image, parse

log = logging.getLogger(__name__)

# Instructions per 1 ms tick. rxe.md §7: a 10,000-iteration NXC loop, 10 instructions per
# iteration as nbc compiles it, took 0.774 s on LEGO 1.29: 100,000 / 774 = 129 per ms.
BUDGET = 129
INSTR_MAX_COUNT = 20  # gInstrsToExecute: the slice of one clump


class Prog(IntEnum):
    """PROGRAM_STATUS (c_cmd.iom), as Command.mod's ProgStatus holds it."""

    IDLE = 0
    OK = 1
    RUNNING = 2
    ERROR = 3
    ABORT = 4


@dataclass(frozen=True)
class ProgramError:
    """Why a program ended with PROG_ERROR: the status and where it happened."""

    status: int
    clump: int
    pc: int  # word index into the code space (the clump's own offset is pc - its start)
    offset: int
    message: str

    def __str__(self) -> str:
        name = Status(self.status).name if self.status in Status._value2member_map_ \
            else str(self.status)
        return f"{name} in clump {self.clump} at word {self.offset}: {self.message}"


class VM:
    """One running program on one brick."""

    def __init__(self, program: bytes | Image, brick: Brick, files: Files | None = None, *,
                 budget: int = BUDGET, screen: bytearray | memoryview | None = None,
                 name: str = "") -> None:
        self.image = program if isinstance(program, Image) else parse(program)
        try:
            self.ds = Dataspace(self.image)  # RxeError: activation fails (cCmdActivateProgram)
        except Fault as e:
            raise RxeError(f"the dataspace table is inconsistent: {e}", e.status) from None
        self.brick, self.budget, self.name = brick, max(1, budget), name
        self.files: Files = files if files is not None else FlashFiles()
        self.screen = Screen(screen)
        clumps = self.image.clumps
        self.start_pc = [c.start for c in clumps]
        self.end_pc = [c.end for c in clumps]
        self.init_fire = [c.fire_count for c in clumps]
        self.dependents = [c.dependents for c in clumps]
        self.pc = list(self.start_pc)
        self.fire = list(self.init_fire)
        self.awaken = [0] * len(clumps)
        self.runq: deque[int] = deque(c for c in range(len(clumps)) if self.fire[c] == 0)
        self.restq: list[int] = []
        self.owners: dict[int, int] = {}  # mutex entry -> owning clump
        self.waiters: dict[int, deque[int]] = {}
        self.scalar_unop = interp.scalar_hints(self)
        self.code: list = [None] * len(self.image.code)  # decoded lazily, once per word
        self.state = Prog.IDLE
        self.error: ProgramError | None = None
        self.tick = self.start_tick = self.next_tick = 0
        self.executed = 0  # instructions run, for benchmarks
        self.next_pc = 0  # where a suspended or rotated clump resumes
        self.file_table: dict[int, tuple[str, bytes]] = {}  # handle -> ('r'|'w', name)
        self.random = control.Random()
        self.semaphores = [0, 0]  # gUsageSemData, gRequestSemData (motor ownership flags)

    # -- lifecycle ----------------------------------------------------------------

    def start(self, tick: int) -> None:
        """Activate at ``tick`` (the slice that loads it); the first instruction runs in the
        next one (`cCmdCtrl` VM_IDLE). Devices are reset first (`cCmdResetDevices`)."""
        self.tick = self.start_tick = tick
        self.next_tick = tick + 1
        self.state = Prog.RUNNING
        self.brick.reset_devices()

    @property
    def running(self) -> bool:
        return self.state == Prog.RUNNING

    def abort(self) -> None:
        """STOP_PROGRAM or the exit button: PROG_ABORT, devices reset at once (VM_RESET1)."""
        if self.running:
            self._finish(Prog.ABORT)
            self.brick.reset_devices()

    def _finish(self, state: Prog, error: ProgramError | None = None) -> None:
        """VM_RESET1: close the program's files, give the screen back, stop the sound."""
        self.state, self.error = state, error
        if error is not None:
            log.info("program %s ended: %s", self.name, error)
        if self.files is not None:
            for handle in list(self.file_table):
                self.files.crop(handle)  # cCmdDeactivateProgram: CROPDATAFILE each handle
        self.file_table.clear()
        self.screen.restore()
        self.brick.stop_sound()

    def _fail(self, status: int, clump: int, pc: int, message: str) -> None:
        self._finish(Prog.ERROR, ProgramError(status, clump, pc, pc - self.start_pc[clump],
                                              message))

    # -- time -----------------------------------------------------------------------

    def next_wake(self) -> int | None:
        """The tick at which the program next needs to run (None once it ended)."""
        if not self.running:
            return None
        if self.runq:
            return self.next_tick
        return max(self.next_tick, min(self.awaken[c] for c in self.restq))

    def run_until(self, tick: int) -> None:
        """Run every slice up to and including ``tick``, skipping ticks where all sleep."""
        while self.running and self.next_tick <= tick:
            wake = self.next_wake()
            if wake is not None and wake > self.next_tick:
                self.brick.tick(self.next_tick)  # updates the last slice asked for
                if wake > tick:
                    self.next_tick = tick + 1
                    return
                self.next_tick = wake
            self._slice(self.next_tick)
            self.next_tick += 1

    def _slice(self, tick: int) -> None:
        """One `cCmdCtrl` pass in VM_RUN_FREE."""
        self.tick = tick
        self.brick.tick(tick)
        if self.restq:
            self._wake(tick)
        left = self.budget
        runq = self.runq
        while runq and self.running:
            status, left = self._run(runq[0], left)
            if not self.running:
                return
            if not runq:
                if not self.restq:
                    self._finish(Prog.OK)
                return
            if status in (ROTATE, TIMES_UP):
                runq.rotate(-1)
            if status == TIMES_UP or left <= 0:
                return

    def _wake(self, tick: int) -> None:
        """`cCmdCheckRestQ`: sleepers due by ``tick`` join the RunQ tail, in RestQ order."""
        due = [c for c in self.restq if self.awaken[c] <= tick]
        if due:
            self.restq = [c for c in self.restq if self.awaken[c] > tick]
            self.runq.extend(due)

    def _run(self, c: int, left: int) -> tuple[int, int]:
        """`cCmdInterpFromClump`: run clump ``c`` until its slice, the tick, or a hand-over."""
        code, pc, end, n = self.code, self.pc[c], self.end_pc[c], INSTR_MAX_COUNT
        start = left
        try:
            while True:
                op = code[pc] or interp.decode(self, pc)
                nxt = op(pc)
                left -= 1
                if nxt >= 0:
                    pc = nxt
                    if pc > end or pc < 0:
                        raise Fault(Status.ERR_INSTR, "the program counter left its clump "
                                                      f"(word {pc})")
                    n -= 1
                    if left <= 0 or n <= 0:
                        self.pc[c] = pc
                        self.executed += start - left
                        return (TIMES_UP if left <= 0 else ROTATE), left
                    continue
                self.executed += start - left
                if nxt == DONE:
                    self.pc[c], self.fire[c] = self.start_pc[c], self.init_fire[c]
                elif nxt == STOP:
                    self._finish(Prog.OK)
                else:
                    self.pc[c] = self.next_pc
                return nxt, left
        except Fault as e:
            self._fail(e.status, c, pc, str(e))
        except (struct.error, IndexError) as e:  # wild pointers: undefined on the brick
            self._fail(Status.ERR_BAD_PTR, c, pc, f"a memory access fell outside the "
                                                  f"dataspace ({e})")
        except Exception as e:  # a bug here must not break the simulator: the program fails
            log.exception("VM internal error in %s", self.name)
            self._fail(Status.ERR_INSTR, c, pc, f"internal error: {e!r}")
        self.executed += start - left
        return STOP, left

    # -- queues (called by instructions) ------------------------------------------------

    def enqueue(self, c: int) -> None:
        """`cCmdEnQClump` onto the RunQ tail."""
        if not 0 <= c < len(self.pc):
            raise Fault(Status.ERR_INSTR, f"clump {c} does not exist")
        if c in self.runq:
            raise Fault(Status.ERR_INSTR, f"clump {c} is already running (a subroutine "
                                          "called again before it returned: nbc -safecall)")
        self.runq.append(c)

    def schedule(self, c: int) -> None:
        """`cCmdSchedDependent`: one dependency of ``c`` is satisfied."""
        if not 0 <= c < len(self.fire):
            raise Fault(Status.ERR_INSTR, f"clump {c} does not exist")
        self.fire[c] = (self.fire[c] - 1) & 0xFF
        if self.fire[c] == 0:
            self.enqueue(c)

    def sleep(self, awaken: int) -> None:
        """`cCmdSleepClump`: the running clump rests until tick ``awaken``."""
        c = self.runq.popleft()
        self.awaken[c] = awaken
        self.restq.append(c)

    def acquire(self, mutex: int) -> bool:
        """`cCmdAcquireMutex`: True if the clump got it, False if it now waits."""
        c = self.runq[0]
        if mutex not in self.owners:
            self.owners[mutex] = c
            return True
        self.runq.popleft()
        self.waiters.setdefault(mutex, deque()).append(c)
        return False

    def release(self, mutex: int) -> None:
        """`cCmdReleaseMutex`: the first waiter owns it and joins the RunQ (the owner is not
        checked)."""
        waiting = self.waiters.get(mutex)
        if waiting:
            self.owners[mutex] = waiting.popleft()
            self.runq.append(self.owners[mutex])
        else:
            self.owners.pop(mutex, None)
