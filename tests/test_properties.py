"""Properties of the codec and the simulated firmware over generated input (hypothesis)."""

from __future__ import annotations

import string
from enum import IntFlag
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nxtfleet.bridge.protocol import (
    COMMANDS,
    Command,
    Deframer,
    ProtocolError,
    StatusError,
    decode_reply,
    decode_request,
    encode_request,
    expected_reply_length,
    frame,
    lookup_opcode,
    request_length,
    telegram_limit,
)
from nxtfleet.bridge.protocol.fields import REQUIRED, Bool, Const, Data, Field, Int, Length, Name
from nxtfleet.bridge.sim.brick import SimBrick
from nxtfleet.bridge.sim.clock import ManualClock

SETTINGS = settings(max_examples=250, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])
OPCODES = sorted({c.opcode for c in COMMANDS} | {0x12, 0x14, 0x9A, 0xFF})

commands = st.sampled_from(COMMANDS)


# -- telegrams ---------------------------------------------------------------------

def telegrams() -> st.SearchStrategy[bytes]:
    """Anything, and (more often) telegrams that look like requests: a known type and opcode."""
    plausible = st.builds(
        lambda t, op, body: bytes([t, op]) + body,
        st.sampled_from([0x00, 0x00, 0x01, 0x80, 0x81, 0x02]),
        st.sampled_from(OPCODES),
        st.binary(max_size=8) | st.binary(max_size=64))
    return st.one_of(st.binary(max_size=70), plausible, plausible, plausible)


def reply_bytes(cmd: Command) -> st.SearchStrategy[bytes]:
    """Byte strings a host might receive for ``cmd``: random, or a reply-shaped head."""
    shaped = st.builds(lambda status, body: bytes([0x02, cmd.opcode, status]) + body,
                       st.sampled_from([0, 0, 0, 0x20, 0x40, 0xC0, 0xEC]) | st.integers(0, 255),
                       st.binary(min_size=0, max_size=cmd.reply_size + 4))
    return st.one_of(st.binary(max_size=70), shaped, shaped)


@SETTINGS
@given(st.data())
def test_decode_reply_never_raises_anything_else(data: st.DataObject) -> None:
    cmd = data.draw(commands)
    wire = data.draw(reply_bytes(cmd))
    try:
        fields = decode_reply(cmd, wire)
    except (ProtocolError, StatusError) as e:
        if isinstance(e, StatusError):
            assert wire[2] != 0 and e.status == wire[2]
        return
    assert isinstance(fields, dict)
    assert list(fields) == cmd.reply_fields
    assert wire[:3] == bytes([0x02, cmd.opcode, 0]) and len(wire) >= cmd.reply_size


def fresh_brick() -> SimBrick:
    """A brick with a running program and an LS port, so that most paths are reachable."""
    brick = SimBrick("PROP", clock=ManualClock(), program_start_delay=0)
    brick.handle(encode_request("start_program", file_name="echo.rxe"))
    brick.handle(encode_request("set_input_mode", port=3, sensor_type="LOWSPEED_9V"))
    brick.clock.advance(0.05)
    return brick


def check_reply(telegram: bytes, reply: bytes | None) -> None:
    """A reply the firmware gives is well formed, and the host decoder reads it."""
    if reply is None:
        return
    assert len(telegram) >= 2 and telegram[0] in (0x00, 0x01)  # only these are answered
    cmd = lookup_opcode(telegram[0], telegram[1])
    if cmd is None and telegram[0] == 0x01:  # c_comm.c has no case: its stale out buffer
        assert reply[:2] == bytes([0x02, telegram[1]]) and len(reply) == min(len(telegram) + 2, 64)
        return
    if cmd is None:
        assert reply == bytes([0x02, telegram[1], 0xBE])
        return
    status = reply[2]
    assert reply[:2] == bytes([0x02, cmd.opcode])
    if cmd.reply_data and not (cmd.name == "poll_command" and status == 0x8A):
        assert len(reply) == expected_reply_length(telegram, "usb")  # as many bytes as asked
    else:
        assert len(reply) == (3 if status in cmd.short_error else cmd.reply_size)
    try:
        fields = decode_reply(cmd, reply)
    except StatusError as e:
        assert e.status == status != 0
    else:
        assert status == 0 and list(fields) == cmd.reply_fields


@SETTINGS
@given(st.lists(st.tuples(telegrams(), st.sampled_from([0.0, 0.0, 0.001, 0.004, 0.03])),
                min_size=1, max_size=12))
def test_sim_handles_any_telegram_sequence(steps: list[tuple[bytes, float]]) -> None:
    brick = fresh_brick()
    for telegram, dt in steps:
        brick.clock.advance(dt)
        reply = brick.handle(telegram)
        assert reply is None or isinstance(reply, bytes)
        check_reply(telegram, reply)
    assert len(brick.arrivals) >= len(steps)


@SETTINGS
@given(telegrams())
def test_sim_handles_any_single_telegram(telegram: bytes) -> None:
    brick = SimBrick("ONE", clock=ManualClock())
    reply = brick.handle(telegram)
    check_reply(telegram, reply)
    brick.clock.advance(0.1)
    brick.advance()  # whatever the telegram started, time can pass


# -- framing -----------------------------------------------------------------------

@SETTINGS
@given(st.lists(st.binary(max_size=40), max_size=8))
def test_deframer_on_arbitrary_streams(chunks: list[bytes]) -> None:
    d = Deframer()
    for chunk in chunks:
        try:
            out = d.feed(chunk)
        except ProtocolError:
            continue
        assert all(isinstance(t, bytes) and 0 < len(t) <= d.limit for t in out)
        assert 0 <= d.pending() < 2 + d.limit


@SETTINGS
@given(st.lists(st.binary(min_size=1, max_size=64), min_size=1, max_size=6), st.data())
def test_deframer_gives_back_framed_telegrams_however_split(
        telegrams_: list[bytes], data: st.DataObject) -> None:
    stream = b"".join(frame(t) for t in telegrams_)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=6)))
    d, got, last = Deframer(), [], 0
    for cut in [*cuts, len(stream)]:
        got += d.feed(stream[last:cut])
        last = cut
    assert got == telegrams_ and d.pending() == 0


# -- request_length ------------------------------------------------------------------

@SETTINGS
@given(telegrams())
def test_request_length_on_arbitrary_prefixes(buf: bytes) -> None:
    size = request_length(buf)
    if len(buf) < 2:
        assert size is None
        return
    if lookup_opcode(buf[0], buf[1]) is None:
        assert size == len(buf)
    else:
        assert size is None or 1 <= size <= 64


# -- round trip: encode_request -> decode_request -----------------------------------------

FILE_CHARS = string.ascii_letters + string.digits + "!_- "


def file_names() -> st.SearchStrategy[str]:
    return st.builds(lambda stem, ext: stem + ("." + ext if ext else ""),
                     st.text(FILE_CHARS, min_size=1, max_size=15),
                     st.text(string.ascii_lowercase, max_size=3))


def value_and_wire(f: Field, room: int = 1 << 32) -> st.SearchStrategy[tuple[Any, Any]]:
    """A valid caller's value for one field, with the wire value it must become; ``room``
    bounds a byte field's length, or a count the reply grows by."""
    if isinstance(f, Bool):
        return st.booleans().map(lambda b: (b, int(b)))
    if isinstance(f, Name):
        return file_names().filter(lambda n: len(n) < f.size).map(
            lambda n: (n, n.encode().ljust(f.size, b"\0")))
    if isinstance(f, Data):
        most = min(f.size, room) - (1 if f.nul else 0)
        return st.binary(max_size=most).map(lambda b: (b, b + (b"\0" if f.nul else b"")))
    assert isinstance(f, Int)
    if f.enum is not None and issubclass(f.enum, IntFlag):
        members = list(f.enum)
        return st.lists(st.sampled_from(members), unique=True).flatmap(
            lambda ms: st.sampled_from([
                ([m.name for m in ms], sum(ms)),
                ("|".join(m.name for m in ms) or 0, sum(ms)),
                (sum(ms), sum(ms))]))
    choices = []
    if f.enum is not None:
        choices.append(st.sampled_from([(m.name, int(m)) for m in f.enum]))
        choices.append(st.sampled_from([(int(m), int(m)) for m in f.enum]))
    if f.enum is None or f.open_enum:
        choices.append(st.integers(f.lo, min(f.hi, room)).map(lambda n: (n, n)))
    if f.aliases:
        choices.append(st.sampled_from([(a, n) for a, n in f.aliases]))
    return st.one_of(choices)


LINK_TYPES = [None, "usb", "bluetooth"]


@st.composite
def requests(draw: st.DrawFn) -> tuple[Command, str | None, dict[str, Any], dict[str, Any]]:
    """A command, a link type, a caller's valid fields for it there, and their wire values."""
    cmd, link_type = draw(commands), draw(st.sampled_from(LINK_TYPES))
    limit = telegram_limit(link_type)
    fixed = 2 + sum(f.size for f in cmd.request if not isinstance(f, Data))
    values: dict[str, Any] = {}
    wire: dict[str, Any] = {}
    for f in cmd.request:
        if isinstance(f, Length):
            continue
        if isinstance(f, Const):
            wire[f.name] = f.pack(None)
            continue
        if f.default is not REQUIRED and draw(st.booleans()):
            wire[f.name] = 0  # every optional field of the table defaults to 0 / false
            continue
        room = (limit - fixed if isinstance(f, Data) else
                limit - cmd.reply_size if f.name == cmd.reply_data else 1 << 32)
        values[f.name], wire[f.name] = draw(value_and_wire(f, room))
    for f in cmd.request:
        if isinstance(f, Length):
            wire[f.name] = len(wire[f.of])
    return cmd, link_type, values, wire


@SETTINGS
@given(requests(), st.booleans())
def test_round_trip(request: tuple[Command, str | None, dict[str, Any], dict[str, Any]],
                    reply: bool) -> None:
    cmd, link_type, values, wire = request
    telegram = encode_request(cmd.name, reply=reply, link_type=link_type, **values)
    assert telegram[0] == cmd.type_byte | (0 if reply else 0x80) and telegram[1] == cmd.opcode
    limit = telegram_limit(link_type)
    assert len(telegram) <= limit
    if cmd.reply_data:
        assert expected_reply_length(telegram, link_type) <= limit
    rest = any(isinstance(f, Data) and f.rest for f in cmd.request)  # WRITE: to the end
    assert request_length(telegram + (b"" if rest else b"\x00\x0b"), limit) == len(telegram)
    decoded, got = decode_request(telegram)
    assert decoded is cmd
    assert got == wire
