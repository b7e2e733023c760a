"""The simulated brick: LEGO firmware 1.29's answer to every telegram.

``SimBrick.handle(telegram)`` is the firmware's command interpreter: it takes
a telegram as it arrived (no Bluetooth prefix) and returns the reply the real
brick sends, byte-exact in length and layout, or None where the brick sends
nothing (0x80/0x81 telegrams, reply telegrams, unknown types). Semantics and
their sources are in research/nxt.md §2 and docs/fidelity.md; see outputs.py,
inputs.py, runner.py (which program runs, and when) and vm/ (the .rxe it runs).
"""

from __future__ import annotations

import threading
import zlib
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

from ..protocol import codec
from ..protocol.spec import DIRECT, MAX_MESSAGE, NO_REPLY, REPLY, SYSTEM, Command
from ..protocol.status import Status
from ..protocol.vocab import MAILBOXES, QUEUE_DEPTH
from .clock import Clock
from .flash import Flash
from .inputs import ColourSensor, Inputs, Ultrasonic
from .outputs import TICK, Outputs
from .programs import SOUND_SECONDS, SOUNDS, find_file, preload, shipped
from .runner import Program, Runner
from .system import System
from .vm.vm import BUDGET

OK, NO_PROGRAM, BAD_VALUE, BAD_MAILBOX, EMPTY = (
    Status.SUCCESS, Status.NO_ACTIVE_PROGRAM, Status.OUT_OF_RANGE, Status.ILLEGAL_MAILBOX,
    Status.EMPTY_MAILBOX)
UNKNOWN_OPCODE = Status.UNKNOWN_OPCODE
MESSAGE_READ = codec.command("message_read").opcode
SLEEP_STEPS_MIN = (0, 2, 5, 10, 30, 60)

# Commands the firmware runs only when a reply is asked for (cCmdHandleRemoteCommands
# wraps them in "if (SendResponse == TRUE)"): sent as 0x80 they do nothing at all.
QUERY_ONLY = frozenset({"get_output_state", "get_input_values", "get_battery_level",
                        "ls_get_status", "ls_read", "get_current_program_name",
                        "message_read"})

Reply = tuple[int, dict[str, Any]]


def address_for(name: str) -> bytes:
    """A stable LEGO-OUI Bluetooth address (00:16:53:…) derived from the name."""
    return bytes((0x00, 0x16, 0x53)) + zlib.crc32(name.encode()).to_bytes(4, "little")[:3]


def colour_ports(text: str) -> list[int]:
    """``"1,3"`` (sensor ports 1..4, or S1..S4) as port indexes; ValueError otherwise."""
    ports = []
    for item in filter(None, (t.strip().upper().removeprefix("S") for t in text.split(","))):
        if item not in ("1", "2", "3", "4"):
            raise ValueError(f"color={text}: {item!r} is not a sensor port (1..4)")
        ports.append(int(item) - 1)
    return ports


class SimBrick:
    def __init__(self, name: str = "NXT", *, clock: Clock | None = None,
                 address: bytes | None = None, battery_mv: float = 9000,
                 sleep_minutes: int = 10, program_start_delay: float = 0.005,
                 programs: Mapping[str, bytes] | None = None,
                 sounds: tuple[str, ...] = SOUNDS, ultrasonic_port: int | None = 3,
                 journal: str | None = None, flash: Flash | None = None,
                 budget: int = BUDGET, color: str = "") -> None:
        """``color``: the sensor ports (1..4, comma-separated, as a sim: URL's
        ``?color=3``) with an NXT 2.0 colour sensor plugged in, seeing white;
        ``flash``: the files it holds (default: the shipped programs, programs.py);
        ``programs``: files stored into it, replacing those of the same name (ValueError
        if one cannot be); ``budget``: the VM's instructions per 1 ms tick."""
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
        self.colour: dict[int, ColourSensor] = {}  # port index -> the sensor plugged in
        for port in colour_ports(color):
            self.colour[port] = ColourSensor()
            self.inputs.plug_colour(port, self.colour[port])
        self.mailboxes: list[deque[bytes]] = [deque() for _ in range(MAILBOXES)]
        self.dropped = [0] * MAILBOXES  # messages the full queues lost (oldest first)
        flash = flash if flash is not None else Flash(shipped())
        preload(flash, programs or {})
        self.system = System(self, flash)  # system commands, IO maps and the flash
        self.budget = budget
        self.sounds = sounds
        self.runner = Runner(self, program_start_delay)
        self.sound_until = 0.0  # the sound module plays until then (inf: a loop)
        self.sleep_minutes = sleep_minutes
        self.awake = True
        self.tones: deque[tuple[int, int]] = deque(maxlen=100)  # (Hz, ms) played
        self.sound_files: deque[str] = deque(maxlen=100)  # sound files played
        self.arrivals: deque[tuple[int, bytes]] = deque(maxlen=100_000)
        self.lock = threading.RLock()
        self._t = self.clock.now()
        self._ticked = self._t  # the motors have been simulated up to here
        self._sleep_from = self._t  # the sleep timer was last reset then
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
                self._settle(self._t)
                return reply
            cmd, wire = codec.decode_request(telegram)
            quiet = bool(telegram[0] & NO_REPLY)
            if cmd is None:
                status, fields, reply_cmd = UNKNOWN_OPCODE, {}, None
            elif quiet and cmd.name in QUERY_ONLY:
                return None
            else:
                status, fields = self._handlers[cmd.name](**wire)
                reply_cmd = cmd
            self._settle(self._t)  # what the command started in this tick
            if quiet:
                return None
            if reply_cmd is None:
                return bytes((0x02, telegram[1], status))
            return codec.encode_reply(reply_cmd, status, **fields)

    def advance(self) -> None:
        """Run the firmware up to the clock's present."""
        with self.lock:
            now = self.clock.now()
            self._settle(now)
            if self.sleep_minutes and now >= self._sleep_from + self.sleep_minutes * 60:
                self.awake = False  # the brick switched itself off (c_ui.c cUiCtrl)

    def _settle(self, now: float) -> None:
        """Up to ``now``: the program acts, and the runner's phases end in order, each with
        the motors and LS channels simulated up to its moment."""
        while True:
            self.runner.step(now)
            due = self.runner.due
            if due is None or due > now:
                break
            self.simulate_to(due)
            self.runner.fire(due)
        self.simulate_to(now)

    def simulate_to(self, t: float) -> None:
        """Motors tick every millisecond up to ``t``; LS transfers that are done complete
        (the modules m_sched.c runs before the VM, which calls this each tick it runs)."""
        # Whole ticks only; the remainder carries over to the next call (1e-6: float slack).
        ticks = int((t - self._ticked) / TICK + 1e-6)
        for _ in range(ticks):
            if not self.outputs.busy():
                break
            self.outputs.tick()
        self._ticked = (self._ticked + ticks * TICK if self.outputs.busy()
                        else max(self._ticked, t))
        self._t = max(self._t, t)
        self.inputs.tick(t)

    def wake(self) -> None:
        """Press the orange button: the brick is on again, like after a power cycle."""
        with self.lock:
            self.awake, self._sleep_from = True, self.clock.now()

    def _reply(self, telegram: bytes) -> None:
        """A reply telegram: only a slave's MESSAGEREAD reply is acted on (research §2.3).

        cCmdHandleRemoteCommands queues it in local queue q when its status is not an
        error (below 0x80), 0 < size <= 59 and the data ends in NUL; anything else is
        dropped silently.
        """
        if len(telegram) < 5 or telegram[1] != MESSAGE_READ or telegram[2] >= 0x80:
            return
        box, size = telegram[3], telegram[4]
        data = telegram[5:5 + size]
        if (self.runner.active and box < MAILBOXES and 0 < size <= MAX_MESSAGE
                and len(data) == size and data[-1] == 0):
            self.post(box, data)
            self._settle(self._t)

    # -- mailboxes, programs, sound: what the runner and the commands use ------------

    @property
    def now(self) -> float:
        """The firmware's present: the moment it is simulating (behind the clock while it
        catches up with events, e.g. when a program starts)."""
        return self._t

    @property
    def program(self) -> Program | None:
        """The active program as of the clock's present (an ``RxeProgram``, for tests)."""
        self.advance()
        return self.runner.program

    @property
    def program_name(self) -> str:
        self.advance()
        return self.runner.name

    def post(self, box: int, message: bytes) -> None:
        """Queue a message (NUL included) the way cCmdMessageWrite does: drop the oldest."""
        queue = self.mailboxes[box]
        if len(queue) >= QUEUE_DEPTH:
            queue.popleft()
            self.dropped[box] += 1
        queue.append(message)

    def clear_queues(self) -> None:
        """The 20 queues live in the program's pool: made empty at activation, gone at its
        end (c_cmd.c cCmdActivateProgram, cCmdDeactivateProgram)."""
        for box in self.mailboxes:
            box.clear()

    def reset_devices(self, t: float) -> None:
        """c_cmd.c cCmdResetDevices: outputs, inputs and LS channels back to defaults."""
        self.outputs.reset_all()
        self.inputs.reset_all(t)

    def stop_sound(self) -> None:
        self.sound_until = self._t

    def reset_sleep_timer(self, t: float) -> None:
        """UI_RESET_SLEEP_TIMER (KEEPALIVE, a program's KeepAlive, a start)."""
        self._sleep_from = max(self._sleep_from, t)

    def play_tone(self, frequency: int, duration: int, loop: bool = False) -> None:
        self.tones.append((frequency, duration))
        self.sound_until = float("inf") if loop else self._t + duration / 1000

    def play_sound_file(self, name: str, loop: bool = False) -> bool:
        """Play one of the firmware's sound files (FINDFIRST of ``name``); False if none."""
        found = find_file(name, list(self.sounds))
        if found is None:
            return False
        self.sound_files.append(found)
        self.sound_until = float("inf") if loop else self._t + SOUND_SECONDS.get(found, 0.0)
        return True

    def run_from_menu(self, name: str) -> bool:
        """A user picks ``name`` in the brick's menu and presses the orange button: a run
        the UI owns, so a STARTPROGRAM meanwhile waits for it instead of being lost.
        False when the file is missing or the UI is busy."""
        with self.lock:
            self.advance()
            ok = self.system.find_file(name) is not None and self.runner.run_from_menu(
                name, self._t)
            self._settle(self._t)
            return ok

    # -- one method per command: wire fields in, (status, reply fields) out ----------

    def _start_program(self, file_name: bytes) -> Reply:
        """RC_START_PROGRAM: FINDFIRST, then only a request to the UI (runner.py)."""
        name = file_name.split(b"\0", 1)[0].decode("latin-1")
        if self.system.find_file(name) is None:  # a file that is no program: the UI's error
            return BAD_VALUE, {}
        self.runner.request_start(name, self._t)
        return OK, {}

    def _stop_program(self) -> Reply:
        return (OK if self.runner.stop(self._t) else NO_PROGRAM), {}

    def _play_sound_file(self, loop: int, file_name: bytes) -> Reply:
        ok = self.play_sound_file(file_name.split(b"\0", 1)[0].decode("latin-1"), bool(loop))
        return (OK if ok else BAD_VALUE), {}

    def _play_tone(self, frequency: int, duration: int) -> Reply:
        self.play_tone(frequency, duration)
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
        if not self.runner.active:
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
        self.stop_sound()
        return OK, {}

    def _keep_alive(self) -> Reply:
        self.reset_sleep_timer(self._t)
        return OK, {"sleep_time_limit": self.sleep_minutes * 60_000}

    def _ls_get_status(self, port: int) -> Reply:
        if port >= 4:
            return BAD_VALUE, {}
        # the count byte is cCmdLSCalcBytesReady whatever the status
        return (self.inputs.ls_status(port, self._t),
                {"bytes_ready": self.inputs.ports[port].bytes_ready})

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
        status, data, count = self.inputs.ls_read(port, self._t)
        return status, {"bytes_read": count, "rx_data": data}

    def _get_current_program_name(self) -> Reply:
        if not self.runner.active:
            return NO_PROGRAM, {}
        return OK, {"file_name": self.program_name.encode("latin-1")}

    def _message_read(self, remote_inbox: int, local_inbox: int, remove: int) -> Reply:
        echo = {"local_inbox": local_inbox}
        if not self.runner.active:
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
