"""The recording file: Rerun's FileSink writes into a FIFO, a thread copies it to the file.

Rerun's FileSink on a full disk only logs "No space left on device", then every flush
times out and the process hangs at exit (measured, rerun 0.41). Copied here, a write
that fails is an ``OSError`` at once; the file is cut back to the last whole batch
(``checkpoint``), the rest of the stream is drained and dropped, and the failure is
kept in ``error`` for the recorder to report. The sink in the recording stream stays,
so the live sinks next to it are never touched.
"""

from __future__ import annotations

import array
import contextlib
import fcntl
import logging
import os
import select
import shutil
import tempfile
import termios
import threading
import time
from pathlib import Path

import rerun as rr

log = logging.getLogger(__name__)
CHUNK = 1 << 16
DRAIN_S = 10.0  # checkpoint(): how long the copy may take to catch up


class RrdFile:
    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._dir = Path(tempfile.mkdtemp(prefix="nxtfleet-rrd-"))
        self.fifo = self._dir / "sink.rrd"
        os.mkfifo(self.fifo, 0o600)
        self.error: OSError | None = None
        self.failed_ns: int | None = None  # when the write failed (wall clock)
        self.good = 0  # bytes of whole batches in the file (the last checkpoint)
        self._src: int | None = None
        self._closed = False
        self._lock = threading.Lock()  # held while a chunk is between the FIFO and the file
        self._thread = threading.Thread(target=self._copy, name="rrd-file", daemon=True)
        self._thread.start()

    def sink(self) -> rr.FileSink:
        return rr.FileSink(str(self.fifo))

    def _copy(self) -> None:
        self._src = os.open(self.fifo, os.O_RDONLY)  # until the FileSink opens its end
        while True:
            select.select([self._src], [], [])
            with self._lock:
                chunk = os.read(self._src, CHUNK)
                if not chunk:
                    return  # the sink closed its end
                if self.error is None:
                    try:
                        view = memoryview(chunk)
                        while view:  # a short write (nearly full) is followed by ENOSPC
                            view = view[os.write(self.fd, view):]
                    except OSError as e:
                        self._fail(e)

    def _fail(self, error: OSError) -> None:
        self.error, self.failed_ns = error, time.time_ns()
        try:
            os.ftruncate(self.fd, self.good)
        except OSError as e:
            log.warning("recording: cannot cut %s back to %d bytes: %s", self.path, self.good, e)

    def checkpoint(self) -> bool:
        """After the recording stream's flush (all of the batch is in the FIFO or the
        file): wait until the copy has caught up and mark the file's size as whole
        batches. False when the file has failed."""
        deadline = time.monotonic() + DRAIN_S
        while self.error is None and self._src is not None and not self._closed:
            with self._lock:
                if not self._pending():
                    self.good = os.lseek(self.fd, 0, os.SEEK_CUR)
                    break
            if time.monotonic() > deadline:
                break
            time.sleep(0.001)
        return self.error is None

    def _pending(self) -> int:
        """Bytes in the FIFO not read yet."""
        n = array.array("i", [0])
        fcntl.ioctl(self._src, termios.FIONREAD, n)  # type: ignore[arg-type]
        return n[0]

    def close(self) -> None:
        """After the recording stream is disconnected (the FileSink closed its end)."""
        if self._src is None:  # the sink never opened the FIFO: let the copy end
            with contextlib.suppress(OSError):
                os.close(os.open(self.fifo, os.O_WRONLY | os.O_NONBLOCK))
        self._thread.join(timeout=DRAIN_S)
        self._closed = True
        if self.error is None:
            self.good = os.lseek(self.fd, 0, os.SEEK_CUR)
        for fd in (self._src, self.fd):
            if fd is not None:
                os.close(fd)
        shutil.rmtree(self._dir, ignore_errors=True)
