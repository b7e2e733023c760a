"""``from orchestrator import Fleet``: a running fleet, as seen from any Zenoh session.

>>> with Fleet.connect("fleet.yaml") as fleet:
...     fleet.wait_alive()
...     fleet["arm"].get_battery_level()
...     fleet["arm"].motor("shoulder").run(50, tacho_limit=360)
...     fleet.move(["arm.shoulder=360@75", "base.left=-180@50"])

The Fleet declares a liveliness token of its own and names it as commander of
every motion, so the bridges stop its motors if this process goes away; it lives under
``nxtfleet/commander/<principal>/``, which a secured lab's ACL lets no one else use. The
roster (which bridges and bricks are alive) follows the ``@alive`` tokens. In a secured
lab a query the ACL would deny this principal raises ``Denied`` at once, saying why.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from nxtfleet.bridge import zconf
from nxtfleet.bridge.contract import keys, payloads
from nxtfleet.bridge.protocol import NxtError

from . import deploy, lab
from .config import FleetConfig, Move, load_fleet, parse_move
from .lab import acl
from .lab.files import listen_endpoints
from .moves import MoveResult, run_move
from .remote import DEFAULT_TIMEOUT, Denied, RemoteBrick, query

WAIT_SAID_S = 2.0  # s into wait_alive when it says what it waits for
REACH_S = 1.0  # s for a new session to find a router or peer at the fleet's endpoints
COMMANDER_ROOT = keys.COMMANDER_ROOT  # nxtfleet/commander/<principal>/<name>-<hex>: dead-man
PRINCIPAL_ENV = "NXTFLEET_PRINCIPAL"  # who a client of a secured fleet is, by default
log = logging.getLogger(__name__)


def principal_of(config: FleetConfig | None, principal: str | None = None) -> str | None:
    """Who a client of a secured fleet connects as: ``principal``, else $NXTFLEET_PRINCIPAL,
    else the orchestrator. None when the fleet is not secured."""
    if config is None or config.security is None:
        return None
    return principal or os.environ.get(PRINCIPAL_ENV) or lab.ORCHESTRATOR


def session_config(config: FleetConfig | None, endpoints: Iterable[str] = (),
                   mode: str | None = None, principal: str | None = None,
                   config_file: str | Path | None = None) -> zenoh.Config:
    """A session that reaches the fleet: its listen endpoints (or ``endpoints``).

    A secured fleet (``security:``) is reached with the lab's config of ``principal``
    (see :func:`principal_of`; ``user-alice.json5`` for ``principal="alice"``): TLS,
    certificate, password. ``config_file`` names a Zenoh config to use instead; either
    way ``endpoints`` still replace the file's. A missing lab file is a ZError saying
    to run ``nxtfleet lab init``."""
    z = config.zenoh if config else None
    who = principal_of(config, principal)
    if config_file is None and who is not None:
        assert config is not None
        try:
            config_file = lab.config_for(config, who)
        except KeyError as e:
            raise zenoh.ZError(str(e.args[0])) from None
        if not Path(config_file).is_file():
            raise zenoh.ZError(f"no {config_file}: run `nxtfleet lab init` for the secured "
                               f"fleet {config.name!r}")
    if config_file is not None:  # its mode, endpoints, TLS and password
        return zconf.make_config(mode, list(endpoints), (), config_file)
    connect = list(endpoints) or ([*z.listen, *z.connect] if z else [])
    return zconf.make_config(mode or "peer", connect, (), z.config if z else None)


@dataclass
class StopResult:
    """What :meth:`Fleet.stop` did: each brick's reply (motors braked, syncs cancelled,
    program stopped) or why it could not be stopped (down, denied, link down)."""

    stopped: dict[str, payloads.Stopped] = field(default_factory=dict)
    failed: dict[str, NxtError] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failed


def dialed_endpoints(config: FleetConfig | None, principal: str | None = None) -> list[str]:
    """The endpoints a client of ``config`` dials, as it dials them: a secured fleet's from
    the principal's lab config (``tls/…``), else the fleet file's."""
    who = principal_of(config, principal)
    if config is None:
        return []
    if who is not None:
        try:
            connect = lab.read_config(lab.config_for(config, who)).get("connect") or {}
            if connect.get("endpoints"):
                return list(connect["endpoints"])
        except (KeyError, OSError, ValueError):
            pass  # no lab files yet: what lab init would write
        return listen_endpoints(lab.Lab.of(config))
    return [*config.zenoh.listen, *config.zenoh.connect]


class Unreachable(ConnectionError):
    """Nothing answers at a fleet's Zenoh endpoints: no router, no peer."""


def endpoints_of(config: FleetConfig | None, endpoints: Iterable[str] = (),
                 principal: str | None = None) -> str:
    """Where a client of the fleet connects, for messages: ``endpoints``, else what it
    dials (:func:`dialed_endpoints`)."""
    return ", ".join(list(endpoints) or dialed_endpoints(config, principal)) or "-"


def open_reaching(zconfig: zenoh.Config, where: str, reach: float = REACH_S) -> zenoh.Session:
    """A session that has found a router or a peer within ``reach`` seconds of being asked
    for; else closed, and :class:`Unreachable` naming ``where``. (A peer's session opens
    whether or not anything listens at its endpoints, and its queries then wait out their
    timeouts, so "no fleet" would look like "every brick down".)"""
    deadline = time.monotonic() + reach
    session = zenoh.open(zconfig)
    while not (any(session.info.routers_zid()) or any(session.info.peers_zid())):
        if time.monotonic() >= deadline:
            session.close()
            raise Unreachable(f"nothing reachable at {where}: no Zenoh router or peer "
                              f"answered within {reach:g} s (is the fleet up? `nxtfleet up`)")
        time.sleep(0.01)
    return session


class Fleet:
    """``principal``: who the session is in a secured lab (default principal_of(config));
    it names the commander token's namespace and what ``denial`` checks."""

    def __init__(self, session: zenoh.Session, config: FleetConfig | None = None,
                 name: str = "client", timeout: float = DEFAULT_TIMEOUT,
                 owns_session: bool = False, principal: str | None = None) -> None:
        self.session, self.config, self.timeout = session, config, timeout
        self.where = endpoints_of(config)  # the endpoints, for messages
        self._owns_session = owns_session
        self.principal = principal or principal_of(config)
        self.access = acl.Access(config, self.principal) \
            if config is not None and config.security is not None and self.principal else None
        self.commander = acl.commander_key(self.principal, name)
        self._token = session.liveliness().declare_token(self.commander)
        self._lock = threading.Lock()
        self._alive: dict[str, set[str]] = {}  # brick -> {"bridge", "brick"}
        self.losses: dict[str, int] = {}  # brick -> tokens lost so far (a restart, a drop)
        self.changed = threading.Condition(self._lock)
        self.rescues: list[Any] = []  # moves.Rescue: aborted moves still braking a brick
        self._roster = session.liveliness().declare_subscriber(
            keys.alive("*", "*"), self._on_token, history=True)

    @classmethod
    def connect(cls, fleet: str | Path | FleetConfig | None = None,
                endpoints: Iterable[str] = (), name: str = "client",
                timeout: float = DEFAULT_TIMEOUT, principal: str | None = None,
                config_file: str | Path | None = None, reach: float = REACH_S) -> Fleet:
        """Open a session to a running fleet (its ``zenoh.listen`` endpoints by default);
        :class:`Unreachable` when nothing answers there within ``reach`` seconds.

        A secured fleet: as ``principal`` (default $NXTFLEET_PRINCIPAL, else the
        orchestrator), or with ``config_file``. A user's commander token is
        ``nxtfleet/commander/<user>/<name>-…``, the only ones the router lets it declare."""
        config = load_fleet(fleet) if isinstance(fleet, (str, Path)) else fleet
        who = principal_of(config, principal) if config_file is None else principal
        zconfig = session_config(config, endpoints, principal=who, config_file=config_file)
        if who is None and config_file is not None:  # the file's user, if it names one
            try:
                who = json.loads(zconfig.get_json("transport/auth/usrpwd/user")) or None
            except (zenoh.ZError, ValueError):
                who = None
        session = open_reaching(zconfig, endpoints_of(config, endpoints), reach)
        fleet = cls(session, config, name, timeout, owns_session=True, principal=who)
        fleet.where = endpoints_of(config, endpoints)
        return fleet

    def close(self) -> None:
        """Close, once every aborted move's motors are braked (or given up on)."""
        try:
            for rescue in list(self.rescues):
                rescue.join()  # each ends within moves.RESCUE_S
        finally:
            self._roster.undeclare()
            self._token.undeclare()
            if self._owns_session:
                self.session.close()

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- roster ------------------------------------------------------------------------

    def _on_token(self, sample: zenoh.Sample) -> None:  # Zenoh callback: bookkeeping only
        key = keys.parse(sample.key_expr)
        if key is None or key.kind != "alive":
            return
        brick, what = key.brick, key.name
        with self.changed:
            tokens = self._alive.setdefault(brick, set())
            if sample.kind == zenoh.SampleKind.PUT:
                tokens.add(what)
            else:
                tokens.discard(what)
                self.losses[brick] = self.losses.get(brick, 0) + 1
            self.changed.notify_all()

    def roster(self) -> dict[str, set[str]]:
        """{brick: tokens alive} for every brick seen: "bridge" and/or "brick"."""
        with self._lock:
            return {b: set(t) for b, t in self._alive.items()}

    def alive(self) -> set[str]:
        """Bricks whose link answers (``@alive/brick``)."""
        with self._lock:
            return {b for b, t in self._alive.items() if "brick" in t}

    def names(self) -> list[str]:
        if self.config:
            return [b.name for b in self.config.bricks]
        return sorted(self.roster())

    def wait_alive(self, bricks: Iterable[str] | None = None, timeout: float = 30.0,
                   progress: Callable[[set[str]], None] | None = None,
                   quiet: bool = False,
                   lost: Callable[[], set[str]] | None = None) -> set[str]:
        """Wait until ``bricks`` (default: the fleet's) are alive; the ones still missing,
        after ``timeout`` or as soon as each of them is ``lost()`` (it will not come: its
        bridge refused to start). A wait that lasts says (a warning) what it waits for,
        and where, unless ``quiet`` or ``progress`` (the caller says it)."""
        quiet = quiet or progress is not None
        wanted = set(bricks if bricks is not None else self.names())
        start = time.monotonic()
        said = False
        with self.changed:
            while True:
                alive = {b for b, t in self._alive.items() if "brick" in t}
                if progress:
                    progress(alive & wanted)
                now = time.monotonic()
                if (wanted <= alive or now - start >= timeout
                        or (lost is not None and wanted - alive <= lost())):
                    if not wanted <= alive and said:
                        log.warning("gave up after %g s: no %s", timeout,
                                    self._tokens(wanted - alive))
                    return wanted - alive
                if not said and not quiet and now - start >= WAIT_SAID_S:
                    log.warning("waiting up to %g s for %s at %s", timeout,
                                self._tokens(wanted - alive), self.where)
                    said = True
                self.changed.wait(min(timeout - (now - start), 0.5))

    @staticmethod
    def _tokens(bricks: set[str]) -> str:
        return ", ".join(keys.alive(b, "brick") for b in sorted(bricks))

    # -- bricks ------------------------------------------------------------------------

    def denial(self, key: str) -> str | None:
        """Why the lab's ACL denies this principal a query on ``key`` (None: it does not,
        or the fleet is not secured)."""
        return self.access.denial(key) if self.access is not None else None

    def move_denial(self, move: Move) -> str | None:
        """Why the ACL keeps this principal from arming ``move`` or reading its motors."""
        return next((why for key in [keys.cmd("*", "sync"), *(
            keys.cmd(t.brick, "get_output_state") for t in move.targets)]
            if (why := self.denial(key))), None)

    def __getitem__(self, name: str) -> RemoteBrick:
        spec = self.config.brick(name) if self.config else None  # KeyError: not in the fleet
        motors = {role: port for port, role in spec.motors.items()} if spec else {}
        sensors = {s.role: (port, s.kind) for port, s in spec.sensors.items()} if spec else {}
        return RemoteBrick(self.session, name, self.commander, self.timeout, motors, sensors,
                           self.denial)

    def __iter__(self):
        return iter(self[n] for n in self.names())

    def send(self, brick: str, inbox: int, message: str | bytes) -> None:
        """MESSAGEWRITE to a brick's inbox (0-9), checked: the brick's status is raised."""
        field = {"message_hex": message.hex()} if isinstance(message, bytes) else {
            "message": message}
        query(self.session, brick, "message_write",
              {"inbox": inbox, **field, "reply": True}, self.timeout, denial=self.denial)

    def stop(self, bricks: Iterable[str] | None = None, programs: bool = False,
             timeout: float | None = None) -> StopResult:
        """The stop button: every motor of ``bricks`` (default: the fleet's, and any other
        bridge alive) braked at the top of its link's queue, armed syncs cancelled, and with
        ``programs`` the running programs stopped first. All bricks are asked at once."""
        if bricks is None:  # in a secured lab, the bricks this principal may command
            bricks = [b for b in [*self.names(), *sorted(self.roster())]
                      if not self.denial(keys.cmd(b, "stop"))]
        names = list(dict.fromkeys(bricks))
        body = {"programs": True} if programs else {}
        wait = self.timeout if timeout is None else timeout

        def one(name: str) -> tuple[str, payloads.Stopped | NxtError]:
            try:
                return name, json.loads(query(self.session, name, "stop", body, wait,
                                              denial=self.denial))
            except NxtError as e:
                return name, e

        result = StopResult()
        if not names:
            return result
        with ThreadPoolExecutor(min(16, len(names))) as pool:
            for name, out in pool.map(one, names):
                if isinstance(out, NxtError):
                    result.failed[name] = out
                else:
                    result.stopped[name] = out
        return result

    def push(self, paths: str | Path | Iterable[str | Path], bricks: Iterable[str] | None = None,
             start: bool = False, verify: str = "size") -> list[deploy.Pushed]:
        """Upload local files to ``bricks`` (default: every brick of the fleet) in parallel:
        a ``deploy.Pushed`` row per brick and file (uploaded, replaced, skipped, failed with
        why; ``start``: the program started). See orchestrator/deploy.py."""
        one = isinstance(paths, str | Path)
        return deploy.push(self, [paths] if one else paths, bricks, start, verify)

    def move(self, move: Move | Iterable[str], **options: Any) -> MoveResult:
        """A synchronized move (orchestrator.moves.run_move): a Move, or targets such as
        "arm.A=360@75" with the options finish, sync and timeout."""
        if not isinstance(move, Move):
            move = parse_move(list(move), self.config, **options)
        if why := self.move_denial(move):
            raise Denied("*", "sync", why)
        return run_move(self, move)
