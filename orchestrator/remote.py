"""One brick of a running fleet, reached through its bridge over Zenoh.

Every direct command of the table is a method (``arm.get_battery_level()``),
each call has an explicit timeout, and a bridge's ``reply_err`` comes back as
the same exception classes a local link raises: ``StatusError`` and its
subclasses for the brick's status bytes, ``RemoteError`` for what the bridge
refused (``link_down``, ``busy``, ``invalid_request``…). A query the lab's ACL
denies is ``Denied`` at once; ``NoReply`` is a bridge that did not answer.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from nxtfleet.bridge.contract import keys
from nxtfleet.bridge.protocol import BY_NAME, NxtError
from nxtfleet.bridge.protocol.files import file_source
from nxtfleet.bridge.protocol.status import status_error
from nxtfleet.bridge.protocol.vocab import MOTOR_PORTS, STOPS

DEFAULT_TIMEOUT = 5.0
ROUTE_RETRY_S = 0.05
# an upload or download waits this long, and a second more for each 1,000 bytes (a
# Bluetooth link writes ~2 KB/s, 125 bytes per ~60 ms round trip)
FILE_TIMEOUT_S, FILE_S_PER_KB = 10.0, 1.0


class RemoteError(NxtError):
    """A bridge refused or could not run a command; ``error`` is its JSON error name."""

    def __init__(self, brick: str, command: str, error: str, message: str) -> None:
        super().__init__(f"{brick}.{command}: {message}")
        self.brick, self.command, self.error = brick, command, error


class NoReply(RemoteError):
    """No bridge answered within the timeout (not running, or not reachable)."""


class Denied(RemoteError):
    """The lab's ACL denies this principal the query (Zenoh would answer nothing)."""

    def __init__(self, brick: str, command: str, why: str) -> None:
        super().__init__(brick, command, "denied", why)
        self.why = why

    def __str__(self) -> str:
        return self.why  # it names the key and the principal


class UploadFailed(RemoteError):
    """An upload the bridge could not finish: ``error`` says why (no_space, link_lost …),
    ``body`` is its JSON (bytes_written, file_size, partial, free_flash for no space)."""

    def __init__(self, brick: str, body: dict[str, Any]) -> None:
        super().__init__(brick, "upload_file", str(body.get("error")), str(body.get("message")))
        self.body, self.status = body, body.get("status")


Denial = Callable[[str], "str | None"]  # key -> why the ACL denies a query on it, or None


def raise_reply_error(brick: str, command: str, payload: bytes) -> None:
    try:
        body = json.loads(payload)
    except ValueError:
        text = payload.decode(errors="replace")
        if text == "Timeout":  # Zenoh's own reply: the query timed out with no answer
            raise NoReply(brick, command, "no_reply", "no bridge answered in time "
                          f"(Zenoh: Timeout; is nxt/{brick}/@alive/bridge up?)") from None
        body = {"status": None, "error": "error", "message": text}
    if "bytes_written" in body:  # an upload's own error: why, and how far it got
        raise UploadFailed(brick, body)
    if body.get("status") is not None:
        raise status_error(int(body["status"]), f"{brick}.{command}")
    raise RemoteError(brick, command, str(body.get("error")), str(body.get("message")))


def query(session: zenoh.Session, brick: str, name: str, body: dict[str, Any] | bytes,
          timeout: float = DEFAULT_TIMEOUT, key: str | None = None,
          denial: Denial | None = None) -> bytes:
    """One query to ``nxt/<brick>/@cmd/<name>`` (or ``key``); the reply payload, or an
    exception. ``denial`` (the lab's ACL, see Fleet.denial) raises Denied at once for a
    query the router would drop: Zenoh answers those with nothing, like a missing bridge."""
    key = key or keys.cmd(brick, name)
    if denial is not None and (why := denial(key)):
        raise Denied(brick, name, why)
    payload = body if isinstance(body, bytes) else json.dumps(body).encode()
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        for reply in session.get(key, payload=payload, timeout=left):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise_reply_error(brick, name, reply.err.payload.to_bytes())
        # no route to a queryable yet (a session just opened, a bridge restarting):
        # Zenoh answers nothing at once, so ask again until the timeout
        time.sleep(min(ROUTE_RETRY_S, max(0.0, deadline - time.monotonic())))
    raise NoReply(brick, name, "no_reply", f"no bridge answered within {timeout:g} s "
                  f"(is nxt/{brick}/@alive/bridge up?)")


def bridge_ids(session: zenoh.Session, bricks: list[str],
               timeout: float = DEFAULT_TIMEOUT) -> dict[str, str | None]:
    """{brick: Zenoh id of the session that answers ``nxt/<brick>/info``}, asked of all at
    once: the bridge that holds the brick's ``@alive/bridge`` token (under a lab's ACL only
    that brick's bridge may serve either); None when nothing answered."""
    pending = {b: session.get(keys.info(b), timeout=timeout) for b in bricks}
    out: dict[str, str | None] = {}
    for brick, replies in pending.items():
        out[brick] = None
        for reply in replies:
            if reply.ok is not None and reply.replier_id is not None:
                out[brick] = str(reply.replier_id.zid)
    return out


def file_timeout(size: int) -> float:
    return FILE_TIMEOUT_S + FILE_S_PER_KB * size / 1000


class Motor:
    """A motor port of a brick, by role or letter."""

    def __init__(self, brick: RemoteBrick, port: str) -> None:
        self.brick, self.port = brick, port

    def run(self, power: int, tacho_limit: int = 0, **fields: Any) -> None:
        self.brick.set_output_state(port=self.port, power=power,
                                    mode=["MOTORON", "REGULATED"],
                                    regulation_mode="MOTOR_SPEED", run_state="RUNNING",
                                    tacho_limit=tacho_limit, **fields)

    def stop(self, brake: bool = True) -> None:
        self.brick.set_output_state(port=self.port, **STOPS["brake" if brake else "float"])

    def state(self) -> dict[str, Any]:
        return self.brick.get_output_state(port=self.port)


class Sensor:
    def __init__(self, brick: RemoteBrick, port: str, kind: str) -> None:
        self.brick, self.port, self.kind = brick, port, kind

    def read(self) -> dict[str, Any]:
        return self.brick.get_input_values(port=self.port)


class RemoteBrick:
    """A brick's bridge: ``call(name, **fields)`` and one method per direct command.

    ``commander`` (a liveliness key the caller holds) is added to motion
    commands, so the bridge stops them if the caller goes away.
    """

    def __init__(self, session: zenoh.Session, name: str, commander: str | None = None,
                 timeout: float = DEFAULT_TIMEOUT, motors: dict[str, str] | None = None,
                 sensors: dict[str, tuple[str, str]] | None = None,
                 denial: Denial | None = None) -> None:
        self.session, self.name = session, keys.check_brick(name)
        self.commander, self.timeout, self.denial = commander, timeout, denial
        self._motors = motors or {}  # role -> port letter
        self._sensors = sensors or {}  # role -> (port, kind)

    def call(self, name: str, *, timeout: float | None = None, **fields: Any) -> dict[str, Any]:
        if self.commander and name == "set_output_state":
            fields.setdefault("commander", self.commander)
        out = query(self.session, self.name, name, fields,
                    self.timeout if timeout is None else timeout, denial=self.denial)
        return json.loads(out) if out else {}

    def raw(self, telegram: bytes, timeout: float | None = None) -> bytes:
        return query(self.session, self.name, "raw", telegram,
                     self.timeout if timeout is None else timeout, denial=self.denial)

    def info(self, timeout: float | None = None) -> dict[str, Any]:
        return json.loads(query(self.session, self.name, "info", b"",
                                self.timeout if timeout is None else timeout,
                                keys.info(self.name), self.denial))

    # -- whole files (the bridge's list_files, upload_file, download_file, delete_file) --

    def files(self, pattern: str = "*.*", timeout: float | None = None) -> dict[str, Any]:
        """{"files": [{"file_name", "file_size"}], "free_flash"}: the brick's files
        matching ``pattern`` (newest first) and its free flash."""
        return self.call("list_files", pattern=pattern, timeout=timeout)

    def upload(self, source: str | Path | bytes, name: str | None = None,
               verify: str = "size", stop: bool = True,
               timeout: float | None = None) -> dict[str, Any]:
        """Put a local file (or bytes, with ``name``) on the brick; {"result": "uploaded" |
        "replaced" | "skipped", "seconds", …}. Skipped when the brick holds the same; a
        different file of the name is replaced (its program stopped first unless
        ``stop`` is false); verified by size (``verify="read"``: read back too).
        RemoteError (``error``: no_space, link_lost …) says why not."""
        data, name = file_source(source, name)
        return self.call("upload_file", file_name=name, data=data.hex(), verify=verify,
                         stop=stop, timeout=timeout or file_timeout(len(data)))

    def download(self, name: str, timeout: float | None = None) -> bytes:
        reply = self.call("download_file", file_name=name,
                          timeout=timeout or file_timeout(128 * 1024))
        return bytes.fromhex(reply["data"])

    def delete(self, file_name: str, stop: bool = False,
               timeout: float | None = None) -> bool:
        """Delete a file; False if there was none (``stop``: stop a program running it)."""
        return self.call("delete_file", file_name=file_name, stop=stop,
                         timeout=timeout)["deleted"]

    def motor(self, role_or_port: str) -> Motor:
        port = self._motors.get(role_or_port, role_or_port)
        if port not in MOTOR_PORTS:
            raise KeyError(f"{self.name}: no motor {role_or_port!r} (roles: "
                           f"{', '.join(self._motors) or 'none'}; ports A, B, C)")
        return Motor(self, port)

    def sensor(self, role: str) -> Sensor:
        if role not in self._sensors:
            raise KeyError(f"{self.name}: no sensor {role!r} (roles: "
                           f"{', '.join(self._sensors) or 'none'})")
        return Sensor(self, *self._sensors[role])

    @property
    def motors(self) -> dict[str, Motor]:
        return {role: Motor(self, port) for role, port in self._motors.items()}

    @property
    def sensors(self) -> dict[str, Sensor]:
        return {role: Sensor(self, port, kind) for role, (port, kind) in self._sensors.items()}

    def __getattr__(self, name: str) -> Callable[..., dict[str, Any]]:
        if name in BY_NAME:
            return functools.partial(self.call, name)
        raise AttributeError(name)

    def __repr__(self) -> str:
        return f"RemoteBrick({self.name!r})"
