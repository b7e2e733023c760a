"""Whole-file operations as exchanges (exchange.py): list, upload, download, delete.

Each is a generator of telegrams run by ``Link.run`` (the local ``Brick``) or one
telegram per turn of the bridge's priority queue (``LinkOwner.run_exchange``), so a
motor command or a synchronized start still goes out between two WRITEs. They follow
the firmware's loader (research/system-commands.md §3, §5, §7):

- OPEN WRITE never overwrites (0x8F), so a different file of the same name is deleted
  first; the running program's file is busy (0x8B) until its program has stopped;
- a system file exists only after CLOSE, and only if exactly its size was written: a
  CLOSE answering 00 proves nothing, so an upload is verified by FIND on its exact name
  (and, with ``verify="read"``, by reading it back);
- on any failure after OPEN WRITE the handle is closed and the name deleted, so no part
  of the file is left behind; a lost link can do neither (``UploadError.partial``);
- chunks are as large as the link carries: WRITE 61 / 125 data bytes, READ 58 / 122
  (USB / Bluetooth, TELEGRAM_LIMITS less each command's header).
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .codec import command, decode_reply, encode_request
from .exchange import Exchange, Pause
from .spec import TELEGRAM_LIMITS
from .status import (
    BrickFileNotFoundError,
    NoActiveProgramError,
    NxtError,
    ProtocolError,
    StatusError,
)
from .status import Status as S

ALL = "*.*"  # dLoaderInsertSearchStr: matches every file
STOP_WAIT_S, STOP_POLL_S = 2.0, 0.05  # a stopped program's end, polled by its name
Progress = Callable[[int, int], None]  # (bytes written so far, file size)


class UploadError(NxtError):
    """An upload that did not leave the file on the brick; says why, and whether a part of
    it may remain (``partial``: only when the link was lost before the bridge could
    close and delete it)."""

    def __init__(self, name: str, message: str, error: str, written: int = 0,
                 size: int = 0, partial: bool = False, status: int | None = None,
                 **details: Any) -> None:
        super().__init__(f"{name}: {message}")
        self.name, self.error, self.written, self.size = name, error, written, size
        self.partial, self.status, self.details = partial, status, details

    def to_json(self) -> dict[str, Any]:
        return {"status": self.status, "error": self.error, "message": str(self),
                "file_name": self.name, "bytes_written": self.written,
                "file_size": self.size, "partial": self.partial, **self.details}


def file_source(source: str | Path | bytes, name: str | None = None) -> tuple[bytes, str]:
    """(data, name on the brick) of what to upload: a path's own name unless ``name``."""
    if isinstance(source, bytes):
        if not name:
            raise ValueError("upload: give the file's name on the brick with bytes")
        return source, name
    path = Path(source)
    return path.read_bytes(), name or path.name


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def write_chunk(link_type: str) -> int:
    """Data bytes of one WRITE on a link of this type: 61 (USB), 125 (Bluetooth)."""
    return TELEGRAM_LIMITS[link_type] - command("write").request_size


def read_chunk(link_type: str) -> int:
    """Data bytes of one READ reply on a link of this type: 58 (USB), 122 (Bluetooth)."""
    return TELEGRAM_LIMITS[link_type] - command("read").reply_size


def _ask(name: str, **fields: Any) -> Exchange[dict[str, Any]]:
    """One telegram with its reply, decoded (a status error raised)."""
    return decode_reply(command(name), (yield encode_request(name, reply=True, **fields)) or b"")


def _quiet(name: str, **fields: Any) -> Exchange[None]:
    """Clean-up: one telegram whose status (not found, already closed) does not matter."""
    with contextlib.suppress(StatusError):
        yield from _ask(name, **fields)


def list_files(pattern: str = ALL) -> Exchange[list[tuple[str, int]]]:
    """[(name, size)] of the files matching ``pattern``, as FIND lists them (newest
    first); the search handle is closed at the end, as nxt-python does (FIND NEXT does not
    close it on 0x87: research/system-commands.md §5)."""
    try:
        found = yield from _ask("find_first", file_name=pattern)
    except BrickFileNotFoundError:
        return []  # FIND FIRST's 0x87 holds no handle
    files = [(found["file_name"], found["file_size"])]
    try:
        while True:
            found = yield from _ask("find_next", handle=found["handle"])
            files.append((found["file_name"], found["file_size"]))
    except BrickFileNotFoundError:
        pass
    yield from _quiet("close", handle=found["handle"])
    return files


def find(name: str) -> Exchange[int | None]:
    """The size of the file ``name`` (case ignored, as the loader does), or None: FIND
    FIRST on the exact name, which can match no other file, then CLOSE of its handle."""
    try:
        found = yield from _ask("find_first", file_name=name)
    except BrickFileNotFoundError:
        return None
    yield from _quiet("close", handle=found["handle"])
    return found["file_size"] if found["file_name"].lower() == name.lower() else None


def free_flash() -> Exchange[int]:
    """GET DEVICE INFO's free flash (refreshed by OPEN WRITE and DELETE, not by CLOSE)."""
    return (yield from _ask("get_device_info"))["free_flash"]


def download(name: str, link_type: str = "usb") -> Exchange[bytes]:
    """The content of ``name``: OPEN READ, READs as large as the link carries, CLOSE."""
    opened = yield from _ask("open_read", file_name=name)
    handle, size, data = opened["handle"], opened["file_size"], bytearray()
    step = read_chunk(link_type)
    try:
        while len(data) < size:
            want = min(step, size - len(data))  # the last one exact: no 0x85
            chunk = (yield from _ask("read", link_type=link_type, handle=handle,
                                     bytes_to_read=want))["data"][:want]
            if not chunk:
                raise ProtocolError(f"{name}: READ gave no data at {len(data)} of {size} "
                                    "bytes")
            data += chunk
    except StatusError:
        yield from _quiet("close", handle=handle)  # a handle is never left open
        raise
    yield from _quiet("close", handle=handle)
    return bytes(data)


def _stop_program(name: str) -> Exchange[bool]:
    """Stop the running program if it is ``name``; True if one was stopped."""
    try:
        running = (yield from _ask("get_current_program_name"))["file_name"]
    except NoActiveProgramError:
        return False
    if running.lower() != name.lower():
        return False
    try:
        yield from _ask("stop_program")
    except NoActiveProgramError:
        return True  # it ended meanwhile
    for _ in range(int(STOP_WAIT_S / STOP_POLL_S)):
        yield Pause(STOP_POLL_S)
        try:
            yield from _ask("get_current_program_name")
        except NoActiveProgramError:
            return True
    return True  # DELETE then says whether it is still busy


def delete(name: str, stop: bool = False) -> Exchange[bool]:
    """Delete ``name``; False if there was none. ``stop``: a program running from it is
    stopped first (else the loader answers 0x8B, file is busy)."""
    try:
        yield from _ask("delete", file_name=name)
        return True
    except BrickFileNotFoundError:
        return False
    except StatusError as e:
        if e.status != S.FILE_IS_BUSY or not stop or not (yield from _stop_program(name)):
            raise
    yield from _ask("delete", file_name=name)
    return True


def _open(name: str, size: int) -> Exchange[int]:
    """OPEN WRITE (the loader makes a .rxe linear itself); its handle. No space (0x82,
    0x89) says how much is free; 0x8F after a delete is an aborted upload's leftover
    (d_loader.c dLoaderCreateFileHeader checks the name against open uploads too)."""
    try:
        return (yield from _ask("open_write", file_name=name, file_size=size))["handle"]
    except StatusError as e:
        if e.status in (S.NO_SPACE, S.NO_LINEAR_SPACE):
            free = yield from free_flash()
            room = "contiguous " if e.status == S.NO_LINEAR_SPACE else ""
            raise UploadError(name, f"no space: {size} bytes do not fit in the {room}free "
                              f"flash ({free} bytes free)", e.name, 0, size, status=e.status,
                              free_flash=free) from None
        if e.status == S.FILE_EXISTS:
            raise UploadError(name, "the brick refuses the name (0x8F, file exists) although "
                              "no such file is listed: an aborted upload holds it until the "
                              "brick restarts", e.name, 0, size, status=e.status) from None
        raise


def upload(name: str, data: bytes, link_type: str = "usb", progress: Progress | None = None,
           known: str | None = None, verify: str = "size",
           stop: bool = True) -> Exchange[dict[str, Any]]:
    """Put ``data`` on the brick as ``name``; {"result": "skipped" | "uploaded" |
    "replaced", "file_name", "file_size"}. UploadError says why not.

    Skipped when the brick holds the same content: the same size, and ``known`` (the
    digest of what was last written under that name on this link) equals the data's,
    or else the file read back is the same. ``verify``: "size" (FIND after CLOSE) or
    "read" (read back, too). ``stop``: a program running from the file it replaces is
    stopped first. After any failure past OPEN WRITE the handle is closed and the name
    deleted; only a link that is gone keeps the bridge from it (``partial``).
    """
    size, replaced, written = len(data), False, 0
    try:
        held = yield from find(name)
        if held == size and (known == digest(data) if known is not None
                             else (yield from download(name, link_type)) == data):
            return {"result": "skipped", "file_name": name, "file_size": size}
        if held is not None:
            replaced = yield from delete(name, stop=stop)
        handle = yield from _open(name, size)
    except StatusError as e:
        raise UploadError(name, str(e), e.name, 0, size, status=e.status) from None
    try:
        step = write_chunk(link_type)
        for at in range(0, size, step):
            chunk = data[at:at + step]
            got = (yield from _ask("write", link_type=link_type, handle=handle,
                                   data=chunk))["bytes_written"]
            if got != len(chunk):
                raise ProtocolError(f"WRITE took {got} of {len(chunk)} bytes")
            written += got
            if progress is not None:
                progress(written, size)
        yield from _ask("close", handle=handle)
        kept = yield from find(name)  # dLoaderCloseHandle drops a file not written exactly
        if kept != size:
            raise ProtocolError(f"after CLOSE the brick holds {kept} bytes, not {size}"
                                if kept is not None else "after CLOSE the brick holds no "
                                "such file")
        if verify == "read" and (yield from download(name, link_type)) != data:
            raise ProtocolError("the file read back differs from what was written")
    except NxtError as e:
        why = e.to_json()
        try:  # nothing of it stays: close the handle, delete the name
            yield from _quiet("close", handle=handle)
            yield from _quiet("delete", file_name=name)
        except NxtError:  # the link itself failed: the bridge cannot clean up now
            raise UploadError(name, f"{why['error'].replace('_', ' ')} after {written} of "
                              f"{size} bytes: {e}", why["error"], written, size,
                              partial=True) from None
        raise UploadError(name, f"failed after {written} of {size} bytes: {e}; the partial "
                          "file was removed", why["error"], written, size,
                          status=why["status"]) from None
    return {"result": "replaced" if replaced else "uploaded", "file_name": name,
            "file_size": size}
