"""Exchanges of several telegrams, each written once as a generator and run two ways.

An exchange yields what it needs next: a telegram (the reply, or None for a no-reply
one, is sent back in) or a ``Pause``; it returns its result, or raises (a status error,
``Expired``). ``Link.run`` goes straight through it (the local ``Brick`` client); the
bridge's link thread sends one telegram per turn of its priority queue
(service/owner.py ``LinkOwner.run_exchange``), so synchronized starts and motor
commands still go between the steps of a telemetry exchange.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Generator, Iterable
from dataclasses import dataclass
from typing import TypeVar

from .codec import command, decode_reply, encode_request
from .spec import TELEGRAM_LIMITS
from .status import EmptyMailboxError, NxtError, PendingCommunicationError, ProtocolError
from .vocab import RESPONSE_BOXES

T = TypeVar("T")


@dataclass(frozen=True)
class Pause:
    seconds: float


Exchange = Generator["bytes | Pause", "bytes | None", T]


class Expired(NxtError):
    """An exchange ran out of time (``Link.run`` raises it as a LinkTimeout)."""


LS_WRITE, LS_STATUS, LS_READ = (command(n) for n in ("ls_write", "ls_get_status", "ls_read"))
LS_POLL_S = 0.002  # between LSGETSTATUS polls: an I2C byte takes a few ms on the wire
MESSAGE_READ, READ_IO_MAP = command("message_read"), command("read_io_map")


@functools.lru_cache(maxsize=64)
def _ls_telegrams(port: int | str, tx_data: bytes, rx_data_length: int) -> tuple[bytes, ...]:
    return (encode_request("ls_write", reply=True, port=port, tx_data=tx_data,
                           rx_data_length=rx_data_length),
            encode_request("ls_get_status", port=port), encode_request("ls_read", port=port))


def ls_query(port: int | str, tx_data: bytes, rx_data_length: int, timeout: float = 1.0,
             poll_s: float = LS_POLL_S) -> Exchange[bytes]:
    """One I2C transaction: LSWRITE, LSGETSTATUS every ``poll_s`` until the bytes are there
    (a pending status, 0x20, is waited out; Expired after ``timeout`` s), LSREAD.

    Returns the last ``rx_data_length`` bytes read: unread bytes of earlier transactions
    pile up in the firmware's buffer ahead of them.
    """
    write, status, read = _ls_telegrams(port, bytes(tx_data), rx_data_length)
    decode_reply(LS_WRITE, (yield write) or b"")
    deadline = time.monotonic() + timeout
    while True:
        yield Pause(poll_s)
        try:
            if decode_reply(LS_STATUS, (yield status) or b"")["bytes_ready"] >= rx_data_length:
                break
        except PendingCommunicationError:
            pass
        if time.monotonic() > deadline:
            raise Expired(f"I2C transaction on port {port} not done within {timeout:g} s")
    data = decode_reply(LS_READ, (yield read) or b"")["rx_data"]
    return data[-rx_data_length:] if rx_data_length else b""


@functools.cache
def _read_telegram(box: int) -> bytes:
    """MESSAGEREAD of response box ``box`` (10+k) into local inbox k, removing it."""
    return encode_request("message_read", remote_inbox=box, local_inbox=box - RESPONSE_BOXES[0],
                          remove=True)


def read_boxes(take: Callable[[int, bytes], None], boxes: Iterable[int] = RESPONSE_BOXES,
               emptied: Callable[[int], None] = lambda box: None) -> Exchange[int]:
    """Read each box until it is empty (MESSAGEREAD, remove), in order: ``take(box,
    message)`` for each message as it comes, ``emptied(box)`` when the box answers 0x40;
    returns how many it took. A status other than empty (0xEC: no program runs, so no
    box exists) ends it by raising."""
    taken = 0
    for box in boxes:
        while True:
            try:
                message = decode_reply(MESSAGE_READ, (yield _read_telegram(box)) or b"")
            except EmptyMailboxError:
                emptied(box)
                break
            take(box, message["message"])
            taken += 1
    return taken


@functools.lru_cache(maxsize=16)
def io_map_chunks(module_id: int, offset: int, size: int,
                  link_type: str) -> tuple[tuple[bytes, int], ...]:
    """The READ IO MAP telegrams that read ``size`` bytes from ``offset`` over a link of
    this type, each as large as the link carries (its TELEGRAM_LIMITS less the reply's 9
    bytes: 55 over USB, 119 over Bluetooth), with the number of bytes each asks for."""
    step = TELEGRAM_LIMITS[link_type] - READ_IO_MAP.reply_size
    return tuple((encode_request("read_io_map", link_type=link_type, module_id=module_id,
                                 offset=offset + at, bytes_to_read=min(step, size - at)),
                  min(step, size - at)) for at in range(0, size, step))


def read_io_map(module_id: int, offset: int, size: int,
                link_type: str = "usb") -> Exchange[bytes]:
    """``size`` bytes of a module's IO map from ``offset``, chunk by chunk
    (``io_map_chunks``); a chunk that comes back short ends it (ProtocolError)."""
    data = bytearray()
    for telegram, want in io_map_chunks(module_id, offset, size, link_type):
        chunk = decode_reply(READ_IO_MAP, (yield telegram) or b"")["data"]
        if len(chunk) != want:
            raise ProtocolError(f"read_io_map: {len(chunk)} of {want} bytes at offset "
                                f"{offset + len(data)}")
        data += chunk
    return bytes(data)
