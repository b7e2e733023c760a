"""The bridge publishes each brick's LCD (bridge/service/display.py): Display.mod's screen, read
with READ IO MAP in chunks sized for the link, on ``nxt/<brick>/state/display``.

The brick is a simulated one running echo.rxe, which writes its name on line 1 and how
many messages it echoed on line 3; what it drew is checked against the firmware's font.
What went over the link is read from the brick's journal (each telegram as it arrived).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from helpers import call, client_config, start_bridge, wait_for

from nxtfleet.bridge.sim.vm.font import GLYPHS, WIDTH

QUIET = ("--motor-rate", "0", "--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0")
READ_IO_MAP = 0x94


def drawn(text: str, band: int, screen: bytearray | None = None) -> bytearray:
    """Display.mod's 800 bytes with ``text`` in the firmware's font from column 0 of text
    line ``band`` (0 on top): page ``band`` holds its columns, bit 0 the top row."""
    screen = screen if screen is not None else bytearray(800)
    for i, ch in enumerate(text):
        glyph = GLYPHS[(ord(ch) - 0x20) * WIDTH:(ord(ch) - 0x1F) * WIDTH]
        screen[band * 100 + i * WIDTH:band * 100 + (i + 1) * WIDTH] = glyph
    return screen


def screen_reads(journal: Path) -> list[tuple[int, int]]:
    """(offset, bytes_to_read) of every READ IO MAP of Display.mod the brick got."""
    out = []
    for line in journal.read_text().splitlines():
        t = bytes.fromhex(line.split()[1])
        if t[1] == READ_IO_MAP and int.from_bytes(t[2:6], "little") == 0x000A0001:
            out.append((int.from_bytes(t[6:8], "little"), int.from_bytes(t[8:10], "little")))
    return out


@pytest.fixture(params=["usb", "bluetooth"])
def lcd(request: pytest.FixtureRequest,
        tmp_path: Path) -> Iterator[tuple[zenoh.Session, str, str, Path]]:
    name, journal = f"lcd{request.param[:2]}{id(tmp_path) & 0xFFFF:x}", tmp_path / "journal"
    b = start_bridge(name, f"sim:{name}?profile={request.param}&journal={journal}", *QUIET,
                     "--display-rate", "4")
    with zenoh.open(client_config(b.endpoint)) as s:
        wait_for(lambda: list(s.liveliness().get(f"nxt/{name}/@alive/brick", timeout=1)))
        yield s, name, request.param, journal
    assert b.stop() == 0


def latest(sub: zenoh.Subscriber, until, timeout: float = 20.0) -> zenoh.Sample:
    """The first screen published for which ``until(payload)`` holds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.01)
        elif until(sample.payload.to_bytes()):
            return sample
    raise AssertionError("no such screen in time")


def test_the_screen_a_program_drew_is_published_in_chunks_sized_for_the_link(lcd) -> None:
    s, name, kind, journal = lcd
    sub = s.declare_subscriber(f"nxt/{name}/state/display", zenoh.handlers.FifoChannel(100))
    before = latest(sub, lambda screen: True)
    assert before.payload.to_bytes() == bytes(800)  # no program has drawn yet
    assert call(s, name, "start_program", {"file_name": "echo.rxe"})[0]
    wait_for(lambda: call(s, name, "message_write", {"inbox": 4, "message": "x"})[0])
    want = drawn("1", 2, drawn("echo.rxe", 0))
    sample = latest(sub, lambda screen: screen == want)
    t_ns = json.loads(sample.attachment.to_bytes())["t_ns"]
    assert abs(t_ns - time.time_ns()) < 30e9
    assert str(sample.encoding).startswith("application/octet-stream")
    # every read: 800 bytes from offset 119, in the largest chunks the link carries
    size = {"usb": 64 - 9, "bluetooth": 128 - 9}[kind]
    one = [(119 + at, min(size, 800 - at)) for at in range(0, 800, size)]
    reads = screen_reads(journal)
    whole = len(reads) // len(one)
    assert whole >= 2 and reads[:whole * len(one)] == one * whole
    assert len(one) == {"usb": 15, "bluetooth": 7}[kind]


def test_the_screen_is_off_by_default(tmp_path: Path) -> None:
    journal = tmp_path / "journal"
    b = start_bridge("lcdoff", f"sim:lcdoff?journal={journal}", *QUIET)
    try:
        with zenoh.open(client_config(b.endpoint)) as s:
            wait_for(lambda: list(s.liveliness().get("nxt/lcdoff/@alive/brick", timeout=1)))
            sub = s.declare_subscriber("nxt/lcdoff/state/display",
                                       zenoh.handlers.FifoChannel(10))
            assert call(s, "lcdoff", "start_program", {"file_name": "echo.rxe"})[0]
            time.sleep(1.0)
            assert sub.try_recv() is None
    finally:
        assert b.stop() == 0
    assert screen_reads(journal) == []
