"""The supervisor: the fleet's Zenoh router and one bridge process per brick.

This process opens a Zenoh session in router mode on the fleet's ``listen``
endpoints; each bridge is a child process (exec'd, never a fork holding a
session) that connects to it as a client. A bridge that dies is restarted
with backoff and counted; on exit every child gets SIGTERM (its motors are
braked by the bridge) and SIGKILL if it does not go.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from nxtfleet.bridge import zconf
from nxtfleet.bridge.protocol.vocab import COLOR_KINDS
from nxtfleet.tool import USAGE

from . import lab
from .config import BrickSpec, FleetConfig

log = logging.getLogger(__name__)
BACKOFF = (0.5, 1.0, 2.0, 5.0, 10.0)  # s before restarting a bridge that died
STABLE_S = 30.0  # a bridge that ran this long starts its backoff afresh
STOP_S = 5.0


@dataclass
class Child:
    spec: BrickSpec
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    started: float = 0.0
    restarts: int = 0
    failures: int = 0  # consecutive short-lived runs, for the backoff
    next_start: float = 0.0
    exits: list[int] = field(default_factory=list)  # codes of the runs that ended unasked
    stop_code: int | None = None  # how its last run ended, once the supervisor stopped
    refused: bool = False  # it exited with USAGE: its arguments, not luck; not restarted
    stderr: threading.Thread | None = None  # logs the bridge's stderr until it closes

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def exit_text(code: int) -> str:
    """A return code as a person reads it: ``exit 1``, ``SIGABRT``."""
    if code >= 0:
        return f"exit {code}"
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


def bridge_link(spec: BrickSpec) -> str:
    """The brick's link URL; a simulated brick gets the colour sensors the fleet file plugs
    into it (``?color=PORTS``): the simulator has one only where it is told."""
    ports = [p[1:] for p, s in sorted(spec.sensors.items()) if s.kind in COLOR_KINDS]
    head, _, query = spec.link.partition("?")
    if not ports or head.partition(":")[0] != "sim" or "color=" in query:
        return spec.link
    return f"{spec.link}{'&' if query else '?'}color={','.join(ports)}"


def bridge_argv(spec: BrickSpec, endpoints: list[str], config_file: Path | None,
                secured: bool = False, bridge_mode: str = "client") -> list[str]:
    """The bridge's command line. ``secured``: ``config_file`` is the bridge's lab config
    (mode, TLS endpoints, password): no -m/-e, which would override it."""
    r = spec.rates
    mode = [] if secured else ["-m", bridge_mode]
    argv = [sys.executable, "-m", "nxtfleet", "bridge", "--brick", spec.name,
            "--link", bridge_link(spec), *mode, "--exit-with-parent", str(os.getpid()),
            "--motor-rate", str(r.motor), "--sensor-rate", str(r.sensor),
            "--battery-rate", str(r.battery), "--link-rate", str(r.link),
            "--drain-rate", str(r.drain), "--display-rate", str(r.display),
            "--telemetry-share", str(r.share),
            "--motors", ",".join(sorted(spec.motors)) or "none",
            "--sensors", ",".join(p[1:] for p in sorted(spec.sensors)) or "none"]
    for e in [] if secured else endpoints:
        argv += ["-e", e]
    if config_file:
        argv += ["-c", str(config_file)]
    return argv


def connectable(endpoint: str) -> str:
    """A listen endpoint as clients dial it (``tcp/0.0.0.0:7447`` -> 127.0.0.1)."""
    for wildcard in ("0.0.0.0", "[::]"):
        endpoint = endpoint.replace(wildcard, "127.0.0.1")
    return endpoint


def host_socket(fleet: str, host: str) -> str:
    """The unix socket a lab host's router listens on for its own bridges."""
    return f"unixsock-stream//tmp/nxtfleet-{fleet}-{host}.sock"


@dataclass
class Router:
    """This process's Zenoh node: a router on ``listen`` that bridges dial as clients, or
    (``mode="peer"``) a peer of ``connect``, which the bridges then join as peers."""

    listen: list[str]
    connect: list[str]
    mode: str = "router"


class Supervisor:
    """``bricks``: the bricks to run here (default all). ``router``: a lab host's router
    (default the fleet's own: ``zenoh.listen``/``zenoh.connect``), which the bridges
    dial."""

    def __init__(self, config: FleetConfig, bricks: list[str] | None = None,
                 router: Router | None = None) -> None:
        self.config = config
        z = config.zenoh
        self.router = router or Router(list(z.listen), list(z.connect))
        self.session: zenoh.Session | None = None
        self.endpoints = [connectable(e) for e in (
            self.router.listen if self.router.mode == "router" else self.router.connect)]
        self.children = {b.name: Child(b, self._argv(b))
                         for b in config.bricks if bricks is None or b.name in bricks}
        self._halt = threading.Event()
        self._watch: threading.Thread | None = None

    def _argv(self, spec: BrickSpec) -> list[str]:
        if self.config.security is not None:  # TLS, password: all in the lab's config
            return bridge_argv(spec, [], lab.config_for(self.config,
                                                        lab.Principal.bridge(spec.name)),
                               secured=True)
        return bridge_argv(spec, self.endpoints, self.config.zenoh.config,
                           bridge_mode="client" if self.router.mode == "router" else "peer")

    def open_router(self) -> zenoh.Session:
        """The fleet's router; with ``security:`` it runs the lab's router.json5 (TLS,
        usrpwd, ACL) and LabError says to run ``nxtfleet lab init`` if that is missing."""
        z = self.config.zenoh
        if self.config.security is not None:
            lab.require_lab(self.config, [lab.ROUTER, *(lab.Principal.bridge(c)
                                                        for c in self.children)])
            conf = zconf.make_config("router", config_file=lab.config_for(self.config,
                                                                         lab.ROUTER))
        else:
            for endpoint in self.router.listen:  # a socket file left by a killed run
                if endpoint.startswith("unixsock-stream/"):
                    Path(endpoint.split("/", 1)[1]).unlink(missing_ok=True)
            conf = zconf.make_config(self.router.mode, self.router.connect,
                                     self.router.listen, z.config)
        self.session = zenoh.open(conf)
        return self.session

    def start(self) -> None:
        for child in self.children.values():
            self._spawn(child)
        self._watch = threading.Thread(target=self._watchdog, name="supervisor", daemon=True)
        self._watch.start()

    def _spawn(self, child: Child) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        child.proc = subprocess.Popen(child.argv, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE, env=env,
                                      start_new_session=True)  # Ctrl-C reaches us, not them
        child.started = time.monotonic()
        child.stderr = threading.Thread(target=self._log_stderr, daemon=True,
                                        args=(child.spec.name, child.proc))
        child.stderr.start()
        log.info("bridge %s started (pid %d)", child.spec.name, child.proc.pid)

    @staticmethod
    def _log_stderr(name: str, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            log.warning("bridge %s: %s", name, line.decode(errors="replace").rstrip())

    def _watchdog(self) -> None:
        while not self._halt.wait(0.2):
            now = time.monotonic()
            for child in self.children.values():
                if child.proc is None or child.running:
                    continue
                if child.refused:
                    continue
                if child.next_start == 0.0:  # just noticed: schedule the restart
                    code = child.proc.returncode
                    child.exits.append(code)
                    if code == USAGE:  # a link it cannot open as given (no Bluetooth …)
                        child.refused = True
                        log.warning("bridge %s refused its link or arguments (exit %d, its "
                                    "message above): not restarted", child.spec.name, code)
                        continue
                    child.failures = 0 if now - child.started > STABLE_S else child.failures + 1
                    delay = BACKOFF[min(child.failures, len(BACKOFF) - 1)]
                    child.next_start = now + delay
                    log.warning("bridge %s exited (%s); restarting in %.1f s",
                                child.spec.name, exit_text(code), delay)
                elif now >= child.next_start and not self._halt.is_set():
                    child.next_start = 0.0
                    child.restarts += 1
                    self._spawn(child)

    def refused(self) -> set[str]:
        """The bricks whose bridge refused to start (exit USAGE): waiting cannot help."""
        return {name for name, c in self.children.items() if c.refused}

    def halt(self) -> None:
        """No restart from now on (the fleet is going down)."""
        self._halt.set()
        if self._watch is not None:
            self._watch.join(timeout=2)

    def stop(self) -> None:
        """SIGTERM every bridge at once (each brakes its motors and closes its session),
        SIGKILL those still running after STOP_S; how each ended is kept (``stop_code``,
        ``summary``) and the last lines of their stderr are logged."""
        self.halt()
        stopping = [c for c in self.children.values() if c.running]
        for child in stopping:
            child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_S
        for child in stopping:
            try:
                child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("bridge %s (pid %d) did not stop in %g s; killing it",
                            child.spec.name, child.proc.pid, STOP_S)
                child.proc.kill()
                child.proc.wait()
        for child in self.children.values():  # those that ended just before, too
            if child.proc is None:
                continue
            if child.stderr is not None:
                child.stderr.join(timeout=max(0.1, deadline - time.monotonic()))
            child.stop_code = child.proc.wait()
            if child.stop_code != 0:
                log.warning("bridge %s did not stop cleanly: %s", child.spec.name,
                            exit_text(child.stop_code))

    def unclean(self) -> list[str]:
        """The bridges whose stop did not end in exit 0."""
        return [n for n, c in self.children.items() if c.stop_code not in (None, 0)]

    def summary(self) -> str:
        """``bridges: 31 stopped cleanly, 1 not; restarts: b3=1``, after ``stop``."""
        stopped = sum(c.stop_code is not None for c in self.children.values())
        restarts = ", ".join(f"{n}={c.restarts}" for n, c in self.children.items()
                             if c.restarts) or "none"
        return (f"bridges: {stopped - len(self.unclean())} stopped cleanly, "
                f"{len(self.unclean())} not; restarts: {restarts}")

    def close_router(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None

    def pids(self) -> dict[str, int | None]:
        return {n: c.proc.pid if c.running and c.proc else None
                for n, c in self.children.items()}
