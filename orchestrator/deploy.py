"""Putting files on the bricks of a running fleet, all at once (``Fleet.push``, ``nxtfleet
push``, ``nxtfleet up``'s ``program: {file: …}``).

Every brick uploads in a thread of its own through its bridge's ``upload_file``, which
skips a brick that already holds the same content, replaces a different file of the name
(stopping its program if it runs), verifies, and on failure leaves nothing behind
(bridge/service/files.py). Here: the files are checked before anything is sent, each
brick's outcome is one ``Pushed`` row, and ``start`` makes each brick run the program.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from nxtfleet.bridge.protocol import NxtError, ValidationError, coerce_fields, command

from .program import ensure_program
from .remote import RemoteBrick, UploadFailed

MAX_PARALLEL = 32  # bricks uploading at once (each waits on its own link)
ALIVE_WAIT_S = 2.0  # for the roster: a brick not alive by then is reported, not waited on


class Bricks(Protocol):
    """What a push needs of the fleet (``Fleet`` is one): its brick names, and each brick."""

    def names(self) -> list[str]: ...

    def wait_alive(self, bricks: Iterable[str] | None = None,
                   timeout: float = 30.0) -> set[str]: ...

    def __getitem__(self, name: str) -> RemoteBrick: ...


@dataclass(frozen=True)
class Pushed:
    """One file on one brick: ``result`` is uploaded, replaced, skipped or failed (then
    ``error`` says why, e.g. ``no space: …`` or ``link lost after …``)."""

    brick: str
    file: str
    result: str
    seconds: float
    size: int = 0
    error: str = ""

    @property
    def ok(self) -> bool:
        return self.result != "failed"


def check_file(path: str | Path) -> tuple[str, bytes]:
    """(name on the brick, content) of a local file, or ValueError: it must exist and its
    name must be a 15.3 name the brick takes (OPEN WRITE's field, protocol table)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        data = path.read_bytes()
        coerce_fields(command("open_write"), {"file_name": path.name, "file_size": len(data)})
    except ValidationError as e:
        raise ValueError(f"{path}: {str(e).split(': ', 2)[-1]}") from None
    except OSError as e:
        raise ValueError(f"{path}: {e.strerror}") from None
    return path.name, data


def push_brick(brick: RemoteBrick, files: list[tuple[str, bytes]], start: bool = False,
               verify: str = "size") -> list[Pushed]:
    """Upload ``files`` to one brick in order; then, with ``start``, run the first .rxe of
    them (``ensure_program``). A failed file does not stop the next."""
    rows: list[Pushed] = []
    for name, data in files:
        t0 = time.monotonic()
        try:
            out = brick.upload(data, name, verify=verify)
        except UploadFailed as e:
            rows.append(Pushed(brick.name, name, "failed", time.monotonic() - t0, len(data),
                               why(e.body)))
            continue
        except NxtError as e:
            rows.append(Pushed(brick.name, name, "failed", time.monotonic() - t0, len(data),
                               str(e).removeprefix(f"{brick.name}.upload_file: ")))
            continue
        rows.append(Pushed(brick.name, name, out["result"], time.monotonic() - t0, len(data)))
    program = next((r.file for r in rows if r.ok and r.file.lower().endswith(".rxe")), None)
    if start and program is not None:
        t0 = time.monotonic()
        try:
            ensure_program(brick, program)
        except NxtError as e:
            rows.append(Pushed(brick.name, program, "failed", time.monotonic() - t0, 0,
                               f"uploaded, but it did not start: {e}"))
        else:
            rows.append(Pushed(brick.name, program, "started", time.monotonic() - t0))
    return rows


def why(body: dict[str, object]) -> str:
    """An upload's failure in a few words: the bridge's message without the file name."""
    message = str(body.get("message", body.get("error")))
    name = f"{body.get('file_name')}: "
    message = message.removeprefix(name)
    if body.get("partial"):
        message += "; the bridge deletes what is left of it once the link is back"
    return message


def push(fleet: Bricks, paths: Iterable[str | Path], bricks: Iterable[str] | None = None,
         start: bool = False, verify: str = "size",
         done: Callable[[list[Pushed]], None] | None = None) -> list[Pushed]:
    """Push ``paths`` to ``bricks`` (default: the fleet's) in parallel; a row per brick and
    file, in brick order. ``done(rows)`` is called from each brick's thread as it ends.
    ValueError before anything is sent for a missing file or a name the brick refuses."""
    files = [check_file(p) for p in paths]
    names = list(dict.fromkeys(bricks if bricks is not None else fleet.names()))
    down = fleet.wait_alive(names, timeout=ALIVE_WAIT_S) if names else set()

    def one(name: str) -> list[Pushed]:
        if name in down:  # its upload would wait for the whole timeout
            rows = [Pushed(name, f, "failed", 0.0, len(d), f"brick down: nxt/{name}/@alive/"
                           "brick is not up (no bridge, or its link is down)")
                    for f, d in files]
        else:
            rows = push_brick(fleet[name], files, start, verify)
        if done is not None:
            done(rows)
        return rows

    if not names or not files:
        return []
    with ThreadPoolExecutor(max_workers=min(MAX_PARALLEL, len(names))) as pool:
        return [row for rows in pool.map(one, names) for row in rows]
