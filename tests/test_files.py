"""Whole-file operations (protocol/files.py) on a simulated brick, through the local
``Brick``: what reaches the firmware (its journal of telegrams), skip and replace, and
every way an upload can fail leaving nothing of the file behind."""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import pytest

from nxtfleet.bridge.client import Brick
from nxtfleet.bridge.protocol import BrickFileNotFoundError
from nxtfleet.bridge.protocol.files import UploadError, read_chunk, write_chunk

WRITE = 0x83


def data(size: int, seed: int = 0) -> bytes:
    return bytes((i * 13 + seed) % 256 for i in range(size))


def brick(profile: str, tmp: Path | None = None) -> tuple[Brick, str]:
    name = "f" + uuid.uuid4().hex[:8]
    journal = f"&journal={tmp / 'journal'}" if tmp else ""
    return Brick(f"sim:{name}?profile={profile}{journal}"), name


def writes(tmp: Path) -> list[int]:
    """The sizes of the WRITE telegrams the firmware received, in order."""
    rows = [line.split() for line in (tmp / "journal").read_text().splitlines() if line]
    return [len(bytes.fromhex(h)) for _, h in rows if int(h[2:4], 16) == WRITE]


@pytest.mark.parametrize(("profile", "chunk"), [("usb", 61), ("bluetooth", 125)])
def test_writes_are_as_large_as_the_link_carries(tmp_path: Path, profile: str,
                                                 chunk: int) -> None:
    b, _ = brick(profile, tmp_path)
    content = data(1000)
    assert write_chunk(b.link.type) == chunk and read_chunk(b.link.type) == chunk - 3
    assert b.upload(content, "size.rxe")["result"] == "uploaded"
    sizes = writes(tmp_path)
    assert len(sizes) == math.ceil(1000 / chunk)
    assert sizes[:-1] == [3 + chunk] * (len(sizes) - 1)  # 01 83 handle + data
    assert b.download("size.rxe") == content
    assert ("size.rxe", 1000) in b.files()


def test_the_same_content_is_skipped_a_different_one_replaced() -> None:
    b, _ = brick("none")
    assert b.upload(data(3000), "p.rxe")["result"] == "uploaded"
    assert b.upload(data(3000), "P.RXE")["result"] == "skipped"  # names ignore case
    assert b.upload(data(3000, seed=1), "p.rxe")["result"] == "replaced"  # same size
    assert b.download("p.rxe") == data(3000, seed=1)
    assert b.upload(data(10), "p.rxe")["result"] == "replaced"
    assert b.files("p.rxe") == [("p.rxe", 10)]
    assert b.delete("p.rxe") and not b.delete("p.rxe")
    with pytest.raises(BrickFileNotFoundError):
        b.download("p.rxe")


def test_no_space_says_how_much_is_free_and_leaves_nothing() -> None:
    b, _ = brick("none")
    before = b.files()
    free = b.get_device_info()["free_flash"]
    with pytest.raises(UploadError) as e:
        b.upload(data(free + 1), "big.rdt")
    assert e.value.error == "no_space" and e.value.details["free_flash"] == free
    assert f"{free + 1} bytes do not fit in the free flash ({free} bytes free)" in str(e.value)
    assert b.files() == before


def test_a_handle_closed_by_another_client_fails_the_upload_and_removes_it() -> None:
    """Handles are global: another client's CLOSE ends the upload's (the loader then drops
    the short file); the next WRITE is refused, and the upload cleans up and says so."""
    b, name = brick("none")
    other = Brick(f"sim:{name}")
    before = b.files()

    def meddle(written: int, size: int) -> None:
        if written == write_chunk("usb"):
            for handle in range(16):
                other.call("close", handle=handle, reply=False)

    with pytest.raises(UploadError) as e:
        b.upload(data(3000), "cut.rxe", progress=meddle)
    assert not e.value.partial and e.value.written == write_chunk("usb")
    assert "the partial file was removed" in str(e.value)
    assert b.files() == before
    assert b.upload(data(3000), "cut.rxe")["result"] == "uploaded"  # the name is free


def test_a_link_lost_mid_upload_is_partial_and_said() -> None:
    b, _ = brick("none")
    wire = b.link.wire

    def pull(written: int, size: int) -> None:
        if written >= 610:
            wire.drop()

    with pytest.raises(UploadError) as e:
        b.upload(data(3000), "lost.rxe", progress=pull)
    assert e.value.partial and e.value.error == "link_lost" and e.value.written == 610
    assert "link lost after 610 of 3000 bytes" in str(e.value)
    wire.restore()
    assert ("lost.rxe", 3000) not in b.files()  # a system file appears only at CLOSE
