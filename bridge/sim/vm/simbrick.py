"""The VM on the simulated brick: ``SimBrickIO`` (the ``device.Brick`` interface over a
SimBrick's modules) and ``RxeProgram`` (the program the runner starts, runner.py).

The modules are the brick's own: outputs and inputs (outputs.py, inputs.py, simulated up
to each VM tick), its mailboxes, sound and sleep timer (brick.py), the IO maps of
system.py (IOMapRead/IOMapWrite, Display.mod's screen the program draws into) and the
flash (files.py). The Output module's update flags are applied in the tick after SETOUT,
in c_output.c `cOutputCtrl`'s order.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from .errors import RxeError, Status
from .files import FlashFiles
from .ops import (
    IN_ADRAW,
    IN_INVALID,
    IN_MODE,
    IN_NORMRAW,
    IN_SCALED,
    IN_TYPE,
    OUT_ACTUAL_SPEED,
    OUT_BLOCK_TACHO_COUNT,
    OUT_D,
    OUT_FLAGS,
    OUT_I,
    OUT_MODE,
    OUT_OVERLOAD,
    OUT_P,
    OUT_REG_MODE,
    OUT_ROTATION_COUNT,
    OUT_RUN_STATE,
    OUT_SPEED,
    OUT_TACHO_COUNT,
    OUT_TACHO_LIMIT,
    OUT_TURN_RATIO,
)
from .vm import BUDGET, VM, Prog, ProgramError

if TYPE_CHECKING:
    from ..host import Host

UPDATE_MODE, UPDATE_SPEED, UPDATE_TACHO_LIMIT, UPDATE_RESET_COUNT = 0x01, 0x02, 0x04, 0x08
UPDATE_RESET_BLOCK_COUNT, UPDATE_RESET_ROTATION_COUNT = 0x20, 0x40
DEFAULT_PID = (96, 32, 32)  # d_output.h DEFAULT_P/I/D_GAIN_FACTOR, as NXC writes them
MOTOR_FIELDS = {OUT_MODE: "mode", OUT_SPEED: "power", OUT_TACHO_LIMIT: "tacho_limit",
                OUT_RUN_STATE: "run_state", OUT_TURN_RATIO: "turn_ratio",
                OUT_REG_MODE: "regulation_mode"}
SOUND_IDLE, SOUND_BUSY, SOUND_FREQ, SOUND_RUNNING = 0x00, 0x02, 0x03, 0x02  # c_sound.iom


def tick_of(now: float) -> int:
    """The firmware's 1 ms tick at clock time ``now`` (seconds)."""
    return math.floor(now * 1000 + 1e-6)


def _signed(value: int) -> int:
    return value - 0x100 if value & 0x80 else value


class SimBrickIO:
    """The firmware modules around the VM, on a SimBrick (bridge/sim/brick.py)."""

    def __init__(self, brick: Host) -> None:
        self.brick = brick
        self.now = brick.now
        self.flags = [0, 0, 0]
        self.pending: list[dict[int, int]] = [{}, {}, {}]  # written, not yet applied
        self.pid = [list(DEFAULT_PID) for _ in range(3)]
        self.invalid = [False] * 4  # InvalidData set by the program, cleared by Input
        self.sound_kind = SOUND_IDLE  # what the program last played: SOUND_FREQ or SOUND_BUSY
        self.pressed = [False] * 4  # the brick's buttons: enter is 3, exit 0
        self.releases = [0] * 4

    # -- time -------------------------------------------------------------------------

    def tick(self, tick: int) -> None:
        self.now = tick / 1000
        self.brick.simulate_to(self.now)  # motors, and LS transfers that are due complete
        self.invalid = [False] * 4  # c_input: a flag the VM set clears in the next pass
        for port in range(3):
            if self.flags[port]:
                self._apply(port)

    def _apply(self, port: int) -> None:
        """`cOutputCtrl`: resets first, then speed, limit and mode, in one model update."""
        outputs, flags = self.brick.outputs, self.flags[port]
        m = outputs.motors[port]
        if flags & UPDATE_RESET_ROTATION_COUNT:
            outputs.reset_motor_position(port, relative=False)
        if flags & UPDATE_RESET_COUNT:  # dOutputResetTachoLimit: count and target to zero
            m.tacho_zero += m.tacho_count
            m.target, m.limited = 0, False
        if flags & UPDATE_RESET_BLOCK_COUNT:
            outputs.reset_motor_position(port, relative=True)
        if flags & (UPDATE_MODE | UPDATE_SPEED | UPDATE_TACHO_LIMIT):
            values = {name: self.pending[port].get(f, getattr(m, name))
                      for f, name in MOTOR_FIELDS.items()}
            kept = (m.target, m.limited, m.tacho_limit)
            outputs.set_output_state(port, **values)
            if not flags & UPDATE_TACHO_LIMIT:  # the limit is not a new move
                m.target, m.limited, m.tacho_limit = kept
            self.pending[port].clear()
        self.flags[port] = 0

    def reset_devices(self) -> None:
        self.brick.reset_devices(self.now)
        self.flags, self.pending = [0, 0, 0], [{}, {}, {}]
        self.pid = [list(DEFAULT_PID) for _ in range(3)]
        self.invalid = [True] * 4
        self.releases = [0] * 4

    # -- outputs and inputs --------------------------------------------------------------

    def output(self, port: int, field: int) -> int:
        m = self.brick.outputs.motors[port]
        if field == OUT_FLAGS:
            return self.flags[port]
        if field in self.pending[port]:
            return self.pending[port][field]
        if field in MOTOR_FIELDS:
            return int(getattr(m, MOTOR_FIELDS[field]))
        if field in (OUT_P, OUT_I, OUT_D):
            return self.pid[port][field - OUT_P]
        return {OUT_ACTUAL_SPEED: round(m.drive), OUT_TACHO_COUNT: m.tacho_count,
                OUT_BLOCK_TACHO_COUNT: m.block_tacho_count,
                OUT_ROTATION_COUNT: m.rotation_count, OUT_OVERLOAD: 0}[field]

    def set_output(self, port: int, field: int, value: int) -> None:
        if field == OUT_FLAGS:
            self.flags[port] = value
        elif field in (OUT_P, OUT_I, OUT_D):
            self.pid[port][field - OUT_P] = value
        elif field in MOTOR_FIELDS:
            self.pending[port][field] = value
        # the live fields are rewritten by the Output module every millisecond

    def input(self, port: int, field: int) -> int:
        p = self.brick.inputs.ports[port]
        if field == IN_TYPE:
            return p.sensor_type
        if field == IN_MODE:
            return p.sensor_mode
        values = self.brick.inputs.values(port, self.now)
        if field == IN_INVALID:
            return int(self.invalid[port] or not values["valid"])
        return {IN_ADRAW: values["raw_value"], IN_NORMRAW: values["normalized_value"],
                IN_SCALED: values["scaled_value"]}[field]

    def set_input(self, port: int, field: int, value: int) -> None:
        inputs, p = self.brick.inputs, self.brick.inputs.ports[port]
        if field == IN_TYPE and value != p.sensor_type:
            inputs.set_input_mode(port, value, p.sensor_mode, self.now)
        elif field == IN_MODE:
            p.sensor_mode = value  # a mode alone does not invalidate the data (c_input.c)
        elif field == IN_SCALED and value == 0:
            inputs.reset_input_scaled_value(port)
        elif field == IN_INVALID:
            self.invalid[port] = bool(value & 1)

    # -- low speed ------------------------------------------------------------------------

    def ls_status(self, port: int) -> tuple[int, int]:
        if self.invalid[port]:
            return Status.ERR_COMM_CHAN_NOT_READY, 0
        status = self.brick.inputs.ls_status(port, self.now)
        return _signed(status), self.brick.inputs.ports[port].bytes_ready

    def ls_write(self, port: int, data: bytes, rx_count: int) -> int:
        if self.invalid[port]:
            return Status.ERR_COMM_CHAN_NOT_READY
        return _signed(self.brick.inputs.ls_write(port, data, rx_count, self.now))

    def ls_read(self, port: int, count: int) -> tuple[int, bytes]:
        p = self.brick.inputs.ports[port]
        if count > p.bytes_ready:
            return Status.ERR_COMM_CHAN_NOT_READY, b""
        return Status.NO_ERR, p.take(count)

    # -- mailboxes, sound, buttons, Ui ------------------------------------------------------

    def message_write(self, queue: int, message: bytes) -> None:
        self.brick.post(queue, bytes(message))

    def message_read(self, queue: int, remove: bool) -> bytes | None:
        box = self.brick.mailboxes[queue]
        if not box:
            return None
        return box.popleft() if remove else box[0]

    def play_tone(self, frequency: int, duration: int, loop: bool, volume: int) -> None:
        self.brick.play_tone(frequency, duration, loop)
        self.sound_kind = SOUND_FREQ

    def play_file(self, name: str, loop: bool, volume: int) -> None:
        if self.brick.play_sound_file(name, loop):  # c_sound: a missing file plays nothing
            self.sound_kind = SOUND_BUSY

    def sound_state(self) -> tuple[int, int]:
        """Sound.mod (State, Flags): busy while the brick's sound module plays."""
        if self.now < self.brick.sound_until:
            return self.sound_kind, SOUND_RUNNING
        return SOUND_IDLE, 0

    def set_sound_state(self, state: int, flags: int) -> None:
        if state == 0x04:  # SOUND_STOP
            self.stop_sound()

    def stop_sound(self) -> None:
        self.brick.stop_sound()

    def button(self, index: int, reset: bool) -> tuple[bool, int]:
        pressed, count = self.pressed[index], self.releases[index]
        if reset:
            self.releases[index] = 0
        return pressed, count

    def keep_alive(self) -> int:
        """`cCmdWrapKeepAlive`: UI_RESET_SLEEP_TIMER, and the timeout in ms."""
        self.brick.reset_sleep_timer(self.now)
        return self.brick.sleep_minutes * 60_000

    def set_sleep_timeout(self, minutes: int) -> None:
        self.brick.sleep_minutes = minutes  # Ui.mod SleepTimeout

    def read_io_map(self, module: str, offset: int, count: int) -> tuple[int, bytes]:
        return self.brick.system.program_read_io_map(module, offset, count)

    def write_io_map(self, module: str, offset: int, data: bytes) -> int:
        return self.brick.system.program_write_io_map(module, offset, data)


class RxeProgram:
    """An .rxe file run by the VM on a SimBrick: what the runner starts (runner.py).

    ``files`` are the loader's (default: the brick's flash) and ``display`` the 800-byte
    Normal screen to draw into (default: the brick's Display.mod). ``on_end`` is called
    once, with this program, when the VM stops running (PROG_OK, PROG_ERROR, PROG_ABORT),
    or when the file cannot be activated.
    """

    def __init__(self, data: bytes, *, files: FlashFiles | None = None, budget: int = BUDGET,
                 name: str = "", display: bytearray | memoryview | None = None,
                 on_end: Callable[[RxeProgram], None] | None = None) -> None:
        self.data, self.files, self.budget, self.name = bytes(data), files, budget, name
        self.display, self.on_end = display, on_end
        self.io: SimBrickIO | None = None
        self.vm: VM | None = None
        self.load_error: RxeError | None = None  # the file could not be activated
        self.ended_at: float | None = None  # when it finished by itself (s, clock time)
        self._ended = False

    def start(self, brick: Host) -> None:
        """Activate at the brick's present (c_cmd.c `cCmdActivateProgram`)."""
        self.io = SimBrickIO(brick)
        files = self.files if self.files is not None else FlashFiles(brick.system.flash)
        screen = self.display if self.display is not None else brick.system.iomaps.display_normal
        try:
            self.vm = VM(self.data, self.io, files, budget=self.budget, screen=screen,
                         name=self.name)
        except RxeError as e:
            self.load_error = e
            self._end(brick.now)
            return
        self.vm.start(tick_of(brick.now))

    def step(self, brick: Host, now: float) -> None:
        """Run the VM up to ``now``; if it finished, ``ended_at`` is the tick it did."""
        if self.vm is not None and self.vm.running:
            self.vm.run_until(tick_of(now))
            if not self.vm.running:
                self._end(self.vm.tick / 1000)

    def stop(self) -> None:
        """STOP_PROGRAM or the exit button: PROG_ABORT (files closed, devices reset)."""
        if self.vm is not None and self.vm.running:
            self.vm.abort()
            self._end()

    @property
    def state(self) -> Prog:
        return self.vm.state if self.vm is not None else Prog.ERROR if self.load_error \
            else Prog.IDLE

    @property
    def error(self) -> ProgramError | None:
        return self.vm.error if self.vm is not None else None

    @property
    def failure(self) -> tuple[str, int | None, int | None] | None:
        """Why the program ended with PROG_ERROR: (message, clump, program counter)."""
        if self.load_error is not None:
            return f"not a program the firmware runs: {self.load_error}", None, None
        e = self.error
        return None if e is None else (str(e), e.clump, e.pc)

    def _end(self, at: float | None = None) -> None:
        """The VM stopped; ``at``: by itself, at that moment."""
        if at is not None and self.ended_at is None:
            self.ended_at = at
        if not self._ended:
            self._ended = True
            if self.on_end is not None:
                self.on_end(self)
