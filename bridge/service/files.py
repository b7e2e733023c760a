"""Whole files on Zenoh: ``@cmd/list_files``, ``@cmd/upload_file``, ``@cmd/download_file``,
``@cmd/delete_file`` (the exchanges of protocol/files.py, run on the link thread).

Each runs as user work, one telegram per turn of the link's priority queue, so motor
commands and synchronized starts go out between two WRITEs. An upload publishes its
progress on ``event/upload``; the bridge keeps the digest of each file it wrote, so a
second upload of the same content is skipped without reading it back. What could make a
digest stale forgets it: a reconnect (the brick may have been changed meanwhile), and
every file command or DELETE USER FLASH the bridge forwards. An upload cut off by a lost
link leaves the name to delete when the link is back (on a real brick an aborted upload
also holds a handle until it restarts: research/system-commands.md §7).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from ..contract import keys
from ..link import Link
from ..protocol import coerce_fields, command, files
from ..protocol.jsonio import dumps, loads
from ..protocol.spec import SYSTEM
from ..protocol.status import NxtError, ValidationError
from .owner import USER, LinkOwner

log = logging.getLogger(__name__)
JSON = zenoh.Encoding.APPLICATION_JSON
OPERATIONS = ("list_files", "upload_file", "download_file", "delete_file")
PROGRESS_S = 0.1  # upload progress events at most this often (and the last one)
FIELDS = {"list_files": {"pattern"}, "upload_file": {"file_name", "data", "verify", "stop"},
          "download_file": {"file_name"}, "delete_file": {"file_name", "stop"}}
VERIFY = ("size", "read")
# system commands that change which files exist: a digest of their name is forgotten
# (DELETE, OPEN WRITE, OPEN WRITE LINEAR, OPEN WRITE DATA, OPEN APPEND DATA) or all are
CHANGES_NAME = frozenset(command(n).opcode for n in (
    "delete", "open_write", "open_write_linear", "open_write_data", "open_append_data"))
CHANGES_ALL = frozenset(command(n).opcode for n in ("delete_user_flash", "write", "close"))

Event = Callable[[str, dict[str, Any]], None]


def _name(telegram: bytes) -> str:
    return telegram[2:22].split(b"\0", 1)[0].decode("latin-1").lower()


class Files:
    def __init__(self, brick: str, owner: LinkOwner, event: Event) -> None:
        self.brick, self.owner, self.event = brick, owner, event
        self.digests: dict[str, str] = {}  # lower-case name -> sha256 of what was written
        self.unclean: set[str] = set()  # uploads a lost link cut off: deleted when back
        self._lock = threading.Lock()

    # -- what passes the bridge otherwise ---------------------------------------------

    def forget(self, telegram: bytes) -> None:
        """A telegram the bridge forwards: forget what it may change. A WRITE or CLOSE on
        a handle someone else opened may finish any name, so it forgets every digest."""
        if len(telegram) < 2 or telegram[0] & 0x7F != SYSTEM:
            return
        with self._lock:
            if telegram[1] in CHANGES_NAME:
                self.digests.pop(_name(telegram), None)
            elif telegram[1] in CHANGES_ALL:
                self.digests.clear()

    def link_up(self, link: Link) -> None:
        """On the link thread, at (re)connect: digests go; cut-off uploads are deleted."""
        with self._lock:
            self.digests.clear()
            unclean, self.unclean = self.unclean, set()
        for name in unclean:
            try:
                removed = link.run(files.delete(name))
            except NxtError as e:
                log.warning("%s: cannot delete %s, cut off by a lost link: %s", self.brick,
                            name, e)
                continue
            self.event("upload", {"file_name": name, "state": "removed",
                                  "removed": removed})

    # -- queries ------------------------------------------------------------------------

    def request(self, name: str, payload: bytes) -> tuple[files.Exchange[Any],
                                                            Callable[[Any], dict[str, Any]]]:
        """The exchange a query asks for and how its result becomes the reply, or
        ValidationError (nothing is sent)."""
        body = loads(name, payload) if payload else {}
        if not isinstance(body, dict):
            raise ValidationError(name, "", "payload must be a JSON object")
        for key in body:
            if key not in FIELDS[name]:
                raise ValidationError(name, key, "unknown field (fields: "
                                      f"{', '.join(sorted(FIELDS[name]))})")
        link_type = self.owner.link.type if self.owner.link is not None else "usb"
        if name == "list_files":
            pattern = body.get("pattern", files.ALL)
            coerce_fields(command("find_first"), {"file_name": pattern})
            return self._list(pattern), lambda result: result
        file_name = body.get("file_name")
        if not isinstance(file_name, str):
            raise ValidationError(name, "file_name", "missing; a file name on the brick")
        stop = body.get("stop", name == "upload_file")
        if not isinstance(stop, bool):
            raise ValidationError(name, "stop", "must be true or false")
        if name == "delete_file":
            coerce_fields(command("delete"), {"file_name": file_name})
            return files.delete(file_name, stop), lambda removed: {
                "file_name": file_name, "deleted": removed}
        if name == "download_file":
            coerce_fields(command("open_read"), {"file_name": file_name})
            return files.download(file_name, link_type), lambda data: {
                "file_name": file_name, "file_size": len(data), "data": data.hex()}
        data = body.get("data")
        try:
            data = bytes.fromhex(data) if isinstance(data, str) else None
        except ValueError:
            data = None
        if data is None:
            raise ValidationError(name, "data", "missing or not hex: the file's bytes")
        coerce_fields(command("open_write"), {"file_name": file_name, "file_size": len(data)})
        verify = body.get("verify", "size")
        if verify not in VERIFY:
            raise ValidationError(name, "verify", f"{verify!r}: one of {', '.join(VERIFY)}")
        return self._upload(file_name, data, link_type, verify, stop), lambda r: r

    def _list(self, pattern: str) -> files.Exchange[dict[str, Any]]:
        found = yield from files.list_files(pattern)
        free = yield from files.free_flash()
        return {"files": [{"file_name": n, "file_size": s} for n, s in found],
                "free_flash": free}

    def _upload(self, name: str, data: bytes, link_type: str, verify: str,
                stop: bool) -> files.Exchange[dict[str, Any]]:
        key, sha, t0 = name.lower(), files.digest(data), time.monotonic()
        with self._lock:
            known = self.digests.pop(key, None)  # back once it is known to be there
        last = [0.0]

        def progress(written: int, size: int) -> None:
            now = time.monotonic()
            if written == size or now - last[0] >= PROGRESS_S:
                last[0] = now
                self.event("upload", {"file_name": name, "state": "writing",
                                      "bytes_written": written, "file_size": size})

        try:
            result = yield from files.upload(name, data, link_type, progress, known,
                                             verify, stop)
        except files.UploadError as e:
            if e.partial:
                with self._lock:
                    self.unclean.add(key)
            self.event("upload", {"file_name": name, "state": "failed", **e.to_json()})
            raise
        with self._lock:
            self.digests[key] = sha
        result.update(seconds=round(time.monotonic() - t0, 3), link_type=link_type,
                      sha256=sha)
        self.event("upload", {"file_name": name, "state": result["result"],
                              "file_size": len(data)})
        return result

    def serve(self, query: zenoh.Query, name: str, payload: bytes,
              refuse: Callable[[zenoh.Query, NxtError], None],
              down: Callable[[], NxtError]) -> None:
        """Check a query and run its exchange on the link; the reply comes from there."""
        try:
            exchange, shape = self.request(name, payload)
        except NxtError as e:
            refuse(query, e)
            return

        def done(result: Any, error: Exception | None) -> None:
            if error is not None:
                refuse(query, error if isinstance(error, NxtError) else NxtError(str(error)))
                return
            with query:
                query.reply(keys.cmd(self.brick, name), dumps(shape(result)), encoding=JSON)

        if not self.owner.run_exchange(USER, exchange, done):
            refuse(query, down())
