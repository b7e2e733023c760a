"""The simulated brick: LEGO firmware 1.29's answer to every telegram.

``SimBrick.handle(telegram)`` is the firmware's command interpreter: it takes
a telegram as it arrived (no Bluetooth prefix) and returns the reply the real
brick sends, byte-exact in length and layout, or None where the brick sends
nothing (0x80/0x81 telegrams, reply telegrams, unknown types). Semantics and
their sources are in research/nxt.md §2; see outputs.py and inputs.py.
"""

from __future__ import annotations

import threading
import zlib
from collections import deque
from collections.abc import Callable
from typing import Any

from ..protocol import codec
from ..protocol.spec import DIRECT, MAX_MESSAGE, NO_REPLY, REPLY, SYSTEM, Command
from .clock import Clock
from .flash import Flash
from .inputs import Inputs, Ultrasonic
from .outputs import TICK, Outputs
from .programs import PROGRAMS, SOUNDS, Program
from .system import System, program_files

OK, NO_PROGRAM, BAD_VALUE, BAD_MAILBOX, EMPTY = 0x00, 0xEC, 0xC0, 0xEE, 0x40
UNKNOWN_OPCODE = 0xBE
MESSAGE_READ = 0x13
MAILBOXES, QUEUE_DEPTH = 20, 5
SLEEP_STEPS_MIN = (0, 2, 5, 10, 30, 60)

Reply = tuple[int, dict[str, Any]]


def address_for(name: str) -> bytes:
    """A stable LEGO-OUI Bluetooth address (00:16:53:…) derived from the name."""
    return bytes((0x00, 0x16, 0x53)) + zlib.crc32(name.encode()).to_bytes(4, "little")[:3]


class SimBrick:
    def __init__(self, name: str = "NXT", *, clock: Clock | None = None,
                 address: bytes | None = None, battery_mv: float = 9000,
                 sleep_minutes: int = 10, program_start_delay: float = 0.005,
                 programs: dict[str, type[Program]] | None = None,
                 sounds: tuple[str, ...] = SOUNDS, ultrasonic_port: int | None = 3,
                 journal: str | None = None, flash: Flash | None = None) -> None:
        self.name = name[:15]
        # every arrival also as a line "WALL_NS HEX" in this file (for other processes)
        self.journal = open(journal, "a", buffering=1) if journal else None  # noqa: SIM115
        self.clock = clock or Clock()
        self.address = address or address_for(name)
        self.outputs = Outputs(battery_mv)
        self.inputs = Inputs()
        self.ultrasonic = Ultrasonic()
        if ultrasonic_port is not None:
            self.inputs.attach(ultrasonic_port, self.ultrasonic)
        self.mailboxes: list[deque[bytes]] = [deque() for _ in range(MAILBOXES)]
        self.dropped = [0] * MAILBOXES  # messages the full queues lost (oldest first)
        self.files: dict[str, type[Program]] = dict(PROGRAMS if programs is None else programs)
        # system commands and the flash (system.py); by default holding the programs above
        self.system = System(self, flash if flash is not None else Flash(program_files(self.files)))
        self.sounds = sounds
        self.program: Program | None = None
        self.program_name = ""
        self._starting: tuple[str, float] | None = None
        self.program_start_delay = program_start_delay
        self.sleep_minutes = sleep_minutes
        self.awake = True
        self.tones: deque[tuple[int, int]] = deque(maxlen=100)
        self.arrivals: deque[tuple[int, bytes]] = deque(maxlen=100_000)
        self.lock = threading.RLock()
        self._t = self.clock.now()
        self._ticked = self._t  # the motors have been simulated up to here
        self._sleep_at = self._t + sleep_minutes * 60
        self._handlers: dict[str, Callable[..., Reply]] = {
            c.name: getattr(self, "_" + c.name) for c in codec.BY_NAME.values() if not c.system}

    # -- the command interpreter ---------------------------------------------------

    def handle(self, telegram: bytes, link: str = "usb") -> bytes | None:
        """``link``: what the telegram came over, "usb" or "bluetooth" (sizes, USB-only)."""
        with self.lock:
            self.advance()
            self.arrivals.append((self.clock.wall_ns(), bytes(telegram)))
            if self.journal is not None:
                self.journal.write(f"{self.arrivals[-1][0]} {telegram.hex()}\n")
            if not self.awake or self.system.in_samba or len(telegram) < 2:
                return None
            kind = telegram[0] & ~NO_REPLY
            if kind == REPLY:
                self._reply(telegram)
                return None  # replies are never answered
            if kind not in (DIRECT, SYSTEM):
                return None  # other types get silence
            if kind == SYSTEM:
                reply = self.system.handle(telegram, link)
                if self.program is not None:
                    self.program.step(self, self._t)
                return reply
            cmd, wire = codec.decode_request(telegram)
            if cmd is None:
                status, fields, reply_cmd = UNKNOWN_OPCODE, {}, None
            else:
                status, fields = self._handlers[cmd.name](**wire)
                reply_cmd = cmd
            if self.program is not None:
                self.program.step(self, self._t)
            if telegram[0] & NO_REPLY:
                return None
            if reply_cmd is None:
                return bytes((0x02, telegram[1], status))
            return codec.encode_reply(reply_cmd, status, **fields)

    def advance(self) -> None:
        """Run the firmware up to the clock's present: motors tick every millisecond."""
        with self.lock:
            now = self.clock.now()
            # Whole ticks only; the remainder carries over to the next call (1e-6: float slack).
            ticks = int((now - self._ticked) / TICK + 1e-6)
            for _ in range(ticks):
                if not self.outputs.busy():
                    break
                self.outputs.tick()
            self._ticked = (self._ticked + ticks * TICK if self.outputs.busy()
                            else max(self._ticked, now))
            self._t = max(self._t, now)
            self.inputs.tick(now)
            if self._starting and now >= self._starting[1]:
                self._begin(self._starting[0])
            if self.sleep_minutes and now >= self._sleep_at:
                self.awake = False  # the brick switched itself off
            if self.program is not None:
                self.program.step(self, now)

    def wake(self) -> None:
        """Press the orange button: the brick is on again, like after a power cycle."""
        with self.lock:
            self.awake, self._sleep_at = True, self.clock.now() + self.sleep_minutes * 60

    def _reply(self, telegram: bytes) -> None:
        """A reply telegram: only a slave's MESSAGEREAD reply is acted on (research §2.3).

        It goes into local queue q when its status is 0, 0 < size <= 59 and the data
        ends in NUL; anything else is dropped silently.
        """
        if len(telegram) < 5 or telegram[1] != MESSAGE_READ or telegram[2] != OK:
            return
        box, size = telegram[3], telegram[4]
        data = telegram[5:5 + size]
        if (self.program is not None and box < MAILBOXES and 0 < size <= MAX_MESSAGE
                and len(data) == size and data[-1] == 0):
            self.post(box, data)
            self.program.step(self, self._t)

    # -- mailboxes, programs ---------------------------------------------------

    def post(self, box: int, message: bytes) -> None:
        """Queue a message (NUL included) the way cCmdMessageWrite does: drop the oldest."""
        queue = self.mailboxes[box]
        if len(queue) >= QUEUE_DEPTH:
            queue.popleft()
            self.dropped[box] += 1
        queue.append(message)

    def _reset_devices(self) -> None:
        self.outputs.reset_all()
        self.inputs.reset_all(self._t)
        for box in self.mailboxes:
            box.clear()

    def _begin(self, name: str) -> None:
        self._starting = None
        program = self.system.program(name, self.files)
        if program is None:
            return  # not a program: the UI shows an error and nothing runs
        self._reset_devices()
        self.program_name, self.program = name, program()
        self._sleep_at = self._t + self.sleep_minutes * 60
        self.program.start(self)

    # -- one method per command: wire fields in, (status, reply fields) out ----------

    def _start_program(self, file_name: bytes) -> Reply:
        name = self.system.find_file(file_name.split(b"\0", 1)[0].decode("latin-1"))
        if name is None:
            return BAD_VALUE, {}
        self._starting = (name, self._t + self.program_start_delay)
        if self.program_start_delay <= 0:
            self._begin(name)
        return OK, {}

    def _stop_program(self) -> Reply:
        if self.program is None:
            return NO_PROGRAM, {}
        self.program, self.program_name = None, ""
        self._reset_devices()
        return OK, {}

    def _play_sound_file(self, loop: int, file_name: bytes) -> Reply:
        name = file_name.split(b"\0", 1)[0].decode("latin-1")
        return (OK if name in self.sounds else BAD_VALUE), {}

    def _play_tone(self, frequency: int, duration: int) -> Reply:
        self.tones.append((frequency, duration))
        return OK, {}

    def _set_output_state(self, port: int, **state: int) -> Reply:
        ports = range(3) if port == 0xFF else [port] if port < 3 else []
        if not ports:
            return BAD_VALUE, {}
        for p in ports:
            self.outputs.set_output_state(p, **state)
        return OK, {}

    def _set_input_mode(self, port: int, sensor_type: int, sensor_mode: int) -> Reply:
        if port >= 4:
            return BAD_VALUE, {}
        self.inputs.set_input_mode(port, sensor_type, sensor_mode, self._t)
        return OK, {}

    def _get_output_state(self, port: int) -> Reply:
        if port >= 3:
            return BAD_VALUE, {}
        return OK, self.outputs.motors[port].state(port)

    def _get_input_values(self, port: int) -> Reply:
        if port >= 4:
            return BAD_VALUE, {}
        return OK, self.inputs.values(port, self._t)

    def _reset_input_scaled_value(self, port: int) -> Reply:
        if port >= 4:
            return BAD_VALUE, {}
        self.inputs.reset_input_scaled_value(port)
        return OK, {}

    def _message_write(self, inbox: int, message_size: int, message: bytes) -> Reply:
        if not 0 < message_size <= MAX_MESSAGE or message[message_size - 1:message_size] != b"\0":
            return BAD_VALUE, {}
        if inbox >= MAILBOXES:
            return BAD_MAILBOX, {}
        if self.program is None:
            return NO_PROGRAM, {}
        self.post(inbox, message[:message_size])
        return OK, {}

    def _reset_motor_position(self, port: int, relative: int) -> Reply:
        if port >= 3:
            return BAD_VALUE, {}
        self.outputs.reset_motor_position(port, bool(relative))
        return OK, {}

    def _get_battery_level(self) -> Reply:
        return OK, {"voltage": max(0, int(self.outputs.battery_mv))}

    def _stop_sound_playback(self) -> Reply:
        return OK, {}

    def _keep_alive(self) -> Reply:
        self._sleep_at = self._t + self.sleep_minutes * 60
        return OK, {"sleep_time_limit": self.sleep_minutes * 60_000}

    def _ls_get_status(self, port: int) -> Reply:
        if port >= 4:
            return BAD_VALUE, {}
        status = self.inputs.ls_status(port, self._t)
        ready = len(self.inputs.ports[port].ls_buffer) if status == OK else 0
        return status, {"bytes_ready": ready}

    def _ls_write(self, port: int, tx_data_length: int, rx_data_length: int,
                  tx_data: bytes) -> Reply:
        if port >= 4:
            return BAD_VALUE, {}
        if tx_data_length > 16:
            return 0xED, {}
        return self.inputs.ls_write(port, tx_data, rx_data_length, self._t), {}

    def _ls_read(self, port: int) -> Reply:
        if port >= 4:
            return BAD_VALUE, {}
        status, data = self.inputs.ls_read(port, self._t)
        return status, {"rx_data": data}

    def _get_current_program_name(self) -> Reply:
        if self.program is None:
            return NO_PROGRAM, {}
        return OK, {"file_name": self.program_name.encode("latin-1")}

    def _message_read(self, remote_inbox: int, local_inbox: int, remove: int) -> Reply:
        echo = {"local_inbox": local_inbox}
        if self.program is None:
            return NO_PROGRAM, echo
        if remote_inbox >= MAILBOXES:
            return BAD_MAILBOX, echo
        queue = self.mailboxes[remote_inbox]
        if not queue:
            return EMPTY, echo
        message = queue.popleft() if remove else queue[0]
        return OK, {**echo, "message": message}

    # -- for tests and benchmarks ------------------------------------------------------

    def arrivals_of(self, command: Command | str) -> list[int]:
        """Wall-clock ns at which telegrams of one command reached the firmware."""
        opcode = codec.command(command).opcode if isinstance(command, str) else command.opcode
        with self.lock:
            return [t for t, tg in self.arrivals if len(tg) > 1 and tg[1] == opcode]


def read_journal(path: str, command: str | None = None) -> list[int]:
    """Arrival times (wall ns) a brick wrote with ``journal=path``, of one command or all."""
    opcode = None if command is None else codec.command(command).opcode
    with open(path) as f:
        rows = [line.split() for line in f if line.strip()]
    return [int(t) for t, h in rows
            if opcode is None or (len(h) >= 4 and int(h[2:4], 16) == opcode)]
