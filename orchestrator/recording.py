"""The recording's files: what goes in (filters), when a new file starts (rotation), and
each file compacted once it is closed.

The recorder sends each entity's rows once per batch (``Recorder.period``): ~1 KiB of chunk
overhead for a few rows, so a file as written is 5-12x what Rerun's own compaction makes
of it (research/rerun.md §2; README "Recordings"). The file has a recording stream of its
own (the same recording id as the live one), so a rotation never touches the live sinks.
A file once closed, by a rotation or at the end, is compacted by Rerun's optimizer
(``rerun rrd optimize``, the binary that ships with rerun-sdk) in a child process, into a
file beside it that replaces it only once complete: a killed run, or a disk too full for
the copy, leaves the file as written, whole and readable. A file fails as rrdfile.py
says (a full disk); the recording then stops, with no new file tried.

Rotation (``telemetry.rotate``): ``<stem>-001<suffix>``, ``-002``, … each up to
``max_bytes`` or ``max_seconds``; past ``keep`` files, the oldest is deleted. Filters
(``telemetry.filter``) are entity path patterns, ``/``-separated: ``*`` (or ``?``, ``[…]``)
within one part, ``**`` for any number of parts; an entity is recorded when it matches an
``include`` (or none is given) and no ``exclude``.
"""

from __future__ import annotations

import contextlib
import fnmatch
import logging
import os
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rerun as rr

from .rrdfile import RrdFile
from .viewer import rerun_command

log = logging.getLogger(__name__)
COMPACT_WAIT_S = 300.0  # at the end: the longest the last compactions may take


@dataclass(frozen=True)
class Rotation:
    max_bytes: int | None = None
    max_seconds: float | None = None
    keep: int | None = None  # files kept, the current one included (None: all)


def matches(pattern: str, entity: str) -> bool:
    """Whether an entity path (``bricks/arm/tacho/A``) matches a pattern (module doc)."""
    def match(ps: Sequence[str], es: Sequence[str]) -> bool:
        if not ps:
            return not es
        if ps[0] == "**":
            return any(match(ps[1:], es[i:]) for i in range(len(es) + 1))
        return bool(es) and fnmatch.fnmatchcase(es[0], ps[0]) and match(ps[1:], es[1:])
    return match(pattern.strip("/").split("/"), entity.strip("/").split("/"))


class Compaction:
    """``rerun rrd optimize`` of one closed file into ``<file>.compacting.rrd``, put in its
    place when it succeeds."""

    def __init__(self, path: Path) -> None:
        self.path, self.out = path, path.with_suffix(".compacting.rrd")
        self.before = path.stat().st_size
        self.proc = subprocess.Popen(
            [*rerun_command(), "rrd", "optimize", str(path), "-o", str(self.out)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            env={**os.environ, "RUST_LOG": "warn"}, start_new_session=True)

    def done(self, timeout: float | None = 0) -> bool:
        """Whether it has ended (waiting up to ``timeout``; None: forever); if it has, the
        file is the compacted one, or (the reason logged) the one as written."""
        try:
            _, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            if timeout == 0:
                return False
            self.proc.kill()
            _, err = self.proc.communicate()
            err = f"not done in {timeout:g} s".encode()
        if self.proc.returncode == 0 and self.out.exists():
            try:
                os.replace(self.out, self.path)
                log.info("recording: %s compacted, %d -> %d bytes", self.path, self.before,
                         self.path.stat().st_size)
                return True
            except OSError as e:
                err = str(e).encode()
        with contextlib.suppress(OSError):
            self.out.unlink()
        reason = err.decode(errors="replace").strip().splitlines()[-1:] or ["failed"]
        log.warning("recording: %s left as written (compaction: %s)", self.path, reason[0])
        return True


class RecordingFiles:
    """The file side of a recording. ``stream(sinks)`` makes a recording stream with the
    recording's static data; ``send`` one entity's columns, ``flushed`` after each batch
    (sample ``times``), ``close`` at the end. ``on_error(message)`` once if a file fails."""

    def __init__(self, path: Path, stream: Callable[[list[Any]], rr.RecordingStream],
                 rotation: Rotation | None = None, include: Sequence[str] = (),
                 exclude: Sequence[str] = (), compact: bool = True,
                 on_error: Callable[[str], None] | None = None) -> None:
        self.base, self.rotation, self.compact = path, rotation, compact
        self.include, self.exclude = tuple(include), tuple(exclude)
        self._stream, self.on_error = stream, on_error
        self.paths: list[Path] = []  # every file of this recording, the current one last
        self.error: str | None = None  # why the file failed, if it did
        self.samples = 0  # samples in the files' whole batches
        self.until_ns: int | None = None  # the latest sample time among them
        self._wanted: dict[str, bool] = {}
        self._count = 0  # files opened
        self._compactions: list[Compaction] = []
        self._open()

    @property
    def path(self) -> Path:
        return self.paths[-1]

    def _open(self) -> None:
        self._count += 1
        path = self.base if self.rotation is None else \
            self.base.with_name(f"{self.base.stem}-{self._count:03d}{self.base.suffix}")
        self.file = RrdFile(path)
        self.rec = self._stream([self.file.sink()])
        self.paths.append(path)
        self.opened = time.monotonic()

    def wants(self, entity: str) -> bool:
        wanted = self._wanted.get(entity)
        if wanted is None:
            wanted = self._wanted[entity] = (
                not self.include or any(matches(p, entity) for p in self.include)) and \
                not any(matches(p, entity) for p in self.exclude)
        return wanted

    def send(self, entity: str, indexes: list[Any], columns: Any) -> None:
        if self.error is None and self.wants(entity):
            self.rec.send_columns(entity, indexes=indexes, columns=columns)

    def flushed(self, times: list[int], flush_s: float) -> None:
        """After a batch: into the file, counted (or the failure reported), rotated if due."""
        if self.error is not None:
            return
        try:
            self.rec.flush(timeout_sec=flush_s)
        except RuntimeError as e:
            log.info("recorder: %s", e)
        self._checkpoint(times)
        self._reap()
        r = self.rotation
        if self.error is None and r is not None and (
                (r.max_bytes is not None and self.file.good >= r.max_bytes)
                or (r.max_seconds is not None
                    and time.monotonic() - self.opened >= r.max_seconds)):
            self._close_file()
            if self.error is None:
                self._open()
                self._prune()

    def close(self) -> None:
        """The current file closed (and compacted), and every compaction waited for."""
        self._close_file()
        deadline = time.monotonic() + COMPACT_WAIT_S
        for c in self._compactions:
            c.done(max(0.1, deadline - time.monotonic()))
        self._compactions.clear()
        self._prune()

    def _close_file(self) -> None:
        try:
            self.rec.flush(timeout_sec=10)
        except RuntimeError as e:  # a sink that cannot keep up: what it has is kept
            log.warning("recorder: %s", e)
        self.rec.disconnect()
        self.file.close()
        self._checkpoint([])
        if self.error is None and self.compact:
            self._compactions.append(Compaction(self.path))

    def _checkpoint(self, times: list[int]) -> None:
        if self.error is not None:
            return
        if self.file.checkpoint():
            self.samples += len(times)
            self.until_ns = max([*times, self.until_ns or 0]) or None
            return
        error = self.file.error
        when = time.strftime("%H:%M:%S", time.localtime((self.file.failed_ns or 0) / 1e9))
        self.error = (f"cannot write {self.path}: "
                      f"{error.strerror if error and error.strerror else error} at {when}")
        log.info("recorder: %s", self.error)
        if self.on_error is not None:
            self.on_error(self.error)

    def _reap(self) -> None:
        self._compactions = [c for c in self._compactions if not c.done()]

    def _prune(self) -> None:
        """Delete the oldest files past ``keep`` (not one being compacted)."""
        keep = self.rotation.keep if self.rotation else None
        if keep is None:
            return
        busy = {c.path for c in self._compactions}
        for old in self.paths[:-keep]:
            if old not in busy:
                with contextlib.suppress(FileNotFoundError):
                    old.unlink()
                    log.info("recording: %s deleted (keep %d)", old, keep)
                self.paths.remove(old)

    def kept(self) -> str:
        """What the failed recording holds, e.g. '812 samples, up to 16:10:02.481'."""
        if self.until_ns is None:
            return f"{self.samples} samples"
        t = self.until_ns
        return (f"{self.samples} samples, up to "
                f"{time.strftime('%H:%M:%S', time.localtime(t / 1e9))}.{t // 10**6 % 1000:03d}")
