"""Encode and decode telegrams from the command table (spec.py).

Host side: ``encode_request`` checks every field before building a telegram,
``decode_reply`` turns a reply into named fields or raises the status error.
Brick side (the simulator): ``decode_request`` reads a telegram leniently, as
the firmware does, and ``encode_reply`` builds a reply of the exact length.
"""

from __future__ import annotations

from typing import Any

from .fields import REQUIRED, Data, Field, Int, Length
from .spec import BY_NAME, BY_OPCODE, MAX_TELEGRAM, NO_REPLY, REPLY, TELEGRAM_LIMITS, Command
from .status import ProtocolError, ValidationError, status_error


def command(name: str) -> Command:
    try:
        return BY_NAME[name]
    except KeyError:
        raise ValidationError(name, "", "unknown command; known: " + ", ".join(BY_NAME)) from None


def lookup_opcode(type_byte: int, opcode: int) -> Command | None:
    return BY_OPCODE.get((type_byte & ~NO_REPLY, opcode))


def destructive(telegram: bytes) -> Command | None:
    """The destructive system command ``telegram`` is (``Command.destructive``: DELETE USER
    FLASH, BOOT, BLUETOOTH FACTORY RESET), or None."""
    cmd = lookup_opcode(telegram[0], telegram[1]) if len(telegram) >= 2 else None
    return cmd if cmd is not None and cmd.destructive else None


def _pack(fields: tuple[Field, ...], wire: dict[str, Any]) -> bytes:
    wire = dict(wire)  # length fields are filled in here, not in the caller's dict
    for f in fields:
        if isinstance(f, Length) and wire.get(f.name) is None:
            wire[f.name] = len(wire.get(f.of, b""))
    return b"".join(f.pack(wire.get(f.name, 0 if isinstance(f, Int) else b""))
                    for f in fields)


def _unpack(fields: tuple[Field, ...], data: bytes, offset: int) -> dict[str, Any]:
    wire: dict[str, Any] = {}
    for f in fields:
        wire[f.name], offset = f.unpack(data, offset, wire)
    return wire


def coerce_fields(cmd: Command, values: dict[str, Any]) -> dict[str, Any]:
    """Check a request's fields against the spec; the wire values, or ValidationError."""
    known = set(cmd.fields)
    for name in values:
        if name not in known:
            allowed = ", ".join(cmd.fields) or "none"
            raise ValidationError(cmd.name, name, f"unknown field (fields: {allowed})")
    wire: dict[str, Any] = {}
    for f in cmd.request:
        if f.hidden:
            continue
        if f.name not in values:
            if f.default is REQUIRED:
                raise ValidationError(cmd.name, f.name, f"missing; {f.describe()}".rstrip("; "))
            wire[f.name] = f.coerce(f.default)
            continue
        try:
            wire[f.name] = f.coerce(values[f.name])
        except ValueError as e:
            raise ValidationError(cmd.name, f.name, str(e)) from None
    return wire


def telegram_limit(link_type: str | None = None) -> int:
    """The most bytes a telegram may hold on a link type; None: any link (64, USB's)."""
    if link_type is None:
        return MAX_TELEGRAM
    try:
        return TELEGRAM_LIMITS[link_type]
    except KeyError:
        raise ValueError(f"unknown link type {link_type!r}; known: "
                         + ", ".join(TELEGRAM_LIMITS)) from None


def encode_request(name: str, reply: bool | None = None, link_type: str | None = None,
                   **values: Any) -> bytes:
    """A request telegram (no Bluetooth prefix); ``reply=None`` uses the command's default.

    ``link_type`` ("usb", "bluetooth") sets how large the telegram and its reply may
    be; None allows what every link carries (64 bytes).
    """
    cmd = command(name)
    return build_request(cmd, coerce_fields(cmd, values), reply, link_type)


def build_request(cmd: Command, wire: dict[str, Any], reply: bool | None = None,
                  link_type: str | None = None) -> bytes:
    """The telegram for wire values that ``coerce_fields`` has already checked."""
    limit = telegram_limit(link_type)
    link = f"a {link_type} link" if link_type else "every link"
    want = cmd.reply_default if reply is None else reply
    telegram = bytes((cmd.type_byte | (0 if want else NO_REPLY), cmd.opcode)) + _pack(
        cmd.request, wire)
    if len(telegram) > limit:
        data = next((f.name for f in cmd.request if isinstance(f, Data)), "")
        raise ValidationError(cmd.name, data, f"telegram of {len(telegram)} bytes exceeds "
                                              f"{limit}, the most {link} carries")
    if cmd.reply_data and cmd.reply_size + wire[cmd.reply_data] > limit:
        raise ValidationError(cmd.name, cmd.reply_data,
                              f"{wire[cmd.reply_data]} is out of range; at most "
                              f"{limit - cmd.reply_size} on {link} (the reply must fit "
                              f"one {limit}-byte telegram)")
    return telegram


def decode_reply(cmd: Command, data: bytes) -> dict[str, Any]:
    """Named fields of a reply to ``cmd``; StatusError for a status byte != 0."""
    if len(data) < 3:
        raise ProtocolError(f"{cmd.name}: reply of {len(data)} bytes is too short (need 3)")
    if data[0] != REPLY:
        raise ProtocolError(f"{cmd.name}: not a reply telegram (type 0x{data[0]:02X})")
    if data[1] != cmd.opcode:
        raise ProtocolError(f"{cmd.name}: reply is for opcode 0x{data[1]:02X}, "
                            f"expected 0x{cmd.opcode:02X}")
    if data[2] != 0:
        raise status_error(data[2], cmd.name)
    if len(data) < cmd.reply_size:
        raise ProtocolError(f"{cmd.name}: reply of {len(data)} bytes is too short "
                            f"(need {cmd.reply_size})")
    wire = _unpack(cmd.reply, data, 3)
    for f in cmd.reply:
        if isinstance(f, Data) and not f.rest and wire[f.length] > (f.pad or f.size):
            raise ProtocolError(f"{cmd.name}: {f.length} {wire[f.length]} exceeds the "
                                f"{f.pad or f.size}-byte field")
    return {f.name: f.present(wire[f.name]) for f in cmd.reply if not f.hidden}


def decode_request(telegram: bytes) -> tuple[Command | None, dict[str, Any]]:
    """The command and raw wire fields of a request, read as the firmware does.

    The firmware never checks a telegram's length: it reads fixed offsets from
    its buffer, so missing bytes read as zeros here; a rest-of-telegram field
    (WRITE's data) is what the telegram really holds. Unknown opcodes give None.
    """
    if len(telegram) < 2:
        return None, {}
    cmd = lookup_opcode(telegram[0], telegram[1])
    if cmd is None:
        return None, {}
    body = telegram[2:].ljust(cmd.request_size - 2, b"\0")
    return cmd, _unpack(cmd.request, body, 0)


def encode_reply(cmd: Command, status: int = 0, **wire: Any) -> bytes:
    """A reply telegram of the exact firmware length; error replies keep their padding."""
    head = bytes((REPLY, cmd.opcode, status))
    if status and status in cmd.short_error:
        return head
    return (head + _pack(cmd.reply, wire)).ljust(cmd.reply_size, b"\0")


def wants_reply(telegram: bytes) -> bool:
    return bool(telegram) and not telegram[0] & NO_REPLY and telegram[0] & ~NO_REPLY != REPLY


def request_length(buf: bytes, limit: int = MAX_TELEGRAM) -> int | None:
    """Length of the request telegram that starts ``buf``, None until it can be known.

    Used to split a TCP stream into telegrams (``limit``: the link's largest).
    Lengths are fixed per opcode except where a count field gives them
    (MESSAGEWRITE 4 + size, LSWRITE 5 + tx length, WRITE IO MAP 10 + count).
    WRITE's data is the rest of its telegram, and an unknown opcode takes the rest
    of the buffer: all a server can do, since nothing says where they end. (A
    client that waits for each WRITE's reply, as nxt-python does, is never cut.)
    """
    if len(buf) < 2:
        return None
    cmd = lookup_opcode(buf[0], buf[1])
    if cmd is None:
        return len(buf)
    offset, count = 2, None
    for f in cmd.request:
        if isinstance(f, Data):
            if f.rest:
                return min(len(buf), limit)
            if count is None:
                return None
            return min(offset + count, limit)
        if isinstance(f, Length):
            count = f.unpack(buf, offset, {})[0] if len(buf) >= offset + f.size else None
        offset += f.size
    return cmd.request_size


def expected_reply_length(telegram: bytes, link_type: str | None = None) -> int | None:
    """Length of the successful reply to a request on a link type; None if unknown.

    Fixed per command, except READ, READ IO MAP and POLL COMMAND, whose replies
    carry as many bytes as asked for, clamped to what the link holds as the
    firmware does (c_comm.c ``cCommInterpreteCmd``), whatever the status; only a
    POLL COMMAND refused with 0x8A comes without its data. For a reader that
    cannot frame replies by a prefix (nxt-server over TCP).
    """
    cmd, wire = decode_request(telegram)
    if cmd is None:
        return None
    if not cmd.reply_data:
        return cmd.reply_size
    return min(cmd.reply_size + wire[cmd.reply_data], telegram_limit(link_type or "usb"))
