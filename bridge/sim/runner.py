"""Which program runs, and when: the UI's program runner and the VM's run states.

On LEGO's firmware 1.29 a program starts and ends in two modules:

- STARTPROGRAM (c_cmd.c cCmdHandleRemoteCommands RC_START_PROGRAM) only checks
  that the file exists and raises UI_EXECUTE_LMS_FILE with the name.
- The UI (c_ui.c cUiCtrl, "Check for incomming execute program") picks that up
  only when it is not busy, and runs the file (Functions.inl cUiFileRun): it
  waits for the sound to end, has the VM activate the program (c_cmd.c cCmdCtrl
  VM_IDLE: queues made, devices reset) and waits for it to end. Then it shows
  the end for DISPLAY_S (DISPLAY_SHOW_TIME counted twice per tick) and is free
  again; for a run it picked up remotely it lowers UI_EXECUTE_LMS_FILE then
  (c_ui.c EXECUTING_FILE), so a start requested meanwhile is lost. A program
  started from the brick's own menu leaves the flag alone: the request runs after.
- A program ends (its last clump is done, or STOPPROGRAM's DeactivateFlag) in one
  tick; in the next (VM_RESET1) the VM drops it: name and all 20 queues gone, the
  devices reset at once only after an abort; after the display (VM_RESET2) the
  devices are reset.

A Runner keeps this as one phase with the time it ends; the brick fires the
phases in order as its clock passes them (brick.py ``advance``).

The program is the .rxe file on the VM (vm/simbrick.py ``RxeProgram``). Activation
opens it with OPENREADLINEAR and keeps that handle until the program is dropped
(cCmdActivateProgram, cCmdDeactivateProgram), so DELETE of a running program answers
0x8B; a file that cannot be opened or activated ends as PROG_ERROR. Command.mod's
ProgStatus (system.py) follows: PROG_RUNNING, then how it ended (PROG_OK, PROG_ERROR,
PROG_ABORT) until the UI's display is over (cUiFileRun sets PROG_RESET, VM_RESET2 then
PROG_IDLE); ``ending`` keeps the last end, with the error, clump and program counter.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from ..protocol.status import describe
from .flash import OK
from .outputs import TICK
from .vm.simbrick import RxeProgram
from .vm.vm import Prog

if TYPE_CHECKING:
    from .host import Host

log = logging.getLogger(__name__)
DISPLAY_S = 0.750  # Functions.inl cUiFileRun: 1500 "ms" of DISPLAY_SHOW_TIME at 2 a tick


class Program(Protocol):
    """What the runner needs of a program (RxeProgram)."""

    ended_at: float | None  # set when it finished by itself

    def start(self, brick: Host) -> None: ...

    def step(self, brick: Host, now: float) -> None: ...

    def stop(self) -> None: ...

    @property
    def failure(self) -> tuple[str, int | None, int | None] | None:
        """Why it ended with PROG_ERROR (message, clump, program counter), or None."""


@dataclass(frozen=True)
class Ending:
    """How a program ended (PROGRAM_STATUS, c_cmd.iom) and, for PROG_ERROR, why and where:
    the clump and the program counter (a word index into the code space)."""

    program: str
    status: Prog
    error: str | None = None
    clump: int | None = None
    pc: int | None = None

    def to_json(self) -> dict[str, Any]:
        body: dict[str, Any] = {"program": self.program, "status": f"PROG_{self.status.name}"}
        if self.error is not None:
            body.update(error=self.error, clump=self.clump, pc=self.pc)
        return body


class Runner:
    def __init__(self, brick: Host, start_delay: float) -> None:
        self.brick, self.start_delay = brick, start_delay
        self.program: Program | None = None  # the active program (ActiveProgHandle)
        self.last: Program | None = None  # the program activated last (for tests and tools)
        self.name = ""  # ActiveProgName: the name as STARTPROGRAM sent it
        self.request: str | None = None  # UI_EXECUTE_LMS_FILE raised, with LMSfilename
        self.ui: str | None = None  # the UI is busy running a program: "remote" | "menu"
        self.phase = "idle"  # idle | starting | running | ending | display
        self._due: float | None = None  # when the phase ends (None: when the program does)
        self._starting, self._picked_at = "", 0.0
        self.started_at = 0.0  # when the active program was activated (clock s)
        self.handle: int | None = None  # ActiveProgHandle: the program's file, held open
        self.ending: Ending | None = None  # how the last program ended
        self._abort = False  # the program ending now was stopped (PROG_ABORT)
        self._deactivate = False  # a DeactivateFlag no running program consumed

    @property
    def due(self) -> float | None:
        """When the current phase ends. A start waits for the sound module, which may be
        stopped (or run on) meanwhile: cUiFileRun checks SOUND_IDLE every tick."""
        if self.phase == "starting":
            return max(self._picked_at, self.brick.sound_until) + self.start_delay
        return self._due

    @property
    def active(self) -> bool:
        """Whether a program is active: its name answers and its queues exist."""
        return self.program is not None

    # -- requests ------------------------------------------------------------------

    def request_start(self, name: str, now: float) -> None:
        """STARTPROGRAM of a file that exists: raise the UI's flag (a later request
        overwrites the name); an idle UI picks it up in the same tick."""
        self.request = name
        if self.ui is None:
            self._pick_up(now)

    def run_from_menu(self, name: str, now: float) -> bool:
        """The brick's own menu runs ``name`` (a user pressed the orange button): False
        when the UI is busy."""
        if self.ui is not None:
            return False
        self._begin_starting("menu", name, now)
        return True

    def stop(self, now: float) -> bool:
        """STOPPROGRAM: False (0xEC) without an active program. A program that already
        ended but is not yet dropped leaves the flag set for the next one, which it then
        aborts at once (c_cmd.c: only VM_RUN_FREE clears DeactivateFlag)."""
        if self.phase == "running":
            if self.program is not None:
                self.program.stop()  # the VM aborts: files closed, devices reset
            self._end(now, abort=True)
        elif self.phase == "ending" and self.active:
            self._deactivate = True
        else:
            return False
        return True

    # -- time ----------------------------------------------------------------------

    def step(self, now: float) -> None:
        """Let the running program act up to ``now``; it may end."""
        if self.phase == "running" and self.program is not None:
            self.program.step(self.brick, now)
            if self.program.ended_at is not None:
                self._end(self.program.ended_at, abort=False)

    def fire(self, t: float) -> None:
        """The current phase ends at ``t`` (= ``due``)."""
        if self.phase == "starting":
            self._activate(t)
        elif self.phase == "ending":  # VM_RESET1
            if self._abort:
                self.brick.reset_devices(t)
            if self.handle is not None:  # cCmdDeactivateProgram closes the program's file
                self.brick.system.flash.close(self.handle)
            self.program, self.name, self.handle = None, "", None
            self.brick.clear_queues()
            self.brick.stop_sound()
            self.phase, self._due = "display", t + DISPLAY_S
        elif self.phase == "display":  # cUiFileRun done, then VM_RESET2
            self.brick.reset_devices(t)
            self.brick.system.set_program_status(Prog.IDLE)
            if self.ui == "remote":
                self.request = None  # c_ui.c EXECUTING_FILE lowers UI_EXECUTE_LMS_FILE
            self.ui, self.phase, self._due = None, "idle", None
            if self.request is not None:
                self._pick_up(t)

    def _pick_up(self, t: float) -> None:
        name, self.request = self.request or "", None
        self._begin_starting("remote", name, t)

    def _begin_starting(self, origin: str, name: str, t: float) -> None:
        self.ui, self._starting, self._picked_at = origin, name, t
        self.brick.system.set_program_status(Prog.IDLE, name)  # cUiFileRun: Cmd FileName
        self.brick.reset_sleep_timer(t)  # UI_RESET_SLEEP_TIMER (a button press resets it too)
        # cUiFileRun: the sound first, then a few ticks of display until the VM is asked
        self.phase = "starting"

    def _activate(self, t: float) -> None:
        """c_cmd.c cCmdCtrl VM_IDLE: cCmdActivateProgram (the file opened, empty queues),
        cCmdResetDevices; an activation error is PROG_ERROR, shown like any end."""
        name = self._starting
        status, h, content = self.brick.system.flash.open_read_linear(name)
        if status != OK:  # the file went meanwhile, or is not linear: ERR_FILE
            self._end(t, abort=False, error=f"cannot open {name}: "
                                            f"{describe(status)[1].lower()}")
            return
        program = RxeProgram(content, name=name, budget=self.brick.budget)
        self.program, self.name, self.handle, self.started_at = program, name, h, t
        self.last = program
        self.brick.clear_queues()
        self.brick.reset_devices(t)
        self.phase, self._due = "running", None
        self.brick.system.set_program_status(Prog.RUNNING)
        program.start(self.brick)
        if program.ended_at is not None:  # the VM refused the file (cCmdReadFileHeader …)
            self._end(program.ended_at, abort=False)
        elif self._deactivate:  # VM_RUN_FREE's first tick finds the flag: aborted unrun
            self._deactivate = False
            program.stop()
            self._end(t + TICK, abort=True)

    def _end(self, at: float, abort: bool, error: str | None = None) -> None:
        self._abort = abort
        self.phase, self._due = "ending", at + TICK
        self.ending = ending = self._ending(abort, error)
        self.brick.system.set_program_status(ending.status)
        if ending.status == Prog.ERROR:
            where = "" if ending.clump is None else f" (clump {ending.clump}, pc {ending.pc})"
            log.warning("%s: program %s ended with PROG_ERROR: %s%s", self.brick.name,
                        ending.program, ending.error, where)

    def _ending(self, abort: bool, error: str | None) -> Ending:
        name = self.name or self._starting
        if abort:
            return Ending(name, Prog.ABORT)
        failure = (error, None, None) if error is not None or self.program is None \
            else self.program.failure
        if failure is None:
            return Ending(name, Prog.OK)
        return Ending(name, Prog.ERROR, *failure)
