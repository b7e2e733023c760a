"""``nxtfleet gateway BRICK``: an nxt-server endpoint tunnelled over Zenoh to BRICK's bridge.

An unmodified nxt-python script (socket backend) connects to HOST:PORT as it would
to nxt-python's own ``nxt-server``; every telegram goes to the running bridge of
BRICK through ``nxt/BRICK/@cmd/raw`` and its reply comes back unchanged. The 0x98
greeting is answered with the link type from ``nxt/BRICK/info``, asked once per
connection. When the bridge cannot answer (link down, busy, timeout, bad telegram)
a client that waits for a reply gets a reply telegram with an error status, so
it never hangs. One thread per client, at most ``max_clients`` at once (more are
hung up on at once); the telegrams of one client stay in order. A destructive
system command (DELETE USER FLASH, BOOT, BLUETOOTH FACTORY RESET) is answered
``02 op 8A`` unless the gateway runs with --allow-destructive, and then goes to
that command's own key, which only a bridge with --allow-destructive serves.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import logging
import socket
import sys
import threading
import time
from typing import Any

import zenoh

from ..tool import CommandError, UsageError, until_signal
from . import zconf
from .contract import keys
from .contract.payloads import Error
from .protocol import Status, destructive, encode_reply, lookup_opcode, wants_reply
from .protocol.nxtserver import POLL, serve_client
from .service.gate import FLAG, what

log = logging.getLogger(__name__)

DEFAULT_PORT = 2727  # nxt-python's own nxt-server port
ALIVE_TIMEOUT = 2.0  # s for the startup check that the bridge is up
WAIT = 30.0  # s to wait for the bridge to come up (--wait)
INFO_TIMEOUT = 2.0  # s for the link type asked on each connection
LINK_TYPES = ("usb", "bluetooth")
MAX_CLIENTS = 16  # connections served at once (nxt-python opens one per brick it uses)
UNDEFINED_ERROR = Status.UNDEFINED_ERROR  # what the firmware answers a BOOT it refuses

# Status bytes for bridge errors that carry no brick status ("status": null):
# the nearest status of the spec, so nxt-python raises something sensible.
NULL_STATUS = {
    **dict.fromkeys(("link_down", "link_lost", "link_timeout", "link_error", "timeout",
                     "no_bridge"), Status.BUS_ERROR),
    "busy": Status.BUFFER_FULL,  # no free memory in communication buffer
    "invalid_request": Status.INSANE_PACKET,
    "payload_too_large": Status.INSANE_PACKET,
    "forbidden": UNDEFINED_ERROR,
}
BAD_ARGUMENTS = Status.BAD_ARGUMENTS  # anything else


def error_reply(telegram: bytes, status: int) -> bytes:
    """The reply the brick would give ``telegram`` with ``status``, of the length it expects."""
    cmd = lookup_opcode(telegram[0], telegram[1])
    if cmd is None:
        return bytes((0x02, telegram[1], status))
    return encode_reply(cmd, status)


def status_of(error: Error) -> int:
    status = error.get("status")
    if isinstance(status, int) and 0 < status < 256:
        return status
    return NULL_STATUS.get(str(error.get("error")), BAD_ARGUMENTS)


def parse_error(payload: bytes) -> Error:
    """The bridge's JSON error, or one of the same shape for Zenoh's own ("Timeout")."""
    try:
        error = json.loads(payload)
    except ValueError:
        error = None
    if isinstance(error, dict):
        return error
    text = payload.decode("utf-8", "replace")
    name = "timeout" if text.strip().lower() == "timeout" else "zenoh_error"
    return {"status": None, "error": name, "message": text}


class Gateway:
    """A listening nxt-server whose every telegram is a get on ``nxt/BRICK/@cmd/raw``."""

    def __init__(self, session: zenoh.Session, brick: str, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT, timeout: float = 3.0,
                 max_clients: int = MAX_CLIENTS, allow_destructive: bool = False,
                 server: socket.socket | None = None) -> None:
        """``server``: a listening socket to serve (default: one on ``host``:``port``)."""
        self.session, self.brick, self.timeout = session, keys.check_brick(brick), timeout
        self.max_clients, self.allow_destructive = max_clients, allow_destructive
        self.raw_key = keys.cmd(brick, "raw")
        self.refused = 0  # connections hung up on because max_clients were served
        self._server = server or socket.create_server((host, port))
        self._server.settimeout(POLL)
        self.host, self.port = self._server.getsockname()[:2]
        self._stop = threading.Event()
        self._clients: dict[socket.socket, threading.Thread] = {}
        self._lock = threading.Lock()

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    # -- Zenoh side (client threads only; never in a callback) -------------------------

    def transact(self, telegram: bytes) -> bytes | None:
        """The bridge's reply to ``telegram``; an error reply if the bridge gave none."""
        want = wants_reply(telegram)
        key, gated = self.raw_key, destructive(telegram)
        if gated is not None:
            if not self.allow_destructive:
                log.warning("gateway %s: refused %s (the gateway runs without %s)",
                            self.brick, what(gated, telegram[0]), FLAG)
                return error_reply(telegram, UNDEFINED_ERROR) if want else None
            key = keys.cmd(self.brick, gated.name)
        try:
            replies = list(self.session.get(key, payload=telegram, timeout=self.timeout))
        except zenoh.ZError as e:  # the session is closing
            replies, error = [], {"status": None, "error": "zenoh_error", "message": str(e)}
        else:
            error = {"status": None, "error": "no_bridge",
                     "message": f"no bridge answered {key}"}
        # the first ok wins; a trailing "Timeout" after it means nothing (zenoh.md P2)
        ok = next((r.ok for r in replies if r.ok is not None), None)
        if ok is not None:
            reply = ok.payload.to_bytes()
            if not want:
                return None
            if reply:
                return reply
            error = {"status": None, "error": "empty_reply",
                     "message": "the bridge sent no reply bytes"}
        elif errors := [r.err for r in replies if r.err is not None]:
            error = parse_error(errors[0].payload.to_bytes())
        log.warning("gateway %s: telegram %s: %s (%s)", self.brick, telegram.hex(),
                    error.get("message"), error.get("error"))
        return error_reply(telegram, status_of(error)) if want else None

    def fetch_link_type(self) -> str:
        """The link type from the bridge's info (usb or bluetooth); usb if it does not say."""
        try:
            for r in self.session.get(keys.info(self.brick), timeout=INFO_TIMEOUT):
                if r.ok is not None:
                    kind = json.loads(r.ok.payload.to_bytes()).get("link_type")
                    if kind in LINK_TYPES:
                        return kind
        except (zenoh.ZError, ValueError, AttributeError) as e:
            log.warning("gateway %s: no link type from %s: %s", self.brick,
                        keys.info(self.brick), e)
        return "usb"

    # -- TCP side ------------------------------------------------------------------

    def serve(self, stop: threading.Event) -> None:
        """Accept clients until ``stop`` is set (one thread each)."""
        while not stop.is_set() and not self._stop.is_set():
            try:
                conn, peer = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                break  # closed
            with self._lock:
                full = len(self._clients) >= self.max_clients
                self.refused += full
            if full:  # hung up on at once; said once until a client leaves
                conn.close()
                if self.refused == 1:
                    log.warning("gateway %s: %d clients are connected (--max-clients); "
                                "hanging up on more, from %s:%s on, until one leaves",
                                self.brick, self.max_clients, peer[0], peer[1])
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            thread = threading.Thread(target=self._client, args=(conn, peer), daemon=True,
                                      name=f"gateway-{peer[0]}:{peer[1]}")
            with self._lock:
                self._clients[conn] = thread
            thread.start()

    def _client(self, conn: socket.socket, peer: tuple[Any, ...]) -> None:
        log.info("gateway %s: client %s:%s connected", self.brick, peer[0], peer[1])
        link_type = functools.cache(self.fetch_link_type)  # asked once per connection
        try:
            serve_client(conn, self.transact, link_type, lambda: not self._stop.is_set())
        except OSError as e:
            log.info("gateway %s: client %s:%s: %s", self.brick, peer[0], peer[1], e)
        finally:
            with self._lock:
                self._clients.pop(conn, None)
                if self.refused:
                    log.info("gateway %s: a client left; %d were refused meanwhile",
                             self.brick, self.refused)
                    self.refused = 0
            conn.close()
            log.info("gateway %s: client %s:%s gone", self.brick, peer[0], peer[1])

    def close(self) -> None:
        """Stop accepting, hang up on every client, wait for their threads.

        Call it before the session closes: a daemon thread still inside a Zenoh call
        when the interpreter exits aborts the process.
        """
        self._stop.set()
        self._server.close()
        with self._lock:
            clients = dict(self._clients)
        for conn in clients:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
        for thread in clients.values():  # each finishes at most the get it is in
            thread.join(max(self.timeout, INFO_TIMEOUT) + 1)


def bridge_alive(session: zenoh.Session, brick: str, timeout: float = ALIVE_TIMEOUT) -> bool:
    replies = session.liveliness().get(keys.alive(brick, "bridge"), timeout=timeout)
    return any(r.ok is not None for r in replies)


def wait_for_bridge(session: zenoh.Session, brick: str, wait: float,
                    stop: threading.Event) -> bool:
    """Whether BRICK's bridge token shows up within ``wait`` seconds (or ``stop`` is set);
    says on stderr what it waits for when it is not there at once."""
    token = keys.alive(brick, "bridge")
    seen = threading.Event()
    watch = session.liveliness().declare_subscriber(token, lambda _: seen.set(), history=True)
    try:
        if not seen.wait(min(wait, ALIVE_TIMEOUT)):
            print(f"gateway {brick!r}: waiting up to {wait:g} s for its bridge ({token})",
                  file=sys.stderr, flush=True)
            end = time.monotonic() + wait - ALIVE_TIMEOUT
            while not seen.is_set() and not stop.is_set() and time.monotonic() < end:
                seen.wait(min(0.1, max(0.0, end - time.monotonic())))
        return seen.is_set()
    finally:
        watch.undeclare()


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Serve the nxt-server protocol of nxt-python's socket backend on "
                     "HOST:PORT and tunnel every telegram over Zenoh to the running bridge "
                     "of BRICK (nxt/BRICK/@cmd/raw).")
    p.add_argument("brick", metavar="BRICK", help="brick name, as given to nxtfleet bridge")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"TCP port to listen on (default {DEFAULT_PORT}; 0 picks a free one)")
    p.add_argument("--timeout", type=float, default=3.0,
                   help="seconds to wait for the bridge's reply to a telegram (default 3)")
    p.add_argument("--wait", type=float, default=WAIT, metavar="S",
                   help=f"seconds to wait for BRICK's bridge to come up (default {WAIT:g}); "
                        "clients that connect meanwhile are served once it is")
    p.add_argument("--max-clients", type=int, default=MAX_CLIENTS, metavar="N",
                   help=f"clients served at once; more are hung up on (default {MAX_CLIENTS})")
    p.add_argument(FLAG, action="store_true",
                   help="forward DELETE USER FLASH, BOOT and BLUETOOTH FACTORY RESET to their "
                        "own keys (the bridge must allow them too); without it they are "
                        "answered 02 op 8A")
    zconf.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    try:
        keys.check_brick(args.brick)
        if args.max_clients < 1:
            raise ValueError(f"--max-clients {args.max_clients}: at least 1")
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:  # listening first: a client that connects while the bridge comes up waits for it
        server = socket.create_server((args.host, args.port))
    except OSError as e:
        raise CommandError(f"cannot listen on {args.host}:{args.port}: {e}") from None
    with server, zconf.open_from_args(args) as session:
        stop = until_signal()  # after zenoh.open, which installs handlers of its own
        if not wait_for_bridge(session, args.brick, args.wait, stop):
            if stop.is_set():
                return 0
            raise CommandError(f"no bridge serves brick {args.brick!r} after {args.wait:g} s "
                               f"(nothing holds {keys.alive(args.brick, 'bridge')}); start "
                               f"one with `nxtfleet bridge --brick {args.brick} --link URL` "
                               "and check -e/-l/-c")
        gateway = Gateway(session, args.brick, args.host, args.port, args.timeout,
                          args.max_clients, args.allow_destructive, server)
        print(f"gateway {args.brick!r} on {gateway.address}", flush=True)
        try:
            gateway.serve(stop)
        except KeyboardInterrupt:
            pass
        finally:
            gateway.close()
    return 0
