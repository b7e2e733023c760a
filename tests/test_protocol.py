"""The protocol layer against byte vectors written by hand from LEGO's spec.

Sources: spec/nxt-direct-commands.txt (layouts, enumerations, the error list),
research/nxt.md §1.2, §2.2, §2.8 (reply lengths, error padding, 3-byte LS error
replies) and research/system-commands.md §2, §4, §5 (system commands: layouts,
reply lengths, per-link sizes, what nxt-python sends). Every vector below is
spelled out byte by byte.
"""

from __future__ import annotations

import json
from typing import Any

import pytest

from nxtfleet.bridge.client import Brick
from nxtfleet.bridge.link import Link, LinkTimeout, open_link
from nxtfleet.bridge.protocol import (
    BY_NAME,
    COMMANDS,
    DESTRUCTIVE,
    DIRECT_COMMANDS,
    STATUS,
    SYSTEM_COMMANDS,
    BrickFileExistsError,
    BrickFileNotFoundError,
    Deframer,
    EmptyMailboxError,
    Mode,
    NoActiveProgramError,
    PendingCommunicationError,
    ProtocolError,
    RegulationMode,
    RunState,
    SensorMode,
    SensorType,
    Status,
    StatusError,
    ValidationError,
    command,
    decode_reply,
    decode_request,
    describe,
    encode_reply,
    encode_request,
    expected_reply_length,
    frame,
    request_length,
    telegram_limit,
    wants_reply,
)
from nxtfleet.bridge.protocol.jsonio import dumps, reply_json
from nxtfleet.bridge.sim import registry


def h(text: str) -> bytes:
    """Bytes from spaced hex: h("02 13 00")."""
    return bytes.fromhex(text)


def name20(text: str) -> bytes:
    """A 20-byte NUL-padded ASCIIZ file name field."""
    return text.encode().ljust(20, b"\0")


# -- the command table ------------------------------------------------------------

SPEC_DIRECT = [
    (0x00, "start_program"), (0x01, "stop_program"), (0x02, "play_sound_file"),
    (0x03, "play_tone"), (0x04, "set_output_state"), (0x05, "set_input_mode"),
    (0x06, "get_output_state"), (0x07, "get_input_values"),
    (0x08, "reset_input_scaled_value"), (0x09, "message_write"),
    (0x0A, "reset_motor_position"), (0x0B, "get_battery_level"),
    (0x0C, "stop_sound_playback"), (0x0D, "keep_alive"), (0x0E, "ls_get_status"),
    (0x0F, "ls_write"), (0x10, "ls_read"), (0x11, "get_current_program_name"),
    (0x13, "message_read"),
]


# The system commands c_comm.c cCommInterpreteCmd answers (research/system-commands.md §2),
# less the internal OPEN READ LINEAR (0x8A, no reply of its own).
SPEC_SYSTEM = [
    (0x80, "open_read"), (0x81, "open_write"), (0x82, "read"), (0x83, "write"),
    (0x84, "close"), (0x85, "delete"), (0x86, "find_first"), (0x87, "find_next"),
    (0x88, "get_firmware_version"), (0x89, "open_write_linear"), (0x8B, "open_write_data"),
    (0x8C, "open_append_data"), (0x8D, "crop_data_file"), (0x90, "find_first_module"),
    (0x91, "find_next_module"), (0x92, "close_module_handle"), (0x94, "read_io_map"),
    (0x95, "write_io_map"), (0x97, "boot"), (0x98, "set_brick_name"), (0x9A, "get_bt_address"),
    (0x9B, "get_device_info"), (0xA0, "delete_user_flash"), (0xA1, "poll_command_length"),
    (0xA2, "poll_command"), (0xA4, "bluetooth_factory_reset"),
]


def test_table_has_every_direct_and_system_command() -> None:
    assert [(c.opcode, c.name) for c in COMMANDS if not c.system] == SPEC_DIRECT
    assert len(DIRECT_COMMANDS) == 19
    assert [(c.opcode, c.name) for c in COMMANDS if c.system] == SPEC_SYSTEM
    assert tuple(name for _, name in SPEC_SYSTEM) == SYSTEM_COMMANDS
    assert all(c.type_byte == 0x01 and c.reply_default for c in COMMANDS if c.system)


def test_destructive_commands_are_flagged_and_give_the_opcode_set() -> None:
    flagged = {c.name for c in COMMANDS if c.destructive}
    assert flagged == {"delete_user_flash", "boot", "bluetooth_factory_reset"}
    assert frozenset({0xA0, 0x97, 0xA4}) == DESTRUCTIVE
    assert all(BY_NAME[n].system for n in flagged)


REPLY_SIZES = {  # research/nxt.md §2.2 / §2.8, bracketed totals
    "start_program": 3, "stop_program": 3, "play_sound_file": 3, "play_tone": 3,
    "set_output_state": 3, "set_input_mode": 3, "get_output_state": 25,
    "get_input_values": 16, "reset_input_scaled_value": 3, "message_write": 3,
    "reset_motor_position": 3, "get_battery_level": 5, "stop_sound_playback": 3,
    "keep_alive": 7, "ls_get_status": 4, "ls_write": 3, "ls_read": 20,
    "get_current_program_name": 23, "message_read": 64, "get_firmware_version": 7,
    "get_device_info": 33,
    # system commands (research/system-commands.md §2, bracketed); READ, READ IO MAP and
    # POLL COMMAND add the bytes asked for to these
    "open_read": 8, "open_write": 4, "read": 6, "write": 6, "close": 4, "delete": 23,
    "find_first": 28, "find_next": 28, "open_write_linear": 4, "open_write_data": 4,
    "open_append_data": 8, "crop_data_file": 4, "find_first_module": 34,
    "find_next_module": 34, "close_module_handle": 4, "read_io_map": 9, "write_io_map": 9,
    "boot": 7, "set_brick_name": 3, "get_bt_address": 10, "delete_user_flash": 3,
    "poll_command_length": 5, "poll_command": 5, "bluetooth_factory_reset": 3,
}


@pytest.mark.parametrize("name", sorted(REPLY_SIZES))
def test_reply_sizes(name: str) -> None:
    assert BY_NAME[name].reply_size == REPLY_SIZES[name]
    # a success reply with every field zero has exactly that length
    assert len(encode_reply(BY_NAME[name])) == REPLY_SIZES[name]


# -- requests ---------------------------------------------------------------------

REQUESTS: list[tuple[str, dict[str, Any], bytes]] = [
    ("start_program", {"file_name": "echo.rxe"}, h("00 00") + name20("echo.rxe")),
    ("stop_program", {}, h("00 01")),
    ("play_sound_file", {"loop": True, "file_name": "! Click.rso"},
     h("80 02 01") + name20("! Click.rso")),
    ("play_sound_file", {"file_name": "Woops.rso"}, h("80 02 00") + name20("Woops.rso")),
    ("play_tone", {"frequency": 440, "duration": 200}, h("80 03 b8 01 c8 00")),
    ("play_tone", {"frequency": 14000, "duration": 65535}, h("80 03 b0 36 ff ff")),
    ("set_output_state", {"port": "B", "power": -100, "mode": "MOTORON",
                          "regulation_mode": "IDLE", "turn_ratio": -5, "run_state": "RUNNING",
                          "tacho_limit": 0x04030201},
     h("80 04 01 9c 01 00 fb 20 01 02 03 04")),
    ("set_output_state", {"port": "ALL", "power": 75, "mode": ["MOTORON", "REGULATED"],
                          "regulation_mode": "REGULATION_MODE_MOTOR_SYNC", "turn_ratio": 100,
                          "run_state": "MOTOR_RUN_STATE_RAMPUP", "tacho_limit": 360},
     h("80 04 ff 4b 05 02 64 10 68 01 00 00")),
    ("set_output_state", {"port": 2, "power": 0, "mode": "MOTORON|BRAKE|REGULATED",
                          "regulation_mode": "MOTOR_SPEED", "run_state": "RAMPDOWN"},
     h("80 04 02 00 07 01 00 40 00 00 00 00")),
    ("set_input_mode", {"port": "S1", "sensor_type": "SWITCH", "sensor_mode": "BOOLEANMODE"},
     h("80 05 00 01 20")),
    ("set_input_mode", {"port": 3, "sensor_type": "LOWSPEED_9V", "sensor_mode": "RAW"},
     h("80 05 03 0b 00")),
    ("set_input_mode", {"port": "S2", "sensor_type": 0x05, "sensor_mode": 0x80 | 0x1F},
     h("80 05 01 05 9f")),
    ("get_output_state", {"port": "A"}, h("00 06 00")),
    ("get_input_values", {"port": "S4"}, h("00 07 03")),
    ("reset_input_scaled_value", {"port": 1}, h("00 08 01")),
    ("message_write", {"inbox": 1, "message": "hello"}, h("00 09 01 06 68 65 6c 6c 6f 00")),
    ("message_write", {"inbox": 9, "message": b"\x00\xff"}, h("00 09 09 03 00 ff 00")),
    ("message_write", {"inbox": 19, "message": "ok"}, h("00 09 13 03 6f 6b 00")),
    ("message_write", {"inbox": 0, "message": ""}, h("00 09 00 01 00")),
    ("reset_motor_position", {"port": "C", "relative": True}, h("00 0a 02 01")),
    ("reset_motor_position", {"port": 0}, h("00 0a 00 00")),
    ("get_battery_level", {}, h("00 0b")),
    ("stop_sound_playback", {}, h("00 0c")),
    ("keep_alive", {}, h("00 0d")),
    ("ls_get_status", {"port": "S4"}, h("00 0e 03")),
    ("ls_write", {"port": "S4", "tx_data": bytes([0x02, 0x42]), "rx_data_length": 1},
     h("00 0f 03 02 01 02 42")),
    ("ls_write", {"port": 0, "tx_data": bytes([0x02, 0x41, 0x02])}, h("00 0f 00 03 00 02 41 02")),
    ("ls_read", {"port": 2}, h("00 10 02")),
    ("get_current_program_name", {}, h("00 11")),
    # the spec's slave-read example, without its Bluetooth prefix 05 00
    ("message_read", {"remote_inbox": 10, "local_inbox": 0, "remove": True}, h("00 13 0a 00 01")),
    ("message_read", {"remote_inbox": 11, "local_inbox": 1, "remove": True}, h("00 13 0b 01 01")),
    ("message_read", {"remote_inbox": 19}, h("00 13 13 00 00")),
    ("get_firmware_version", {}, h("01 88")),
    ("get_device_info", {}, h("01 9b")),
    # system commands
    ("open_read", {"file_name": "prog.rxe"}, h("01 80") + name20("prog.rxe")),
    ("open_read", {"file_name": "a_file_of_19_chars."}, h("01 80") + name20("a_file_of_19_chars.")),
    # nxt-push's OPEN WRITE of a 300-byte prog.rxe (research §5)
    ("open_write", {"file_name": "prog.rxe", "file_size": 300},
     h("01 81") + name20("prog.rxe") + h("2c 01 00 00")),
    ("read", {"handle": 3, "bytes_to_read": 58}, h("01 82 03 3a 00")),
    ("read", {"handle": 15, "bytes_to_read": 0}, h("01 82 0f 00 00")),
    ("write", {"handle": 3, "data": h("01 02 03")}, h("01 83 03 01 02 03")),
    ("write", {"handle": 0, "data": b""}, h("01 83 00")),
    ("write", {"handle": 1, "data": bytes(61)}, h("01 83 01") + bytes(61)),  # 64 bytes
    ("close", {"handle": 15}, h("01 84 0f")),
    ("delete", {"file_name": "prog.rxe"}, h("01 85") + name20("prog.rxe")),
    ("find_first", {"file_name": "*.*"}, h("01 86") + name20("*.*")),
    ("find_next", {"handle": 2}, h("01 87 02")),
    ("open_write_linear", {"file_name": "pic.ric", "file_size": 0x01020304},
     h("01 89") + name20("pic.ric") + h("04 03 02 01")),
    ("open_write_data", {"file_name": "log.rdt", "file_size": 1000},
     h("01 8b") + name20("log.rdt") + h("e8 03 00 00")),
    ("open_append_data", {"file_name": "log.rdt"}, h("01 8c") + name20("log.rdt")),
    ("crop_data_file", {"handle": 1}, h("01 8d 01")),
    ("find_first_module", {"module_name": "*.mod"}, h("01 90") + name20("*.mod")),
    ("find_next_module", {"handle": 0}, h("01 91 00")),
    ("close_module_handle", {"handle": 0}, h("01 92 00")),
    # nxt-screenshot's first read of the display (research §5: 01 94 01 00 0A 00 off 20 00)
    ("read_io_map", {"module_id": 0x000A0001, "offset": 119, "bytes_to_read": 32},
     h("01 94 01 00 0a 00 77 00 20 00")),
    ("write_io_map", {"module_id": 0x00090001, "offset": 4, "data": h("10 27")},
     h("01 95 01 00 09 00 04 00 02 00 10 27")),
    ("boot", {}, h("01 97") + b"Let's dance: SAMBA\0"),
    ("set_brick_name", {"brick_name": "arm"}, h("01 98") + b"arm".ljust(16, b"\0")),
    ("set_brick_name", {"brick_name": "x" * 15}, h("01 98") + b"x" * 15 + h("00")),
    ("get_bt_address", {}, h("01 9a")),
    ("delete_user_flash", {}, h("01 a0")),
    ("poll_command_length", {"buffer_number": 0}, h("01 a1 00")),
    ("poll_command", {"buffer_number": 1, "command_length": 59}, h("01 a2 01 3b")),
    ("bluetooth_factory_reset", {}, h("01 a4")),
]


@pytest.mark.parametrize(("name", "fields", "wire"), REQUESTS,
                         ids=[f"{n}-{i}" for i, (n, _, _) in enumerate(REQUESTS)])
def test_request_vectors(name: str, fields: dict[str, Any], wire: bytes) -> None:
    assert encode_request(name, **fields) == wire


def test_every_command_has_a_request_vector() -> None:
    assert {name for name, _, _ in REQUESTS} == set(BY_NAME)


def test_spec_slave_read_example_with_bluetooth_prefix() -> None:
    telegram = encode_request("message_read", remote_inbox=10, local_inbox=0, remove=True)
    assert frame(telegram) == bytes([0x05, 0x00, 0x00, 0x13, 0x0A, 0x00, 0x01])
    telegram = encode_request("message_read", remote_inbox=11, local_inbox=1, remove=True)
    assert frame(telegram) == bytes([0x05, 0x00, 0x00, 0x13, 0x0B, 0x01, 0x01])


def test_reply_flag_chooses_the_type_byte() -> None:
    assert encode_request("play_tone", reply=True, frequency=440, duration=200)[0] == 0x00
    assert encode_request("keep_alive", reply=False) == h("80 0d")
    assert encode_request("get_firmware_version", reply=False) == h("81 88")
    assert encode_request("set_output_state", reply=True, port=0, power=0, mode=0,
                          run_state=0)[0] == 0x00
    # defaults: actuators go without a reply (as nxt-python sends them), queries with one
    no_reply = {c.name for c in COMMANDS if not c.reply_default}
    assert no_reply == {"play_sound_file", "play_tone", "set_output_state", "set_input_mode"}


def test_wants_reply() -> None:
    assert wants_reply(h("00 0b")) and wants_reply(h("01 88"))
    assert not wants_reply(h("80 0b")) and not wants_reply(h("81 88"))
    assert not wants_reply(h("02 0b 00")) and not wants_reply(b"")


def test_longest_message_fills_63_bytes() -> None:
    telegram = encode_request("message_write", inbox=0, message="x" * 58)
    assert len(telegram) == 63
    assert telegram[:4] == h("00 09 00 3b") and telegram[-1] == 0 and telegram[-2] == ord("x")


def test_longest_ls_write() -> None:
    tx = bytes(range(16))
    telegram = encode_request("ls_write", port=0, tx_data=tx, rx_data_length=16)
    assert telegram == h("00 0f 00 10 10") + tx


# -- names for enumerations, bit-fields and ports ------------------------------------

def sos(**fields: Any) -> bytes:
    base = {"port": 0, "power": 0, "mode": 0, "run_state": 0}
    return encode_request("set_output_state", **{**base, **fields})


@pytest.mark.parametrize(("mode", "byte"), [
    ("MOTORON", 0x01), (["MOTORON", "BRAKE"], 0x03), ("MOTORON|REGULATED", 0x05),
    ("motoron | brake | regulated", 0x07), (("BRAKE",), 0x02), ([], 0x00), (0x06, 0x06),
    (["MOTORON", 4], 0x05),
])
def test_mode_bit_field_names(mode: Any, byte: int) -> None:
    assert sos(mode=mode)[4] == byte


@pytest.mark.parametrize(("regulation", "byte"), [
    ("REGULATION_MODE_IDLE", 0), ("IDLE", 0), ("REGULATION_MODE_MOTOR_SPEED", 1),
    ("MOTOR_SPEED", 1), ("REGULATION_MODE_MOTOR_SYNC", 2), ("MOTOR_SYNC", 2), (2, 2),
])
def test_regulation_mode_names(regulation: Any, byte: int) -> None:
    assert sos(regulation_mode=regulation)[5] == byte


@pytest.mark.parametrize(("state", "byte"), [
    ("MOTOR_RUN_STATE_IDLE", 0x00), ("IDLE", 0x00), ("RAMPUP", 0x10), ("RUNNING", 0x20),
    ("MOTOR_RUN_STATE_RUNNING", 0x20), ("RAMPDOWN", 0x40), ("running", 0x20),
])
def test_run_state_names(state: str, byte: int) -> None:
    assert sos(run_state=state)[7] == byte


@pytest.mark.parametrize(("port", "byte"), [("A", 0), ("B", 1), ("C", 2), ("ALL", 0xFF),
                                            (0xFF, 0xFF), ("a", 0)])
def test_output_port_names(port: Any, byte: int) -> None:
    assert sos(port=port)[2] == byte


@pytest.mark.parametrize(("port", "byte"), [("S1", 0), ("S2", 1), ("S3", 2), ("S4", 3), (3, 3)])
def test_input_port_names(port: Any, byte: int) -> None:
    assert encode_request("get_input_values", port=port)[2] == byte


@pytest.mark.parametrize(("sensor_type", "byte"), [
    ("NO_SENSOR", 0x00), ("SWITCH", 0x01), ("TEMPERATURE", 0x02), ("REFLECTION", 0x03),
    ("ANGLE", 0x04), ("LIGHT_ACTIVE", 0x05), ("LIGHT_INACTIVE", 0x06), ("SOUND_DB", 0x07),
    ("SOUND_DBA", 0x08), ("CUSTOM", 0x09), ("LOWSPEED", 0x0A), ("LOWSPEED_9V", 0x0B),
])
def test_sensor_type_names(sensor_type: str, byte: int) -> None:
    assert encode_request("set_input_mode", port=0, sensor_type=sensor_type)[3] == byte


@pytest.mark.parametrize(("sensor_mode", "byte"), [
    ("RAWMODE", 0x00), ("RAW", 0x00), ("BOOLEANMODE", 0x20), ("TRANSITIONCNTMODE", 0x40),
    ("PERIODCOUNTERMODE", 0x60), ("PCTFULLSCALEMODE", 0x80), ("PCTFULLSCALE", 0x80),
    ("CELSIUSMODE", 0xA0), ("FAHRENHEITMODE", 0xC0), ("ANGLESTEPSMODE", 0xE0),
])
def test_sensor_mode_names(sensor_mode: str, byte: int) -> None:
    telegram = encode_request("set_input_mode", port=0, sensor_type=1, sensor_mode=sensor_mode)
    assert telegram[4] == byte


def test_all_is_only_for_set_output_state() -> None:
    with pytest.raises(ValidationError, match="get_output_state: port"):
        encode_request("get_output_state", port="ALL")
    with pytest.raises(ValidationError, match="reset_motor_position: port"):
        encode_request("reset_motor_position", port=0xFF)


# -- validation ---------------------------------------------------------------------

SOS = {"port": 0, "power": 0, "mode": 0, "run_state": 0}
INVALID: list[tuple[str, dict[str, Any], str, str]] = [
    # command, fields, the field the error names, a fragment of the allowed range
    ("get_output_state", {"port": 3}, "port", "0..2"),
    ("get_output_state", {"port": -1}, "port", "0..2"),
    ("get_output_state", {"port": "D"}, "port", "A, B, C"),
    ("set_output_state", {**SOS, "port": 3}, "port", "0..2"),
    ("reset_motor_position", {"port": 5}, "port", "0..2"),
    ("get_input_values", {"port": 4}, "port", "0..3"),
    ("get_input_values", {"port": "S5"}, "port", "S1, S2, S3, S4"),
    ("set_input_mode", {"port": 4, "sensor_type": 0}, "port", "0..3"),
    ("ls_read", {"port": 4}, "port", "0..3"),
    ("ls_get_status", {"port": 7}, "port", "0..3"),
    ("reset_input_scaled_value", {"port": 4}, "port", "0..3"),
    ("set_output_state", {**SOS, "power": 101}, "power", "-100..100"),
    ("set_output_state", {**SOS, "power": -101}, "power", "-100..100"),
    ("set_output_state", {**SOS, "power": "50"}, "power", "-100..100"),
    ("set_output_state", {**SOS, "power": True}, "power", "-100..100"),
    ("set_output_state", {**SOS, "power": 12.5}, "power", "-100..100"),
    ("set_output_state", {**SOS, "power": None}, "power", "-100..100"),
    ("set_output_state", {**SOS, "turn_ratio": 101}, "turn_ratio", "-100..100"),
    ("set_output_state", {**SOS, "turn_ratio": -128}, "turn_ratio", "-100..100"),
    ("set_output_state", {**SOS, "mode": 8}, "mode", "MOTORON, BRAKE, REGULATED"),
    ("set_output_state", {**SOS, "mode": "TURBO"}, "mode", "MOTORON, BRAKE, REGULATED"),
    ("set_output_state", {**SOS, "mode": ["MOTORON", "NOPE"]}, "mode", "MOTORON"),
    ("set_output_state", {**SOS, "regulation_mode": 3}, "regulation_mode",
     "REGULATION_MODE_MOTOR_SYNC"),
    ("set_output_state", {**SOS, "run_state": 0x30}, "run_state", "MOTOR_RUN_STATE_RUNNING"),
    ("set_output_state", {**SOS, "run_state": ["RUNNING"]}, "run_state", "MOTOR_RUN_STATE"),
    ("set_output_state", {**SOS, "tacho_limit": -1}, "tacho_limit", "0..4294967295"),
    ("set_output_state", {**SOS, "tacho_limit": 1 << 32}, "tacho_limit", "0..4294967295"),
    ("set_input_mode", {"port": 0, "sensor_type": 0x12}, "sensor_type", "LOWSPEED_9V"),
    ("set_input_mode", {"port": 0, "sensor_type": "SONAR"}, "sensor_type", "LOWSPEED_9V"),
    ("set_input_mode", {"port": 0, "sensor_type": 1, "sensor_mode": 256}, "sensor_mode",
     "0..255"),
    ("set_input_mode", {"port": 0, "sensor_type": 1, "sensor_mode": "LOUD"}, "sensor_mode",
     "BOOLEANMODE"),
    ("play_tone", {"frequency": 199, "duration": 10}, "frequency", "200..14000"),
    ("play_tone", {"frequency": 14001, "duration": 10}, "frequency", "200..14000"),
    ("play_tone", {"frequency": 440, "duration": 65536}, "duration", "0..65535"),
    ("play_tone", {"frequency": 440, "duration": -1}, "duration", "0..65535"),
    ("start_program", {"file_name": "abcdefghijklmnop.rxe"}, "file_name", "19 characters"),
    ("start_program", {"file_name": "abcdefghijklmnop"}, "file_name", "15.3"),
    ("start_program", {"file_name": "prog.rxee"}, "file_name", "15.3"),
    ("start_program", {"file_name": ""}, "file_name", "15.3"),
    ("start_program", {"file_name": "pr\u00f6g.rxe"}, "file_name", "ASCII"),
    ("start_program", {"file_name": "\u7a0b\u5e8f.rxe"}, "file_name", "ASCII"),
    ("start_program", {"file_name": "a\0b.rxe"}, "file_name", "NUL"),
    ("start_program", {"file_name": 7}, "file_name", "string"),
    ("play_sound_file", {"file_name": "x" * 20}, "file_name", "19 characters"),
    ("play_sound_file", {"loop": 2, "file_name": "a.rso"}, "loop", "true or false"),
    ("play_sound_file", {"loop": "yes", "file_name": "a.rso"}, "loop", "true or false"),
    ("message_write", {"inbox": 0, "message": "x" * 59}, "message", "at most 58"),
    ("message_write", {"inbox": 0, "message": "\u00e9" * 30}, "message", "at most 58"),
    ("message_write", {"inbox": 0, "message": 42}, "message", "bytes or text"),
    ("message_write", {"inbox": 20, "message": "x"}, "inbox", "0..19"),
    ("message_write", {"inbox": -1, "message": "x"}, "inbox", "0..19"),
    ("ls_write", {"port": 0, "tx_data": bytes(17)}, "tx_data", "at most 16"),
    ("ls_write", {"port": 0, "tx_data": b"\x02", "rx_data_length": 17}, "rx_data_length",
     "0..16"),
    ("ls_write", {"port": 0, "tx_data": b"\x02", "rx_data_length": -1}, "rx_data_length",
     "0..16"),
    ("message_read", {"remote_inbox": 20}, "remote_inbox", "0..19"),
    ("message_read", {"remote_inbox": 0, "local_inbox": 10}, "local_inbox", "0..9"),
    ("message_read", {"remote_inbox": 0, "remove": 5}, "remove", "true or false"),
    ("reset_motor_position", {"port": 0, "relative": "no"}, "relative", "true or false"),
    # system commands: names (15.3 for new files, 19 characters for existing ones)
    ("open_write", {"file_name": "abcdefghijklmnop.rxe", "file_size": 1}, "file_name",
     "19 characters"),
    ("open_write", {"file_name": "abcdefghijklmnop", "file_size": 1}, "file_name", "15.3"),
    ("open_write_linear", {"file_name": "a.rxee", "file_size": 1}, "file_name", "15.3"),
    ("open_write_data", {"file_name": "", "file_size": 1}, "file_name", "15.3"),
    ("open_read", {"file_name": "x" * 20}, "file_name", "19 characters"),
    ("delete", {"file_name": "caf\u00e9.txt"}, "file_name", "ASCII"),
    ("find_first", {"file_name": "*.*\0"}, "file_name", "NUL"),
    ("find_first_module", {"module_name": 5}, "module_name", "string"),
    ("set_brick_name", {"brick_name": "x" * 16}, "brick_name", "15 characters"),
    ("open_write", {"file_name": "a.rxe", "file_size": -1}, "file_size", "0..4294967295"),
    ("open_write", {"file_name": "a.rxe", "file_size": 1 << 32}, "file_size", "0..4294967295"),
    ("open_write", {"file_name": "a.rxe"}, "file_size", "missing"),
    # handles: 16 of them
    ("read", {"handle": 16, "bytes_to_read": 1}, "handle", "0..15"),
    ("close", {"handle": -1}, "handle", "0..15"),
    ("write", {"handle": "A", "data": b"x"}, "handle", "0..15"),
    # sizes on every link: 64 bytes each way (research §4)
    ("read", {"handle": 0, "bytes_to_read": 59}, "bytes_to_read", "at most 58 on every link"),
    ("read", {"handle": 0, "bytes_to_read": 65536}, "bytes_to_read", "0..65535"),
    ("write", {"handle": 0, "data": bytes(62)}, "data", "65 bytes exceeds 64"),
    ("write", {"handle": 0, "data": 17}, "data", "bytes or text"),
    ("read_io_map", {"module_id": 1, "offset": 0, "bytes_to_read": 56}, "bytes_to_read",
     "at most 55"),
    ("read_io_map", {"module_id": 1, "offset": 1 << 16, "bytes_to_read": 1}, "offset",
     "0..65535"),
    ("write_io_map", {"module_id": 1, "offset": 0, "data": bytes(55)}, "data",
     "65 bytes exceeds 64"),
    ("poll_command", {"buffer_number": 2, "command_length": 1}, "buffer_number", "0..1"),
    ("poll_command", {"buffer_number": 0, "command_length": 60}, "command_length", "at most 59"),
]


@pytest.mark.parametrize(("name", "fields", "field", "allowed"), INVALID,
                         ids=[f"{n}-{f}-{i}" for i, (n, _, f, _) in enumerate(INVALID)])
def test_out_of_range_input_names_command_field_and_range(
        name: str, fields: dict[str, Any], field: str, allowed: str) -> None:
    with pytest.raises(ValidationError) as info:
        encode_request(name, **fields)
    err = info.value
    assert (err.command, err.field) == (name, field)
    text = str(err)
    assert text.startswith(f"{name}: {field}: ")
    assert allowed in text
    assert err.to_json()["status"] is None and err.to_json()["field"] == field


def test_unknown_field() -> None:
    with pytest.raises(ValidationError) as info:
        encode_request("get_output_state", port=0, speed=3)
    assert info.value.field == "speed" and "unknown field" in str(info.value)
    assert "port" in str(info.value)  # lists the fields there are
    with pytest.raises(ValidationError, match="message_write: message_size: unknown field"):
        encode_request("message_write", inbox=0, message="x", message_size=2)
    with pytest.raises(ValidationError, match=r"keep_alive: port: unknown field.*none"):
        encode_request("keep_alive", port=0)


@pytest.mark.parametrize(("name", "fields", "missing"), [
    ("get_output_state", {}, "port"),
    ("set_output_state", {"port": 0, "mode": 0, "run_state": 0}, "power"),
    ("set_output_state", {"port": 0, "power": 0, "run_state": 0}, "mode"),
    ("set_output_state", {"port": 0, "power": 0, "mode": 0}, "run_state"),
    ("play_tone", {"frequency": 440}, "duration"),
    ("start_program", {}, "file_name"),
    ("message_write", {"inbox": 0}, "message"),
    ("message_read", {}, "remote_inbox"),
    ("ls_write", {"port": 0}, "tx_data"),
    ("set_input_mode", {"port": 0}, "sensor_type"),
])
def test_missing_required_field(name: str, fields: dict[str, Any], missing: str) -> None:
    with pytest.raises(ValidationError) as info:
        encode_request(name, **fields)
    assert (info.value.command, info.value.field) == (name, missing)
    assert "missing" in str(info.value)


def test_unknown_command() -> None:
    with pytest.raises(ValidationError) as info:
        encode_request("get_button_state")
    assert info.value.command == "get_button_state" and info.value.field == ""
    assert "unknown command" in str(info.value) and "keep_alive" in str(info.value)
    with pytest.raises(ValidationError):
        command("STARTPROGRAM")  # the snake_case name, not the spec's


class RecordingLink(Link):
    """A link that records what it is asked to send and answers nothing."""

    scheme = "rec"

    def __init__(self) -> None:
        super().__init__("rec:", timeout=0.01)
        self.sent: list[bytes] = []

    def send(self, telegram: bytes) -> None:
        self.sent.append(telegram)

    def recv(self, timeout: float) -> bytes:
        raise LinkTimeout("rec: nothing to receive")


@pytest.mark.parametrize(("name", "fields", "field", "allowed"), INVALID[::4])
def test_nothing_is_sent_on_validation_errors(
        name: str, fields: dict[str, Any], field: str, allowed: str) -> None:
    link = RecordingLink()
    brick = Brick(link)
    with pytest.raises(ValidationError):
        brick.call(name, **fields)
    with pytest.raises(ValidationError):
        getattr(brick, name)(**fields, bogus=1)
    with pytest.raises(ValidationError):
        brick.call("no_such_command")
    assert link.sent == []
    brick.play_tone(frequency=440, duration=10)  # a valid no-reply command does go out
    assert link.sent == [h("80 03 b8 01 0a 00")]


def test_nothing_reaches_the_simulated_brick_on_validation_errors(brick_name: str) -> None:
    brick = Brick(open_link(f"sim:{brick_name}"))
    sim = registry.wire_for(brick_name).brick
    before = len(sim.arrivals)
    for name, fields, _, _ in INVALID:
        with pytest.raises(ValidationError):
            brick.call(name, **fields)
    assert len(sim.arrivals) == before
    assert brick.get_battery_level()["voltage"] == 9000
    assert len(sim.arrivals) == before + 1


# -- replies ------------------------------------------------------------------------

REPLIES: list[tuple[str, bytes, dict[str, Any]]] = [
    ("start_program", h("02 00 00"), {}),
    ("stop_program", h("02 01 00"), {}),
    ("play_sound_file", h("02 02 00"), {}),
    ("play_tone", h("02 03 00"), {}),
    ("set_output_state", h("02 04 00"), {}),
    ("set_input_mode", h("02 05 00"), {}),
    ("get_output_state",
     h("02 06 00 01 9c 05 01 fb 20 68 01 00 00 ff ff ff ff 00 01 00 00 98 fe ff ff"),
     {"port": 1, "power": -100, "mode": 5, "regulation_mode": 1, "turn_ratio": -5,
      "run_state": 0x20, "tacho_limit": 360, "tacho_count": -1, "block_tacho_count": 256,
      "rotation_count": -360}),
    ("get_input_values", h("02 07 00 02 01 00 0a 80 23 01 ff 03 f9 ff 64 00"),
     {"port": 2, "valid": True, "calibrated": False, "sensor_type": 0x0A, "sensor_mode": 0x80,
      "raw_value": 0x123, "normalized_value": 1023, "scaled_value": -7,
      "calibrated_value": 100}),
    ("reset_input_scaled_value", h("02 08 00"), {}),
    ("message_write", h("02 09 00"), {}),
    ("reset_motor_position", h("02 0a 00"), {}),
    ("get_battery_level", h("02 0b 00 28 23"), {"voltage": 9000}),
    ("stop_sound_playback", h("02 0c 00"), {}),
    ("keep_alive", h("02 0d 00 c0 27 09 00"), {"sleep_time_limit": 600_000}),
    ("ls_get_status", h("02 0e 00 01"), {"bytes_ready": 1}),
    ("ls_write", h("02 0f 00"), {}),
    ("ls_read", h("02 10 00 03 2a ff 00") + bytes(13), {"bytes_read": 3, "rx_data": h("2a ff 00")}),
    ("ls_read", h("02 10 00 00") + bytes(16), {"bytes_read": 0, "rx_data": b""}),
    ("ls_read", h("02 10 00 10") + bytes(range(1, 17)),
     {"bytes_read": 16, "rx_data": bytes(range(1, 17))}),
    ("get_current_program_name", h("02 11 00") + name20("echo.rxe"), {"file_name": "echo.rxe"}),
    ("message_read", h("02 13 00 00 07") + b"abcdef\0" + bytes(52),
     {"local_inbox": 0, "message": b"abcdef"}),
    ("message_read", h("02 13 00 03 05 00 01 00 02 00") + bytes(54),
     {"local_inbox": 3, "message": h("00 01 00 02")}),
    ("message_read", h("02 13 00 09 3b") + b"y" * 58 + b"\0",
     {"local_inbox": 9, "message": b"y" * 58}),
    ("get_firmware_version", h("02 88 00 7c 01 1d 01"),
     {"protocol_minor": 124, "protocol_major": 1, "firmware_minor": 29, "firmware_major": 1}),
    ("get_device_info",
     h("02 9b 00") + b"NXT".ljust(15, b"\0") + h("00 16 53 0a 0b cc 00") + h("01 02 03 04")
     + h("10 27 00 00"),
     {"brick_name": "NXT", "bt_address": "00:16:53:0A:0B:CC", "signal_strength": 0x04030201,
      "free_flash": 10_000}),
    # system commands
    ("open_read", h("02 80 00 01 2c 01 00 00"), {"handle": 1, "file_size": 300}),
    ("open_write", h("02 81 00 02"), {"handle": 2}),
    # over USB nxt-python asks 60 and gets 58: the count echoes the request (research §5)
    ("read", h("02 82 00 01 3c 00") + bytes(range(58)),
     {"handle": 1, "bytes_read": 60, "data": bytes(range(58))}),
    ("read", h("02 82 00 01 03 00 61 62 63"), {"handle": 1, "bytes_read": 3, "data": b"abc"}),
    ("read", h("02 82 85 01 00 00"), None),  # end of file
    ("write", h("02 83 00 01 3c 00"), {"handle": 1, "bytes_written": 60}),
    ("close", h("02 84 00 01"), {"handle": 1}),
    ("delete", h("02 85 00") + name20("prog.rxe"), {"file_name": "prog.rxe"}),
    ("find_first", h("02 86 00 00") + name20("echo.rxe") + h("ac 01 00 00"),
     {"handle": 0, "file_name": "echo.rxe", "file_size": 428}),
    ("find_next", h("02 87 00 04") + name20("Prog.RXE") + h("00 00 01 00"),
     {"handle": 4, "file_name": "Prog.RXE", "file_size": 65536}),
    ("open_write_linear", h("02 89 00 03"), {"handle": 3}),
    ("open_write_data", h("02 8b 00 0f"), {"handle": 15}),
    ("open_append_data", h("02 8c 00 03 e8 03 00 00"), {"handle": 3, "available_size": 1000}),
    ("crop_data_file", h("02 8d 00 03"), {"handle": 3}),
    ("find_first_module",
     h("02 90 00 00") + name20("Display.mod") + h("01 00 0a 00 00 00 00 00 b8 06"),
     {"handle": 0, "module_name": "Display.mod", "module_id": 0x000A0001, "module_size": 0,
      "io_map_size": 1720}),
    ("find_next_module",
     h("02 91 00 00") + name20("Loader.mod") + h("01 00 09 00 00 00 00 00 08 00"),
     {"handle": 0, "module_name": "Loader.mod", "module_id": 0x00090001, "module_size": 0,
      "io_map_size": 8}),
    ("close_module_handle", h("02 92 00 00"), {"handle": 0}),
    # one of nxt-screenshot's 41-byte replies (research §5)
    ("read_io_map", h("02 94 00 01 00 0a 00 20 00") + bytes(range(32)),
     {"module_id": 0x000A0001, "bytes_read": 32, "data": bytes(range(32))}),
    ("write_io_map", h("02 95 00 01 00 09 00 02 00"),
     {"module_id": 0x00090001, "bytes_written": 2}),
    ("boot", h("02 97 00 59 65 73 00"), {"answer": "Yes"}),
    ("set_brick_name", h("02 98 00"), {}),
    ("get_bt_address", h("02 9a 00 00 16 53 0a 0b 0c 00"), {"bt_address": "00:16:53:0A:0B:0C"}),
    ("delete_user_flash", h("02 a0 00"), {}),
    ("poll_command_length", h("02 a1 00 00 05"), {"buffer_number": 0, "command_length": 5}),
    # two bytes were waiting; the four asked for are zero-padded
    ("poll_command", h("02 a2 00 00 02 61 62 00 00"),
     {"buffer_number": 0, "command_length": 2, "data": b"ab"}),
    ("bluetooth_factory_reset", h("02 a4 00"), {}),
]


@pytest.mark.parametrize(("name", "wire", "fields"), REPLIES,
                         ids=[f"{n}-{i}" for i, (n, _, _) in enumerate(REPLIES)])
def test_reply_vectors(name: str, wire: bytes, fields: dict[str, Any] | None) -> None:
    cmd = command(name)
    if cmd.reply_data:  # READ, READ IO MAP, POLL COMMAND: the bytes asked for come too
        assert len(wire) >= REPLY_SIZES[name]
    else:
        assert len(wire) == REPLY_SIZES[name]
    if fields is None:
        with pytest.raises(StatusError):
            decode_reply(cmd, wire)
    else:
        assert decode_reply(cmd, wire) == fields


def test_every_command_has_a_reply_vector() -> None:
    assert {name for name, _, _ in REPLIES} == set(BY_NAME)


def test_message_read_reply_is_64_bytes_with_52_zero_bytes() -> None:
    wire = encode_reply(command("message_read"), local_inbox=0, message=b"hello!\0")
    assert wire == h("02 13 00 00 07") + b"hello!\0" + bytes(52)
    assert len(wire) == 64


def test_ls_read_reply_is_20_bytes() -> None:
    wire = encode_reply(command("ls_read"), rx_data=h("2a"))
    assert wire == h("02 10 00 01 2a") + bytes(15)


def test_encode_reply_builds_the_vectors() -> None:
    """The brick-side encoder gives the same bytes for the same wire values."""
    cmd = command("get_output_state")
    wire = encode_reply(cmd, port=1, power=-100, mode=5, regulation_mode=1, turn_ratio=-5,
                        run_state=0x20, tacho_limit=360, tacho_count=-1, block_tacho_count=256,
                        rotation_count=-360)
    assert wire == REPLIES[6][1]
    keep_alive = encode_reply(command("keep_alive"), sleep_time_limit=600_000)
    assert keep_alive == h("02 0d 00 c0 27 09 00")
    info = encode_reply(command("get_device_info"), brick_name=b"NXT",
                        bt_address=h("00 16 53 0a 0b cc"), signal_strength=0x04030201,
                        free_flash=10_000)
    assert info == next(w for n, w, _ in REPLIES if n == "get_device_info")


# -- error replies ------------------------------------------------------------------

def test_get_output_state_bad_port_reply_keeps_its_25_bytes() -> None:
    wire = encode_reply(command("get_output_state"), 0xC0)
    assert wire == h("02 06 c0") + bytes(22)
    with pytest.raises(StatusError) as info:
        decode_reply(command("get_output_state"), wire)
    assert info.value.status == 0xC0 and info.value.name == "out_of_range"
    assert type(info.value) is StatusError


def test_message_read_error_reply_keeps_its_64_bytes() -> None:
    wire = encode_reply(command("message_read"), 0x40, local_inbox=2)
    assert wire == h("02 13 40 02 00") + bytes(59)
    with pytest.raises(EmptyMailboxError):
        decode_reply(command("message_read"), wire)
    wire = encode_reply(command("message_read"), 0xEC, local_inbox=0)
    assert len(wire) == 64
    with pytest.raises(NoActiveProgramError):
        decode_reply(command("message_read"), wire)


def test_other_error_replies_keep_their_padding() -> None:
    assert encode_reply(command("get_input_values"), 0xC0) == h("02 07 c0") + bytes(13)
    assert encode_reply(command("get_current_program_name"), 0xEC) == h("02 11 ec") + bytes(20)
    assert encode_reply(command("ls_get_status"), 0x20) == h("02 0e 20 00")
    assert encode_reply(command("ls_read"), 0xDD) == h("02 10 dd") + bytes(17)
    assert encode_reply(command("keep_alive"), 0xBE) == h("02 0d be 00 00 00 00")


@pytest.mark.parametrize("name", ["ls_get_status", "ls_read"])
def test_ls_bad_port_replies_are_3_bytes(name: str) -> None:
    cmd = command(name)
    wire = encode_reply(cmd, 0xC0)
    assert wire == bytes([0x02, cmd.opcode, 0xC0])
    with pytest.raises(StatusError) as info:
        decode_reply(cmd, wire)
    assert info.value.status == 0xC0 and info.value.command == name


def test_status_is_checked_before_the_length() -> None:
    """An error reply may be only 3 bytes (nxt-python checks the status first, too)."""
    with pytest.raises(NoActiveProgramError):
        decode_reply(command("get_current_program_name"), h("02 11 ec"))
    with pytest.raises(PendingCommunicationError):
        decode_reply(command("ls_get_status"), h("02 0e 20"))


@pytest.mark.parametrize(("wire", "fragment"), [
    (b"", "too short"),
    (h("02 0b"), "too short"),
    (h("00 0b 00 28 23"), "not a reply"),
    (h("82 0b 00 28 23"), "not a reply"),
    (h("02 0c 00 28 23"), "opcode 0x0C, expected 0x0B"),
    (h("02 0b 00 28"), "too short (need 5)"),
])
def test_malformed_replies_are_protocol_errors(wire: bytes, fragment: str) -> None:
    with pytest.raises(ProtocolError, match=r"get_battery_level: .*" + fragment.replace(
            "(", r"\(").replace(")", r"\)")):
        decode_reply(command("get_battery_level"), wire)


# The spec's list of error messages, verbatim.
SPEC_ERRORS = {
    0x20: "Pending communication transaction in progress",
    0x40: "Specified mailbox queue is empty",
    0xBD: "Request failed (i.e. specified file not found)",
    0xBE: "Unknown command opcode",
    0xBF: "Insane packet",
    0xC0: "Data contains out-of-range values",
    0xDD: "Communication bus error",
    0xDE: "No free memory in communication buffer",
    0xDF: "Specified channel/connection is not valid",
    0xE0: "Specified channel/connection not configured or busy",
    0xEC: "No active program",
    0xED: "Illegal size specified",
    0xEE: "Illegal mailbox queue ID specified",
    0xEF: "Attempted to access invalid field of a structure",
    0xF0: "Bad input or output specified",
    0xFB: "Insufficient memory available",
    0xFF: "Bad arguments",
}


@pytest.mark.parametrize("status", sorted(SPEC_ERRORS))
def test_status_bytes_map_to_named_errors_with_the_specs_wording(status: int) -> None:
    name, message = describe(status)
    assert message == SPEC_ERRORS[status]
    assert name and name == name.lower() and " " not in name
    wire = encode_reply(command("keep_alive"), status)
    with pytest.raises(StatusError) as info:
        decode_reply(command("keep_alive"), wire)
    err = info.value
    assert (err.status, err.name, err.message, err.command) == (status, name, message,
                                                                "keep_alive")
    assert message in str(err) and f"0x{status:02X}" in str(err)
    assert err.to_json() == {"status": status, "error": name, "message": message}


def test_status_names() -> None:
    assert describe(0x20)[0] == "pending_communication"
    assert describe(0x40)[0] == "empty_mailbox"
    assert describe(0xEC)[0] == "no_active_program"
    assert describe(0xC0)[0] == "out_of_range"
    assert describe(0x00) == ("success", "Success")
    names = [describe(s)[0] for s in range(256)]
    assert len(set(names)) == 256  # every byte has its own name, unknown ones included
    assert describe(0x12) == ("unknown_status_0x12", "Unknown status 0x12")
    assert set(SPEC_ERRORS) <= set(STATUS)


def test_status_constants_are_the_table() -> None:
    assert {s.value: s.name.lower() for s in Status} == {c: n for c, (n, _) in STATUS.items()}
    assert Status.NO_ACTIVE_PROGRAM == 0xEC and Status.EMPTY_MAILBOX == 0x40
    assert Status.PENDING_COMMUNICATION == 0x20 and Status.BUS_ERROR == 0xDD


def test_decoded_enumerations_are_members_and_serialise_as_numbers() -> None:
    """run_state, mode, regulation_mode, sensor_type, sensor_mode come back as the enum's
    members (callers compare with RunState.MOTOR_RUN_STATE_IDLE, not 0x00); JSON still
    carries the numbers, and a value the enum does not name stays a number."""
    out = decode_reply(command("get_output_state"), encode_reply(
        command("get_output_state"), port=1, power=50, mode=0x05, regulation_mode=0x01,
        run_state=0x20, tacho_limit=360))
    assert out["run_state"] is RunState.MOTOR_RUN_STATE_RUNNING
    assert out["regulation_mode"] is RegulationMode.REGULATION_MODE_MOTOR_SPEED
    assert out["mode"] == Mode.MOTORON | Mode.REGULATED and isinstance(out["mode"], Mode)
    assert type(out["power"]) is int and type(out["port"]) is int
    assert json.loads(dumps(reply_json(out))) == {**out, "mode": 5, "run_state": 0x20,
                                                  "regulation_mode": 1}
    values = decode_reply(command("get_input_values"), encode_reply(
        command("get_input_values"), port=3, valid=1, sensor_type=0x0B, sensor_mode=0x25))
    assert values["sensor_type"] is SensorType.LOWSPEED_9V
    assert values["sensor_mode"] == 0x25 and not isinstance(values["sensor_mode"], SensorMode)
    assert type(values["sensor_mode"]) is int  # 0x20 BOOLEANMODE with slope 5: no member
    assert json.dumps(values["sensor_type"]) == "11"


@pytest.mark.parametrize(("status", "cls"), [
    (0x20, PendingCommunicationError), (0x40, EmptyMailboxError), (0xEC, NoActiveProgramError),
])
def test_specific_exception_classes(status: int, cls: type[StatusError]) -> None:
    with pytest.raises(cls) as info:
        decode_reply(command("message_read"), encode_reply(command("message_read"), status))
    assert type(info.value) is cls and isinstance(info.value, StatusError)
    for other in set(SPEC_ERRORS) - {0x20, 0x40, 0xEC}:
        with pytest.raises(StatusError) as plain:
            decode_reply(command("stop_program"), bytes([2, 1, other]))
        assert type(plain.value) is StatusError


# -- the brick side: decode_request --------------------------------------------------

def test_decode_request_gives_wire_values() -> None:
    cmd, wire = decode_request(h("80 04 01 9c 01 00 fb 20 01 02 03 04"))
    assert cmd is command("set_output_state")
    assert wire == {"port": 1, "power": -100, "mode": 1, "regulation_mode": 0, "turn_ratio": -5,
                    "run_state": 0x20, "tacho_limit": 0x04030201}
    cmd, wire = decode_request(h("00 09 01 06 68 65 6c 6c 6f 00"))
    assert cmd is command("message_write")
    assert wire == {"inbox": 1, "message_size": 6, "message": b"hello\0"}
    cmd, wire = decode_request(h("00 0f 03 02 01 02 42"))
    assert wire == {"port": 3, "tx_data_length": 2, "rx_data_length": 1, "tx_data": h("02 42")}


def test_decode_request_is_lenient_like_the_firmware() -> None:
    """Missing bytes read as zeros; unknown opcodes and types give None."""
    cmd, wire = decode_request(h("00 06"))
    assert cmd is command("get_output_state") and wire == {"port": 0}
    assert decode_request(h("00 12")) == (None, {})
    assert decode_request(h("00 88")) == (None, {})  # a system opcode as a direct command
    assert decode_request(h("01 0b")) == (None, {})
    assert decode_request(h("00")) == (None, {})
    cmd, _ = decode_request(h("81 9b"))
    assert cmd is command("get_device_info")


# -- Bluetooth framing ---------------------------------------------------------------

def test_frame() -> None:
    assert frame(h("01 9b")) == h("02 00 01 9b")
    assert frame(bytes(64)) == h("40 00") + bytes(64)


def test_deframer_splits_coalesced_frames() -> None:
    d = Deframer()
    stream = frame(h("01 9b")) + frame(h("00 0b")) + frame(h("80 03 b8 01 0a 00"))
    assert d.feed(stream) == [h("01 9b"), h("00 0b"), h("80 03 b8 01 0a 00")]
    assert d.pending() == 0


def test_deframer_partial_input() -> None:
    d = Deframer()
    stream = frame(h("00 13 0a 00 01")) + frame(h("00 0b"))
    got: list[bytes] = []
    for i in range(len(stream)):
        got += d.feed(stream[i:i + 1])
        if i == 0:
            assert d.pending() == 1 and got == []
    assert got == [h("00 13 0a 00 01"), h("00 0b")]
    assert d.feed(h("05")) == [] and d.pending() == 1
    assert d.feed(h("00 00 13")) == [] and d.pending() == 4


@pytest.mark.parametrize("prefix", [h("00 00"), h("81 00"), h("ff ff")])
def test_deframer_bad_prefix(prefix: bytes) -> None:
    d = Deframer()
    with pytest.raises(ProtocolError, match="bad Bluetooth length prefix"):
        d.feed(prefix + h("00 0b"))
    # the bad prefix is gone; what follows is read as the next prefix
    assert d.pending() == 2


def test_deframer_keeps_good_telegrams_before_a_bad_prefix() -> None:
    d = Deframer()
    assert d.feed(frame(h("00 0b")) + h("00 00")) == [h("00 0b")]
    with pytest.raises(ProtocolError):
        d.feed(b"")


def test_deframer_limit() -> None:
    d = Deframer()
    assert d.feed(frame(bytes(128))) == [bytes(128)]
    with pytest.raises(ProtocolError):
        d.feed(frame(bytes(129)))


# -- request_length: splitting a TCP stream --------------------------------------------

def split(stream: bytes) -> list[bytes]:
    out = []
    while stream:
        size = request_length(stream)
        assert size is not None
        out.append(stream[:size])
        stream = stream[size:]
    return out


def test_coalesced_play_tone_and_get_battery() -> None:
    """The stream nxt-python's socket backend produced (research/nxt.md §1.6)."""
    assert split(h("80 03 70 03 0a 00 00 0b")) == [h("80 03 70 03 0a 00"), h("00 0b")]
    assert split(h("80 03 b8 01 0a 00 80 03 70 03 0a 00 00 0b")) == [
        h("80 03 b8 01 0a 00"), h("80 03 70 03 0a 00"), h("00 0b")]


@pytest.mark.parametrize(("name", "fields"), [(n, f) for n, f, _ in REQUESTS])
def test_request_length_of_every_request(name: str, fields: dict[str, Any]) -> None:
    telegram = encode_request(name, **fields)
    assert request_length(telegram) == len(telegram)
    if name != "write":  # WRITE's data is the rest of the telegram: see below
        assert request_length(telegram + h("00 0b")) == len(telegram)


def test_request_length_of_write_is_the_rest_up_to_the_links_limit() -> None:
    telegram = encode_request("write", handle=1, data=bytes(60))
    assert request_length(telegram) == 63
    assert request_length(h("01 83")) == 2 and request_length(h("01 83 01")) == 3
    assert request_length(telegram + telegram) == 64  # nothing says where a WRITE ends
    bt = encode_request("write", handle=1, data=bytes(125), link_type="bluetooth")
    assert request_length(bt + h("01 88"), limit=128) == 128 == len(bt)


def test_request_length_of_write_io_map_reads_its_two_byte_count() -> None:
    telegram = encode_request("write_io_map", module_id=0x000A0001, offset=119, data=bytes(40))
    assert len(telegram) == 50 and request_length(telegram + h("01 88")) == 50
    assert request_length(telegram[:8]) is None and request_length(telegram[:9]) is None
    assert request_length(telegram[:10]) == 50
    big = telegram[:8] + h("00 01")  # a count of 256: never more than a telegram holds
    assert request_length(big) == 64 and request_length(big, limit=128) == 128


def test_request_length_variable_commands() -> None:
    for message in ("", "hi", "x" * 58):
        telegram = encode_request("message_write", inbox=0, message=message)
        assert request_length(telegram[:4]) == 4 + len(message) + 1 == len(telegram)
    assert request_length(h("00 09 00")) is None  # the size byte has not arrived
    for tx in (b"\x02", b"\x02\x42", bytes(16)):
        telegram = encode_request("ls_write", port=0, tx_data=tx, rx_data_length=1)
        assert request_length(telegram[:5]) == 5 + len(tx) == len(telegram)
    assert request_length(h("00 0f 00")) is None
    assert request_length(h("00 0f 00 02")) == 7
    assert request_length(h("00 09 00 ff")) == 64  # never more than a telegram holds


def test_request_length_fixed_and_unknown() -> None:
    assert request_length(b"") is None and request_length(h("00")) is None
    assert request_length(h("00 00")) == 22  # STARTPROGRAM: wait for all 22 bytes
    assert request_length(h("80 04 00")) == 12
    assert request_length(h("01 9b 00 0b")) == 2
    assert request_length(h("00 12 00 0b")) == 4  # unknown opcode: the rest of the buffer
    assert request_length(h("02 0b 00 28 23")) == 5


# -- sizes per link (research/system-commands.md §4) -------------------------------------

@pytest.mark.parametrize(("link_type", "limit", "write", "read", "io_read", "io_write"), [
    (None, 64, 61, 58, 55, 54), ("usb", 64, 61, 58, 55, 54),
    ("bluetooth", 128, 125, 122, 119, 118),
])
def test_the_largest_telegrams_and_replies_each_link_carries(
        link_type: str | None, limit: int, write: int, read: int, io_read: int,
        io_write: int) -> None:
    assert telegram_limit(link_type) == limit
    enc = encode_request
    assert len(enc("write", link_type=link_type, handle=0, data=bytes(write))) == limit
    t = enc("read", link_type=link_type, handle=0, bytes_to_read=read)
    assert expected_reply_length(t, link_type) == limit
    t = enc("read_io_map", link_type=link_type, module_id=1, offset=0, bytes_to_read=io_read)
    assert expected_reply_length(t, link_type) == limit
    t = enc("write_io_map", link_type=link_type, module_id=1, offset=0, data=bytes(io_write))
    assert len(t) == limit
    over = f"exceeds {limit}" if limit == 64 else "at most"  # else the field's own largest
    for name, fields, field, fragment in [
            ("write", {"handle": 0, "data": bytes(write + 1)}, "data", over),
            ("read", {"handle": 0, "bytes_to_read": read + 1}, "bytes_to_read",
             f"at most {read} on "),
            ("read_io_map", {"module_id": 1, "offset": 0, "bytes_to_read": io_read + 1},
             "bytes_to_read", f"at most {io_read} on "),
            ("write_io_map", {"module_id": 1, "offset": 0, "data": bytes(io_write + 1)},
             "data", over)]:
        with pytest.raises(ValidationError) as info:
            enc(name, link_type=link_type, **fields)
        assert info.value.field == field and fragment in str(info.value)


def test_unknown_link_type() -> None:
    with pytest.raises(ValueError, match="unknown link type 'serial'; known: usb, bluetooth"):
        encode_request("keep_alive", link_type="serial")


def test_expected_reply_length_of_fixed_and_unknown_commands() -> None:
    assert expected_reply_length(encode_request("find_first", file_name="*.*")) == 28
    assert expected_reply_length(encode_request("keep_alive")) == 7
    assert expected_reply_length(h("01 8a 00")) is None
    # over USB a READ of 60 gets 58 (nxt-python asks so, research §5)
    assert expected_reply_length(h("01 82 00 3c 00"), "usb") == 64
    assert expected_reply_length(h("01 82 00 3c 00"), "bluetooth") == 66


def test_file_errors_are_python_file_errors_too() -> None:
    with pytest.raises(FileNotFoundError) as missing:
        decode_reply(command("open_read"), h("02 80 87 00 00 00 00 00"))
    assert isinstance(missing.value, BrickFileNotFoundError) and missing.value.status == 0x87
    assert missing.value.name == "file_not_found"
    with pytest.raises(FileExistsError) as exists:
        decode_reply(command("open_write"), h("02 81 8f 00"))
    assert isinstance(exists.value, BrickFileExistsError)
    assert str(exists.value) == "open_write: File exists (status 0x8F file_exists)"


def test_reply_with_an_impossible_size_byte_is_a_protocol_error() -> None:
    from nxtfleet.bridge.protocol import ProtocolError
    reply = bytes([0x02, 0x13, 0x00, 0x00, 60]) + bytes(59)  # 60 > the 59-byte field
    with pytest.raises(ProtocolError, match="message_size 60"):
        decode_reply(command("message_read"), reply)
    reply = bytes([0x02, 0x10, 0x00, 17]) + bytes(16)
    with pytest.raises(ProtocolError, match="bytes_read 17"):
        decode_reply(command("ls_read"), reply)


# -- system commands as JSON (the bridge's payloads) -------------------------------------

def test_system_commands_as_json() -> None:
    from nxtfleet.bridge.protocol.jsonio import parse_request, reply_json

    cmd, fields, envelope = parse_request("write", b'{"handle": 2, "data": "0102ff"}')
    assert fields == {"handle": 2, "data": h("01 02 ff")} and envelope == {}
    assert encode_request(cmd.name, **fields) == h("01 83 02 01 02 ff")
    with pytest.raises(ValidationError, match="write: data: 'xyz' is not hex"):
        parse_request("write", b'{"handle": 2, "data": "xyz"}')
    reply = decode_reply(command("read"), h("02 82 00 02 03 00 61 62 63"))
    assert reply_json(reply) == {"handle": 2, "bytes_read": 3, "data": "616263"}
    _, fields, _ = parse_request("boot", b"{}")
    assert encode_request("boot", **fields).endswith(b"SAMBA\0")
    with pytest.raises(ValidationError, match="boot: boot_string: unknown field"):
        encode_request("boot", boot_string="anything")
