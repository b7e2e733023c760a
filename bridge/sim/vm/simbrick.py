"""The VM on today's simulated brick: ``SimBrickIO`` (the ``device.Brick`` interface over a
SimBrick's outputs, inputs, mailboxes and clock) and ``RxeProgram`` (SimBrick's program
hook, `Program.start` / `Program.step`).

It uses only ``brick.mailboxes``, ``brick.post``, ``brick.outputs``, ``brick.inputs`` and
``brick.clock``; keep-alive and the sleep timeout go to ``brick.keep_alive()`` and
``brick.sleep_minutes`` when the brick has them. The Output module's update flags are
applied in the tick after SETOUT, in c_output.c `cOutputCtrl`'s order.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from ..programs import Program
from .display import NORMAL_OFFSET, NORMAL_SIZE
from .errors import RxeError, Status
from .files import MemoryFiles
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

UPDATE_MODE, UPDATE_SPEED, UPDATE_TACHO_LIMIT, UPDATE_RESET_COUNT = 0x01, 0x02, 0x04, 0x08
UPDATE_RESET_BLOCK_COUNT, UPDATE_RESET_ROTATION_COUNT = 0x20, 0x40
DEFAULT_PID = (96, 32, 32)  # d_output.h DEFAULT_P/I/D_GAIN_FACTOR, as NXC writes them
MOTOR_FIELDS = {OUT_MODE: "mode", OUT_SPEED: "power", OUT_TACHO_LIMIT: "tacho_limit",
                OUT_RUN_STATE: "run_state", OUT_TURN_RATIO: "turn_ratio",
                OUT_REG_MODE: "regulation_mode"}
SOUND_IDLE, SOUND_BUSY, SOUND_FREQ, SOUND_RUNNING = 0x00, 0x02, 0x03, 0x02
MODULENOTFOUND, OUTOFBOUNDERY = 0x90, 0x91  # loader status bytes
DISPLAY_IOMAP_SIZE = NORMAL_OFFSET + 2 * NORMAL_SIZE + 1  # Normal and Popup (c_display.iom)


def tick_of(now: float) -> int:
    """The firmware's 1 ms tick at clock time ``now`` (seconds)."""
    return math.floor(now * 1000 + 1e-6)


def _signed(value: int) -> int:
    return value - 0x100 if value & 0x80 else value


class SimBrickIO:
    """The firmware modules around the VM, on a SimBrick (bridge/sim/brick.py)."""

    def __init__(self, brick: Any, display: bytearray | None = None) -> None:
        self.brick = brick
        self.display = display if display is not None else bytearray(NORMAL_SIZE)
        self.now = brick.clock.now()
        self.flags = [0, 0, 0]
        self.pending: list[dict[int, int]] = [{}, {}, {}]  # written, not yet applied
        self.pid = [list(DEFAULT_PID) for _ in range(3)]
        self.invalid = [False] * 4  # InvalidData set by the program, cleared by Input
        self.tones: list[tuple[int, int]] = []  # (Hz, ms) the program played
        self.sound_files: list[str] = []
        self.sound_until = 0.0
        self.sound_state_value = SOUND_IDLE
        self.pressed = [False] * 4  # the brick's buttons: enter is 3, exit 0
        self.releases = [0] * 4
        self.keepalives = 0
        self.sleep_minutes = getattr(brick, "sleep_minutes", 10)

    # -- time -------------------------------------------------------------------------

    def tick(self, tick: int) -> None:
        self.now = tick / 1000
        self.brick.inputs.tick(self.now)  # c_lowspeed: transfers that are due complete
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
        now = self.brick.clock.now()
        self.brick.outputs.reset_all()
        self.brick.inputs.reset_all(now)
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
        self.tones.append((frequency, duration))
        self.sound_state_value = SOUND_FREQ
        self.sound_until = math.inf if loop else self.now + duration / 1000

    def play_file(self, name: str, loop: bool, volume: int) -> None:
        self.sound_files.append(name)

    def sound_state(self) -> tuple[int, int]:
        if self.now >= self.sound_until:
            self.sound_state_value = SOUND_IDLE
        busy = self.sound_state_value != SOUND_IDLE
        return self.sound_state_value, SOUND_RUNNING if busy else 0

    def set_sound_state(self, state: int, flags: int) -> None:
        if state == 0x04:  # SOUND_STOP
            self.stop_sound()

    def stop_sound(self) -> None:
        self.sound_state_value, self.sound_until = SOUND_IDLE, 0.0

    def button(self, index: int, reset: bool) -> tuple[bool, int]:
        pressed, count = self.pressed[index], self.releases[index]
        if reset:
            self.releases[index] = 0
        return pressed, count

    def keep_alive(self) -> int:
        self.keepalives += 1
        hook = getattr(self.brick, "keep_alive", None)
        if callable(hook):
            hook()
        return self.sleep_minutes * 60_000

    def set_sleep_timeout(self, minutes: int) -> None:
        self.sleep_minutes = minutes

    def read_io_map(self, module: str, offset: int, count: int) -> tuple[int, bytes]:
        """Display.mod only (its Normal screen; the rest of the map reads as zeros)."""
        if module.lower() != "display.mod":
            return MODULENOTFOUND, b""
        if offset + count > DISPLAY_IOMAP_SIZE:
            return OUTOFBOUNDERY, b""
        image = bytes(NORMAL_OFFSET) + bytes(self.display)
        image += bytes(DISPLAY_IOMAP_SIZE - len(image))
        return 0, image[offset:offset + count]

    def write_io_map(self, module: str, offset: int, data: bytes) -> int:
        if module.lower() != "display.mod":
            return MODULENOTFOUND
        if offset + len(data) > DISPLAY_IOMAP_SIZE:
            return OUTOFBOUNDERY
        for i, b in enumerate(data, offset):
            if NORMAL_OFFSET <= i < NORMAL_OFFSET + NORMAL_SIZE:
                self.display[i - NORMAL_OFFSET] = b
        return 0


class RxeProgram(Program):
    """An .rxe file run by the VM: give SimBrick ``functools.partial(RxeProgram, data)`` as the
    program class of a file name.

    ``display`` is the 800-byte Normal screen to draw into (the brick's Display.mod buffer;
    by default the program's own). ``on_end`` is called once, with this program, when the VM
    stops running (PROG_OK, PROG_ERROR, PROG_ABORT), or when the file cannot be activated.
    """

    def __init__(self, data: bytes, *, files: MemoryFiles | None = None, budget: int = BUDGET,
                 name: str = "", display: bytearray | None = None,
                 on_end: Callable[[RxeProgram], None] | None = None) -> None:
        self.data, self.files, self.budget, self.name = bytes(data), files, budget, name
        self.display, self.on_end = display, on_end
        self.io: SimBrickIO | None = None
        self.vm: VM | None = None
        self.load_error: RxeError | None = None  # the file could not be activated
        self._ended = False

    def start(self, brick: Any) -> None:
        self.io = SimBrickIO(brick, self.display)
        try:
            self.vm = VM(self.data, self.io, self.files, budget=self.budget,
                         screen=self.io.display, name=self.name)
        except RxeError as e:
            self.load_error = e
            self._end(brick.now)
            return
        self.vm.start(tick_of(brick.clock.now()))

    def step(self, brick: Any, now: float) -> None:
        if self.vm is not None and self.vm.running:
            self.vm.run_until(tick_of(now))
            if not self.vm.running:
                self._end(now)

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

    def _end(self, at: float | None = None) -> None:
        """The VM stopped; ``at``: by itself (the firmware then ends the program, runner.py)."""
        if at is not None:
            self.end(at)
        if not self._ended:
            self._ended = True
            if self.on_end is not None:
                self.on_end(self)
