"""Ways into a simulated brick from outside the process: a pty and a TCP server.

``PtyEndpoint`` behaves like /dev/rfcomm0: Bluetooth framing, each reply (prefix
included) written in one ``write()``, since nxt-python reads the prefix and the
body with one read each. ``TcpEndpoint`` speaks nxt-server (0x98 link type,
raw telegrams, 0x99 close) and splits coalesced telegrams by opcode length.
Dropping the wire closes the pty (a new one appears on restore, the LINK
symlink follows it) or the TCP connections (new ones are refused meanwhile).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import tty

from ..protocol import Deframer, ProtocolError, frame
from ..protocol.nxtserver import serve_client
from .wire import Wire, WireDropped

log = logging.getLogger(__name__)
POLL = 0.05  # s between checks of the stop flag and the wire's state


class Endpoint:
    def __init__(self, wire: Wire) -> None:
        self.wire = wire
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)

    def start(self) -> Endpoint:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        with self.wire.changed:
            self.wire.changed.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2)

    def _wait_until_up(self) -> bool:
        with self.wire.changed:
            self.wire.changed.wait_for(lambda: self.wire.up or self._stop.is_set())
        return not self._stop.is_set()

    def _run(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Endpoint:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


class PtyEndpoint(Endpoint):
    def __init__(self, wire: Wire, link: str | None = None) -> None:
        super().__init__(wire)
        self.link = link
        self.path = ""
        self._ready = threading.Event()
        self._open()

    def _open(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line discipline: bytes as they are
        self.path = os.ttyname(self._slave)
        if self.link:
            tmp = f"{self.link}.tmp{os.getpid()}"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(self.path, tmp)
            os.replace(tmp, self.link)  # atomic: a client never sees no link at all

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master = self._slave = -1

    def _run(self) -> None:
        deframer = Deframer()
        while not self._stop.is_set():
            if not self.wire.up:
                self._close_pty()
                if not self._wait_until_up():
                    break
                self._open()
                deframer = Deframer()
            ready, _, _ = select.select([self._master], [], [], POLL)
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                continue  # EIO: no client has the slave open; keep waiting
            try:
                telegrams = deframer.feed(data)
            except ProtocolError as e:
                log.warning("pty %s: %s; resynchronising", self.path, e)
                deframer = Deframer()
                continue
            for telegram in telegrams:
                try:
                    reply = self.wire.transact(telegram, "bluetooth")  # an rfcomm stand-in
                except WireDropped:
                    break
                if reply is not None:
                    os.write(self._master, frame(reply))  # one write: prefix and reply
        self._close_pty()
        if self.link:
            with contextlib.suppress(OSError):
                if os.path.islink(self.link) and os.readlink(self.link) == self.path:
                    os.unlink(self.link)


class TcpEndpoint(Endpoint):
    """An nxt-server: one thread per client, telegrams split by opcode length."""

    def __init__(self, wire: Wire, host: str = "127.0.0.1", port: int = 2727) -> None:
        super().__init__(wire)
        self._server = socket.create_server((host, port), reuse_port=False)
        self._server.settimeout(POLL)
        self.host, self.port = self._server.getsockname()[:2]
        self._clients: set[socket.socket] = set()
        self._lock = threading.Lock()

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    def _run(self) -> None:
        with self._server:
            while not self._stop.is_set():
                if not self.wire.up:
                    self._drop_clients()
                try:
                    conn, _ = self._server.accept()
                except TimeoutError:
                    continue
                if not self.wire.up:
                    conn.close()  # a dropped brick refuses connections
                    continue
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                with self._lock:
                    self._clients.add(conn)
                threading.Thread(target=self._serve, args=(conn,), daemon=True).start()
        self._drop_clients()

    def _drop_clients(self) -> None:
        with self._lock:
            clients, self._clients = self._clients, set()
        for conn in clients:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()

    def _serve(self, conn: socket.socket) -> None:
        try:
            serve_client(conn, self.wire.transact, lambda: self.wire.profile.link_type,
                         lambda: not self._stop.is_set() and self.wire.up)
        except (OSError, WireDropped):
            return
        finally:
            with self._lock:
                self._clients.discard(conn)
            conn.close()
