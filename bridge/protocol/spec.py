"""The direct-command spec as data: one table drives encode, decode and checks.

Each row is one command of LEGO's "Direct Commands" document (plus the two
system commands every client sends), with the spec's field order, sizes and
ranges. Field names are the spec's names in snake_case.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .enums import Mode, RegulationMode, RunState, SensorMode, SensorType
from .fields import Address, Data, Field, Name, boolean, length, sint, uint

DIRECT, SYSTEM, REPLY = 0x00, 0x01, 0x02
NO_REPLY = 0x80
MAX_TELEGRAM = 64  # bytes, type byte included, Bluetooth length prefix excluded
MAX_MESSAGE = 59  # mailbox message bytes, NUL included
LS_BUFFER = 16  # bytes per LS (I2C) transfer

OUTPUT_NAMES = (("A", 0), ("B", 1), ("C", 2))
INPUT_NAMES = (("S1", 0), ("S2", 1), ("S3", 2), ("S4", 3))


def output_port(all_: bool = False) -> Field:
    aliases = (*OUTPUT_NAMES, ("ALL", 0xFF)) if all_ else OUTPUT_NAMES
    return uint("port", lo=0, hi=2, aliases=aliases)


def input_port() -> Field:
    return uint("port", lo=0, hi=3, aliases=INPUT_NAMES)


def file_name() -> Field:
    return Name("file_name", 20)


@dataclass(frozen=True)
class Command:
    opcode: int
    name: str
    spec_name: str
    request: tuple[Field, ...] = ()
    reply: tuple[Field, ...] = ()
    system: bool = False
    reply_default: bool = True  # False: sent as 0x80 unless a reply is asked for
    short_error: frozenset[int] = frozenset()  # statuses answered with 3 bytes only
    request_size: int = field(init=False)
    reply_size: int = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "request_size", 2 + sum(f.size for f in self.request))
        object.__setattr__(self, "reply_size", 3 + sum(_width(f) for f in self.reply))

    def __repr__(self) -> str:
        return f"<Command 0x{self.opcode:02X} {self.name}>"

    @property
    def type_byte(self) -> int:
        return SYSTEM if self.system else DIRECT

    @property
    def fields(self) -> list[str]:
        return [f.name for f in self.request if not f.hidden]

    @property
    def reply_fields(self) -> list[str]:
        return [f.name for f in self.reply if not f.hidden]


def _width(f: Field) -> int:
    return f.pad if isinstance(f, Data) and f.pad else f.size


def _message(pad: int = 0) -> tuple[Field, Field]:
    return (
        length("message_size", of="message"),
        Data("message", MAX_MESSAGE, length="message_size", pad=pad, nul=True),
    )


_OUTPUT_STATE = (
    sint("power", lo=-100, hi=100),
    uint("mode", enum=Mode),
    uint("regulation_mode", enum=RegulationMode, default=0),
    sint("turn_ratio", lo=-100, hi=100, default=0),
    uint("run_state", enum=RunState),
    uint("tacho_limit", 4, default=0),
)

COMMANDS: tuple[Command, ...] = (
    Command(0x00, "start_program", "STARTPROGRAM", (file_name(),)),
    Command(0x01, "stop_program", "STOPPROGRAM"),
    Command(0x02, "play_sound_file", "PLAYSOUNDFILE",
            (boolean("loop", default=False), file_name()), reply_default=False),
    Command(0x03, "play_tone", "PLAYTONE",
            (uint("frequency", 2, 200, 14000), uint("duration", 2)), reply_default=False),
    Command(0x04, "set_output_state", "SETOUTPUTSTATE",
            (output_port(all_=True), *_OUTPUT_STATE), reply_default=False),
    Command(0x05, "set_input_mode", "SETINPUTMODE",
            (input_port(), uint("sensor_type", enum=SensorType),
             uint("sensor_mode", enum=SensorMode, open_enum=True, default=0)),
            reply_default=False),
    Command(0x06, "get_output_state", "GETOUTPUTSTATE", (output_port(),),
            (uint("port"), sint("power"), uint("mode"), uint("regulation_mode"),
             sint("turn_ratio"), uint("run_state"), uint("tacho_limit", 4),
             sint("tacho_count", 4), sint("block_tacho_count", 4), sint("rotation_count", 4))),
    Command(0x07, "get_input_values", "GETINPUTVALUES", (input_port(),),
            (uint("port"), boolean("valid"), boolean("calibrated"), uint("sensor_type"),
             uint("sensor_mode"), uint("raw_value", 2), uint("normalized_value", 2),
             sint("scaled_value", 2), sint("calibrated_value", 2))),
    Command(0x08, "reset_input_scaled_value", "RESETINPUTSCALEDVALUE", (input_port(),)),
    # boxes 0-19: cCmdMessageWrite takes any of the 20 queues (10-19 plant a response)
    Command(0x09, "message_write", "MESSAGEWRITE", (uint("inbox", lo=0, hi=19), *_message())),
    Command(0x0A, "reset_motor_position", "RESETMOTORPOSITION",
            (output_port(), boolean("relative", default=False))),
    Command(0x0B, "get_battery_level", "GETBATTERYLEVEL", (), (uint("voltage", 2),)),
    Command(0x0C, "stop_sound_playback", "STOPSOUNDPLAYBACK"),
    Command(0x0D, "keep_alive", "KEEPALIVE", (), (uint("sleep_time_limit", 4),)),
    Command(0x0E, "ls_get_status", "LSGETSTATUS", (input_port(),), (uint("bytes_ready"),),
            short_error=frozenset({0xC0})),
    Command(0x0F, "ls_write", "LSWRITE",
            (input_port(), length("tx_data_length", of="tx_data"),
             uint("rx_data_length", lo=0, hi=LS_BUFFER, default=0),
             Data("tx_data", LS_BUFFER, length="tx_data_length"))),
    Command(0x10, "ls_read", "LSREAD", (input_port(),),
            (length("bytes_read", of="rx_data", hidden=False),
             Data("rx_data", LS_BUFFER, length="bytes_read", pad=LS_BUFFER)),
            short_error=frozenset({0xC0})),
    Command(0x11, "get_current_program_name", "GETCURRENTPROGRAMNAME", (), (file_name(),)),
    Command(0x13, "message_read", "MESSAGEREAD",
            (uint("remote_inbox", lo=0, hi=19), uint("local_inbox", lo=0, hi=9, default=0),
             boolean("remove", default=False)),
            (uint("local_inbox"), *_message(pad=MAX_MESSAGE))),
    Command(0x88, "get_firmware_version", "GET_FIRMWARE_VERSION", (),
            (uint("protocol_minor"), uint("protocol_major"),
             uint("firmware_minor"), uint("firmware_major")), system=True),
    Command(0x9B, "get_device_info", "GET_DEVICE_INFO", (),
            (Name("brick_name", 15, filename=False), Address("bt_address", 7),
             uint("signal_strength", 4), uint("free_flash", 4)), system=True),
)

BY_NAME: dict[str, Command] = {c.name: c for c in COMMANDS}
BY_OPCODE: dict[tuple[int, int], Command] = {(c.type_byte, c.opcode): c for c in COMMANDS}
DIRECT_COMMANDS = tuple(c.name for c in COMMANDS if not c.system)
