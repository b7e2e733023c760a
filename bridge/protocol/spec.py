"""The protocol as data: one table drives encode, decode and checks.

Each row is one command of LEGO's communication protocol: the direct commands
(LEGO's "Direct Commands" document, appendix 2 of the Bluetooth Developer Kit)
and the system commands (appendix 1: files, modules and IO maps, the brick's
name and flash), with the spec's field order, sizes and ranges. Field names are
the spec's names in snake_case. Layouts and reply lengths of the system
commands follow the firmware (c_comm.c ``cCommInterpreteCmd``), summarised in
research/system-commands.md §2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .enums import Mode, RegulationMode, RunState, SensorMode, SensorType
from .fields import Address, Const, Data, Field, Name, boolean, length, sint, uint
from .vocab import ALL_MOTORS, MAILBOXES, MOTOR_PORTS, SENSOR_PORTS

DIRECT, SYSTEM, REPLY = 0x00, 0x01, 0x02
NO_REPLY = 0x80
MAX_TELEGRAM = 64  # bytes, type byte included, Bluetooth length prefix excluded (any link)
# The most a telegram (or its reply) may hold on each link: the firmware's buffers,
# SIZE_OF_USBBUF and SIZE_OF_BTBUF in c_comm.iom (research/system-commands.md §4).
TELEGRAM_LIMITS = {"usb": 64, "bluetooth": 128}
MAX_MESSAGE = 59  # mailbox message bytes, NUL included
MESSAGE_TEXT = MAX_MESSAGE - 1  # what a caller gives: the NUL is added
LS_BUFFER = 16  # bytes per LS (I2C) transfer
MAX_HANDLES = 16  # loader handles, shared by every link and the VM (modules.h)
BT_BODY = TELEGRAM_LIMITS["bluetooth"]
BOOT_STRING = b"Let's dance: SAMBA"  # c_comm.c BootString: the 18 bytes BOOT compares

OUTPUT_NAMES = tuple((name, port) for port, name in enumerate(MOTOR_PORTS))
INPUT_NAMES = tuple((name, port) for port, name in enumerate(SENSOR_PORTS))


def output_port(all_: bool = False) -> Field:
    aliases = (*OUTPUT_NAMES, ("ALL", ALL_MOTORS)) if all_ else OUTPUT_NAMES
    return uint("port", lo=0, hi=len(MOTOR_PORTS) - 1, aliases=aliases)


def input_port() -> Field:
    return uint("port", lo=0, hi=len(SENSOR_PORTS) - 1, aliases=INPUT_NAMES)


def file_name(strict: bool = True, name: str = "file_name") -> Field:
    """A 20-byte ASCIIZ name. ``strict``: the 15.3 convention (new files, programs);
    else any name the loader accepts (at most 19 characters: existing files, patterns)."""
    return Name(name, 20, filename=strict)


def handle() -> Field:
    return uint("handle", lo=0, hi=MAX_HANDLES - 1)


def _opened(reply_size: str = "") -> tuple[Field, ...]:
    """A reply of a loader request: the handle, and a u32 when ``reply_size`` names it."""
    return (handle(), uint(reply_size, 4)) if reply_size else (handle(),)


def _found(name: str = "file_name") -> tuple[Field, ...]:
    return (handle(), file_name(strict=False, name=name), uint("file_size", 4))


def _module() -> tuple[Field, ...]:
    return (handle(), file_name(strict=False, name="module_name"), uint("module_id", 4),
            uint("module_size", 4), uint("io_map_size", 2))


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
    destructive: bool = False  # erases the flash or the firmware, or unpairs: opt-in only
    reply_data: str = ""  # the request field that adds that many bytes to the reply
    request_size: int = field(init=False)  # without a trailing rest-of-telegram field
    reply_size: int = field(init=False)  # the same; for READ-like replies the least

    def __post_init__(self) -> None:
        object.__setattr__(self, "request_size", 2 + sum(_width(f) for f in self.request))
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
    return f.width if isinstance(f, Data) else f.size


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
            (uint("port"), sint("power"), uint("mode", enum=Mode),
             uint("regulation_mode", enum=RegulationMode), sint("turn_ratio"),
             uint("run_state", enum=RunState), uint("tacho_limit", 4),
             sint("tacho_count", 4), sint("block_tacho_count", 4), sint("rotation_count", 4))),
    Command(0x07, "get_input_values", "GETINPUTVALUES", (input_port(),),
            (uint("port"), boolean("valid"), boolean("calibrated"),
             uint("sensor_type", enum=SensorType), uint("sensor_mode", enum=SensorMode),
             uint("raw_value", 2), uint("normalized_value", 2),
             sint("scaled_value", 2), sint("calibrated_value", 2))),
    Command(0x08, "reset_input_scaled_value", "RESETINPUTSCALEDVALUE", (input_port(),)),
    # boxes 0-19: cCmdMessageWrite takes any of the 20 queues (10-19 plant a response)
    Command(0x09, "message_write", "MESSAGEWRITE",
            (uint("inbox", lo=0, hi=MAILBOXES - 1), *_message())),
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
            (uint("remote_inbox", lo=0, hi=MAILBOXES - 1),
             uint("local_inbox", lo=0, hi=9, default=0),
             boolean("remove", default=False)),
            (uint("local_inbox"), *_message(pad=MAX_MESSAGE))),
    # -- system commands (type 0x01) --
    Command(0x80, "open_read", "OPEN_READ", (file_name(strict=False),), _opened("file_size"),
            system=True),
    Command(0x81, "open_write", "OPEN_WRITE", (file_name(), uint("file_size", 4)), _opened(),
            system=True),
    Command(0x82, "read", "READ", (handle(), uint("bytes_to_read", 2)),
            (handle(), length("bytes_read", of="data", hidden=False, size=2),
             Data("data", BT_BODY - 6, length="bytes_read", rest=True)),
            system=True, reply_data="bytes_to_read"),
    Command(0x83, "write", "WRITE", (handle(), Data("data", BT_BODY - 3, rest=True)),
            (handle(), uint("bytes_written", 2)), system=True),
    Command(0x84, "close", "CLOSE", (handle(),), _opened(), system=True),
    Command(0x85, "delete", "DELETE", (file_name(strict=False),), (file_name(strict=False),),
            system=True),
    Command(0x86, "find_first", "FIND_FIRST", (file_name(strict=False),), _found(),
            system=True),
    Command(0x87, "find_next", "FIND_NEXT", (handle(),), _found(), system=True),
    Command(0x88, "get_firmware_version", "GET_FIRMWARE_VERSION", (),
            (uint("protocol_minor"), uint("protocol_major"),
             uint("firmware_minor"), uint("firmware_major")), system=True),
    Command(0x89, "open_write_linear", "OPEN_WRITE_LINEAR", (file_name(), uint("file_size", 4)),
            _opened(), system=True),
    Command(0x8B, "open_write_data", "OPEN_WRITE_DATA", (file_name(), uint("file_size", 4)),
            _opened(), system=True),
    Command(0x8C, "open_append_data", "OPEN_APPEND_DATA", (file_name(strict=False),),
            _opened("available_size"), system=True),
    # Not in the BDK; the firmware's "new cmd for datalogging" (c_loader.iom CROPDATAFILE).
    Command(0x8D, "crop_data_file", "CROP_DATA_FILE", (handle(),), _opened(), system=True),
    Command(0x90, "find_first_module", "REQUEST_FIRST_MODULE",
            (file_name(strict=False, name="module_name"),), _module(), system=True),
    Command(0x91, "find_next_module", "REQUEST_NEXT_MODULE", (handle(),), _module(),
            system=True),
    Command(0x92, "close_module_handle", "CLOSE_MODULE_HANDLE", (handle(),), _opened(),
            system=True),
    Command(0x94, "read_io_map", "READ_IO_MAP",
            (uint("module_id", 4), uint("offset", 2), uint("bytes_to_read", 2)),
            (uint("module_id", 4), length("bytes_read", of="data", hidden=False, size=2),
             Data("data", BT_BODY - 9, length="bytes_read", rest=True)),
            system=True, reply_data="bytes_to_read"),
    Command(0x95, "write_io_map", "WRITE_IO_MAP",
            (uint("module_id", 4), uint("offset", 2),
             length("bytes_to_write", of="data", size=2),
             Data("data", BT_BODY - 10, length="bytes_to_write")),
            (uint("module_id", 4), uint("bytes_written", 2)), system=True),
    Command(0x97, "boot", "BOOT", (Const("boot_string", len(BOOT_STRING) + 1, value=BOOT_STRING),),
            (Name("answer", 4, filename=False),), system=True, destructive=True),
    Command(0x98, "set_brick_name", "SET_BRICK_NAME", (Name("brick_name", 16, filename=False),),
            system=True),
    Command(0x9A, "get_bt_address", "GET_BT_ADDRESS", (), (Address("bt_address", 7),),
            system=True),
    Command(0x9B, "get_device_info", "GET_DEVICE_INFO", (),
            (Name("brick_name", 15, filename=False), Address("bt_address", 7),
             uint("signal_strength", 4), uint("free_flash", 4)), system=True),
    Command(0xA0, "delete_user_flash", "DELETE_USER_FLASH", system=True, destructive=True),
    Command(0xA1, "poll_command_length", "POLL_COMMAND_LENGTH",
            (uint("buffer_number", lo=0, hi=1),), (uint("buffer_number"), uint("command_length")),
            system=True),
    Command(0xA2, "poll_command", "POLL_COMMAND",
            (uint("buffer_number", lo=0, hi=1), uint("command_length")),
            (uint("buffer_number"), length("command_length", of="data", hidden=False),
             Data("data", BT_BODY - 5, length="command_length", rest=True)),
            system=True, reply_data="command_length"),
    Command(0xA4, "bluetooth_factory_reset", "BLUETOOTH_FACTORY_RESET", system=True,
            destructive=True),
)



BY_NAME: dict[str, Command] = {c.name: c for c in COMMANDS}
BY_OPCODE: dict[tuple[int, int], Command] = {(c.type_byte, c.opcode): c for c in COMMANDS}
DIRECT_COMMANDS = tuple(c.name for c in COMMANDS if not c.system)
SYSTEM_COMMANDS = tuple(c.name for c in COMMANDS if c.system)
# Opcodes of the system commands that erase the user flash (DELETE USER FLASH), the
# firmware (BOOT: SAM-BA) or the Bluetooth pairings (BLUETOOTH FACTORY RESET): a bridge
# refuses them, by name or as raw telegrams, unless explicitly allowed.
DESTRUCTIVE: frozenset[int] = frozenset(c.opcode for c in COMMANDS if c.destructive)
