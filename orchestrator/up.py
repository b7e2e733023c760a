"""``nxtfleet up``: the whole fleet — router, bridges, sensors, programs, relays.

Without ``--once`` it runs until Ctrl-C or SIGTERM; with ``--once`` it runs the
fleet's choreography, prints a summary table and exits (0 when every step
succeeded). Either way every motor is stopped and every child ends cleanly.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import zenoh

from nxtfleet.bridge import zconf
from nxtfleet.bridge.contract import keys
from nxtfleet.bridge.protocol import NxtError
from nxtfleet.bridge.protocol.vocab import SENSOR_KINDS

from . import choreography, lab, ui
from .config import BrickSpec, FleetConfig, FleetFileError, Step, load_choreography, load_fleet
from .fleet import Fleet
from .program import ensure_program
from .relay import RelayWorker
from .supervisor import Router, Supervisor, connectable, host_socket
from .viewer import serve_web

if TYPE_CHECKING:
    from .recorder import Recorder

log = logging.getLogger(__name__)
FLEET_ROOT = keys.FLEET_ROOT  # liveliness nxtfleet/fleet/<name>: the fleet is up


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("up", help="start the fleet: router, bridges, relays (--once: run the "
                       "choreography and exit)",
                       description="Start the fleet of FLEET: a Zenoh router in this process, "
                                   "one bridge process per brick (restarted if it dies), "
                                   "sensor modes, programs and relays. Ctrl-C stops it all.")
    p.add_argument("fleet", nargs="?", type=Path, default=Path("fleet.yaml"),
                   help="fleet file (default ./fleet.yaml)")
    p.add_argument("--once", action="store_true",
                   help="run the fleet's choreography, print a summary and exit")
    p.add_argument("--timeout", type=float, default=30.0,
                   help="seconds to wait for every brick to be alive (default 30)")
    p.add_argument("--host", metavar="NAME",
                   help="on a lab host: run only the bricks whose host is NAME, behind a "
                        "router of this host that connects to the orchestrator's endpoints")
    p.add_argument("--peer", action="store_true",
                   help="with --host: no router here; the bridges join as peers")
    telemetry_arguments(p)
    p.set_defaults(func=lambda args: up_host(args.fleet, args.host, args.peer, args.timeout)
                   if args.host else up(args.fleet, args.once, args.timeout,
                                        telemetry=telemetry_options(args)))

    r = sub.add_parser("run", help="run a choreography file on the fleet (brings it up)",
                       description="Bring the fleet up as `nxtfleet up` does, run the steps "
                                   "of CHOREOGRAPHY, print a summary and stop.")
    r.add_argument("choreography", type=Path, help="a YAML list of steps (or {steps: […]})")
    r.add_argument("--fleet", type=Path, default=Path("fleet.yaml"),
                   help="fleet file (default ./fleet.yaml)")
    r.add_argument("--timeout", type=float, default=30.0,
                   help="seconds to wait for every brick to be alive (default 30)")
    telemetry_arguments(r)
    r.set_defaults(func=lambda args: up(args.fleet, True, args.timeout, args.choreography,
                                        telemetry_options(args)))


def telemetry_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("telemetry (Rerun)")
    g.add_argument("--record", metavar="FILE", type=Path,
                   help="record to FILE instead of the fleet file's telemetry.record")
    g.add_argument("--no-record", action="store_true", help="no recording file")
    g.add_argument("--serve", action="store_true",
                   help="also serve the recording live: gRPC and the web viewer "
                        "(bound to telemetry.bind, default 127.0.0.1)")
    g.add_argument("--spawn", action="store_true", help="also open the native Rerun viewer")


def telemetry_options(args: argparse.Namespace) -> dict[str, object]:
    return {"record": args.record, "no_record": args.no_record, "serve": args.serve,
            "spawn": args.spawn}


def load(path: Path) -> FleetConfig:
    """The fleet file; its problems on stderr and exit code 2 (nothing is started)."""
    try:
        return load_fleet(path)
    except FleetFileError as e:
        usage_error(e)


def usage_error(error: Exception) -> NoReturn:
    print(f"nxtfleet: {error}", file=sys.stderr, flush=True)
    raise SystemExit(2) from None


def prepare(fleet: Fleet, spec: BrickSpec) -> None:
    """The brick's configured program running (program.py), then the sensor modes of the
    fleet file: the firmware resets every input when a program starts, so modes come
    second."""
    brick = fleet[spec.name]
    if spec.program:
        ensure_program(brick, spec.program)
    for port, sensor in spec.sensors.items():
        sensor_type, mode = SENSOR_KINDS[sensor.kind]
        brick.set_input_mode(port=port, sensor_type=sensor_type, sensor_mode=mode, reply=True)


class Keeper(threading.Thread):
    """Prepares each brick whenever its link comes (back) up: after a bridge restart or a
    reconnect the brick may have lost its program, and a new bridge its sensor modes. A
    brick that cannot be prepared is tried again every RETRY_S."""

    RETRY_S = 5.0

    def __init__(self, fleet: Fleet, config: FleetConfig) -> None:
        super().__init__(name="keeper", daemon=True)
        self.fleet, self.config = fleet, config
        self.prepared: set[str] = set()
        self.revived = 0
        self._failed: dict[str, float] = {}  # brick -> when preparing it last failed
        self._halt = threading.Event()

    def prepare_all(self) -> None:
        """Every brick prepared (in parallel: a program start takes up to seconds); an
        NxtError naming each brick that could not be."""
        with ThreadPoolExecutor(max(1, len(self.config.bricks))) as pool:
            errors = [e for e in pool.map(self._prepare, self.config.bricks) if e]
        if errors:
            raise NxtError("; ".join(errors))

    def _prepare(self, spec: BrickSpec) -> str | None:
        try:
            prepare(self.fleet, spec)
        except NxtError as e:
            self._failed[spec.name] = time.monotonic()
            message = str(e) if spec.name in str(e) else f"{spec.name}: {e}"
            log.warning("cannot prepare %s", message)
            return message
        self.prepared.add(spec.name)
        self._failed.pop(spec.name, None)
        return None

    def run(self) -> None:
        while not self._halt.wait(0.2):
            alive = self.fleet.alive()
            self.prepared &= alive  # a brick that went down is prepared again when back
            for spec in self.config.bricks:
                if (spec.name in alive and spec.name not in self.prepared
                        and time.monotonic() - self._failed.get(spec.name, -1e9)
                        >= self.RETRY_S):
                    self.revived += 1
                    self._prepare(spec)

    def stop(self) -> None:
        """Stop, once the brick being prepared (if any) is done with."""
        self._halt.set()
        if self.is_alive():
            self.join(timeout=10)


def wait_for_bricks(fleet: Fleet, names: list[str], timeout: float) -> set[str]:
    ui.say(f"waiting for {len(names)} bricks: {', '.join(names)}")
    seen: set[str] = set()

    def progress(alive: set[str]) -> None:
        for name in sorted(alive - seen):
            ui.say(f"  alive: {name}")
        seen.update(alive)

    return fleet.wait_alive(names, timeout, progress)


def up(path: Path, once: bool, timeout: float, steps_file: Path | None = None,
       telemetry: dict[str, object] | None = None) -> int:
    config = load(path)
    steps: list[Step] = list(config.choreography)
    if steps_file is not None:
        try:
            steps = load_choreography(steps_file, config)
        except FleetFileError as e:
            usage_error(e)
    # bricks given to a lab host are started there (nxtfleet up --host NAME)
    sup = Supervisor(config, [b.name for b in config.bricks if b.host is None])
    try:
        session = sup.open_router()
    except zenoh.ZError as e:
        raise SystemExit(f"nxtfleet up: cannot listen on {', '.join(config.zenoh.listen)}: "
                         f"{e} (another fleet running? change zenoh.listen)") from None
    try:
        recorder = start_recorder(session, config, telemetry or {})
    except (OSError, RuntimeError) as e:
        sup.close_router()
        raise SystemExit(f"nxtfleet up: cannot start the recording: {e}") from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):  # after zenoh.open, which installs its own
        signal.signal(sig, lambda *_: stop.set())
    relays: list[RelayWorker] = []
    keeper: Keeper | None = None
    ready = None  # the fleet's liveliness token, once every brick is prepared
    fleet = Fleet(session, config, name=f"{config.name}-up", principal=lab.ORCHESTRATOR)
    t0 = time.monotonic()

    def run() -> int:
        nonlocal keeper, ready, relays
        sup.start()
        missing = wait_for_bricks(fleet, [b.name for b in config.bricks], timeout)
        if missing:
            ui.say(f"nxtfleet up: not alive after {timeout:g} s: {', '.join(sorted(missing))}")
            return 1
        keeper = Keeper(fleet, config)
        keeper.prepare_all()
        keeper.start()
        ready = session.liveliness().declare_token(keys.fleet(config.name))
        relays = [RelayWorker(session, r) for r in config.relays]
        for relay in relays:
            relay.start()
        ui.say(f"fleet {config.name!r} up: {len(config.bricks)} bricks, {len(relays)} relays "
               f"in {time.monotonic() - t0:.1f} s")
        if not once:
            ui.say("running; Ctrl-C to stop")
            stop.wait()
            return 0
        results = choreography.run(fleet, steps, lambda r: log.info("step %d: %s", r.index,
                                                                       r.detail))
        for relay in relays:
            relay.drain(2.0)
        report(config, results, relays)
        return 0 if all(r.ok for r in results) else 1

    try:
        code = run()
    except NxtError as e:
        ui.say(f"nxtfleet up: {e}")
        code = 1
    finally:
        sup.halt()  # going down: a bridge that ends now is not restarted
        t_down = time.monotonic()
        if keeper is not None:
            keeper.stop()
        if ready is not None:
            ready.undeclare()
        for relay in relays:
            relay.stop()
        fleet.close()
        sup.stop()  # the bridges' last samples and events still reach the recorder
        if recorder is not None:
            recorder.stop()
            where(recorder)
        sup.close_router()
        ui.say(f"fleet {config.name!r} down in {time.monotonic() - t_down:.1f} s; "
               f"{sup.summary()}")
    failed = recorder is not None and recorder.file_error is not None
    # a recording that failed, or a bridge that did not stop cleanly (its motors may not
    # have been braked), fails the run, at its end
    return zconf.finish(code or int(failed) or int(bool(sup.unclean())))


def up_host(path: Path, host: str, peer: bool, timeout: float) -> int:
    """A lab host's part of the fleet: its bricks' bridges behind a router of its own
    (a unix socket for them) that connects to the orchestrator's endpoints; or, with
    ``peer``, bridges that join the orchestrator's endpoints as peers."""
    config = load(path)
    mine = [b.name for b in config.bricks if b.host == host]
    if not mine:
        hosts = sorted({b.host for b in config.bricks if b.host}) or ["none"]
        raise SystemExit(f"nxtfleet up: no brick of {path} has host {host!r} "
                         f"(hosts: {', '.join(hosts)})")
    if config.security is not None:
        return up_secured_host(config, host, mine)
    central = [connectable(e) for e in config.zenoh.listen] + list(config.zenoh.connect)
    router = Router([], central, "peer") if peer else Router(
        [host_socket(config.name, host)], central)
    sup = Supervisor(config, mine, router)
    try:
        session = sup.open_router()
    except zenoh.ZError as e:
        raise SystemExit(f"nxtfleet up --host {host}: cannot open the Zenoh session: {e}"
                         ) from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    fleet = Fleet(session, config, name=f"{config.name}-{host}", principal=lab.ORCHESTRATOR)
    try:
        sup.start()
        missing = wait_for_bricks(fleet, mine, timeout)
        if missing:
            ui.say(f"nxtfleet up --host {host}: not alive after {timeout:g} s: "
                   f"{', '.join(sorted(missing))} (still trying)")
        ui.say(f"host {host!r} of fleet {config.name!r}: {len(mine)} bricks, "
               f"{'peers of' if peer else 'router connecting to'} {', '.join(central)}; "
               "Ctrl-C to stop")
        stop.wait()
    finally:
        sup.halt()
        fleet.close()
        sup.stop()
        sup.close_router()
        ui.say(f"host {host!r} down; {sup.summary()}")
    return zconf.finish(int(bool(sup.unclean())))


def up_secured_host(config: FleetConfig, host: str, mine: list[str]) -> int:
    """A secured lab host: its bridges connect straight to the fleet's router over TLS,
    each with its own lab config (certificate, password; the router's ACL applies to
    each). No router and no session here: only the lab files of these bridges."""
    lab.require_lab(config, [lab.bridge_principal(b) for b in mine])
    sup = Supervisor(config, mine)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        sup.start()
        ui.say(f"host {host!r} of fleet {config.name!r}: {len(mine)} bridges "
               f"({', '.join(mine)}) connecting over TLS to {', '.join(config.zenoh.listen)}; "
               "Ctrl-C to stop")
        stop.wait()
    finally:
        sup.stop()
        ui.say(f"host {host!r} down; {sup.summary()}")
    return zconf.finish(int(bool(sup.unclean())))


def start_recorder(session: zenoh.Session, config: FleetConfig,
                   options: dict[str, object]) -> Recorder | None:
    t = config.telemetry
    path = None if options.get("no_record") else (
        options.get("record") or t.record_path(config.name))
    serve = (t.bind, 9876) if options.get("serve") or t.serve else None
    spawn = bool(options.get("spawn") or t.spawn)
    if path is None and serve is None and not spawn:
        return None
    from .recorder import Recorder  # rerun takes a third of a second to import

    recorder = Recorder(session, config.name, [b.name for b in config.bricks],
                        Path(str(path)).absolute() if path else None, serve, spawn,
                        on_file_error=ui.say)
    recorder.start()
    if recorder.path is not None:
        ui.say(f"recording to {recorder.path}")
    if recorder.grpc_url:
        web, recorder.web_viewer = serve_web(recorder.grpc_url, t.bind)
        ui.say(f"live: {recorder.grpc_url} (web viewer {web})")
    return recorder


def where(recorder: Recorder) -> None:
    s = recorder.stats
    if recorder.path is None:
        return
    if recorder.file_error is not None:
        ui.say(f"recording FAILED: {recorder.file_error}; {recorder.path} keeps "
               f"{recorder.kept()} ({s.logged} samples received in all, {s.dropped} dropped)")
        return
    ui.say(f"recording: {recorder.path} ({s.logged} samples, {s.dropped} dropped); "
           f"view it with: nxtfleet view {recorder.path}")


def report(config: FleetConfig, results: list[choreography.StepResult],
           relays: list[RelayWorker]) -> None:
    ui.table(f"fleet {config.name}: choreography", ["#", "step", "bricks", "start skew",
                                                    "duration", "result"],
             [(r.index, r.step, ", ".join(r.bricks) or "-",
               f"{r.skew_ms:.3f} ms" if r.skew_ms is not None else "-",
               f"{r.duration_s:.2f} s", r.detail) for r in results])
    if relays:
        ui.table("relays", ["route", "received", "delivered", "overflow", "lost", "errors"],
                 [(str(w.route), w.stats.received, w.stats.delivered, w.stats.overflow,
                   w.stats.gaps, w.stats.errors) for w in relays])
    done = sum(r.ok for r in results)
    ui.say(f"{done} of {len(results)} steps succeeded")
    sys.stdout.flush()
