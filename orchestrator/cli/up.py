"""``nxtfleet up``: the whole fleet — router, bridges, sensors, programs, relays.

Without ``--once`` it runs until Ctrl-C or SIGTERM; with ``--once`` it runs the
fleet's choreography, prints a summary table and exits (0 when every step
succeeded). Either way every motor is stopped and every child ends cleanly.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from nxtfleet.bridge import zconf
from nxtfleet.bridge.contract import keys
from nxtfleet.tool import CommandError, UsageError, until_signal

from .. import choreography, lab, ui
from ..config import FleetConfig, Step, load_choreography, load_fleet
from ..fleet import Fleet
from ..keeper import Keeper
from ..relay import RelayWorker
from ..supervisor import Router, Supervisor, connectable, host_socket
from ..viewer import serve_web
from .options import describe, fleet_file, port

if TYPE_CHECKING:
    from ..recorder import Recorder

log = logging.getLogger(__name__)


def configure(p: argparse.ArgumentParser) -> None:
    describe(p, "Start the fleet of FLEET: a Zenoh router in this process, one bridge "
                "process per brick (restarted if it dies), sensor modes, programs and "
                "relays. Ctrl-C stops it all.")
    fleet_file(p)
    p.add_argument("--once", action="store_true",
                   help="run the fleet's choreography, print a summary and exit")
    alive_timeout(p)
    p.add_argument("--host", metavar="NAME",
                   help="on a lab host: run only the bricks whose host is NAME, behind a "
                        "router of this host that connects to the orchestrator's endpoints")
    p.add_argument("--peer", action="store_true",
                   help="with --host: no router here; the bridges join as peers")
    telemetry_arguments(p)


def run(args: argparse.Namespace) -> int:
    if args.host:
        return up_host(args.fleet, args.host, args.peer, args.timeout)
    return up(args.fleet, args.once, args.timeout, telemetry=telemetry_options(args))


def alive_timeout(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timeout", type=float, default=30.0,
                   help="seconds to wait for every brick to be alive (default 30)")


def telemetry_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("telemetry (Rerun)")
    g.add_argument("--record", metavar="FILE", type=Path,
                   help="record to FILE instead of the fleet file's telemetry.record")
    g.add_argument("--no-record", action="store_true", help="no recording file")
    g.add_argument("--serve", action="store_true",
                   help="also serve the recording live: gRPC and the web viewer "
                        "(bound to telemetry.bind, default 127.0.0.1)")
    g.add_argument("--grpc-port", type=port, metavar="PORT",
                   help="with --serve: the live recording's gRPC port "
                        "(default telemetry.grpc_port, 9876)")
    g.add_argument("--web-port", type=port, metavar="PORT",
                   help="with --serve: the web viewer's port (default telemetry.web_port, 9090)")
    g.add_argument("--spawn", action="store_true", help="also open the native Rerun viewer")


def telemetry_options(args: argparse.Namespace) -> dict[str, object]:
    return {"record": args.record, "no_record": args.no_record, "serve": args.serve,
            "spawn": args.spawn, "grpc_port": args.grpc_port, "web_port": args.web_port}


def waiting(names: list[str]) -> None:
    ui.say(f"waiting for {len(names)} bricks: {', '.join(names)}")


def said_alive(name: str) -> None:
    ui.say(f"  alive: {name}")


def wait_for_bricks(fleet: Fleet, names: list[str], timeout: float) -> set[str]:
    waiting(names)
    seen: set[str] = set()

    def progress(alive: set[str]) -> None:
        for name in sorted(alive - seen):
            said_alive(name)
        seen.update(alive)

    return fleet.wait_alive(names, timeout, progress)


def up(path: Path, once: bool, timeout: float, steps_file: Path | None = None,
       telemetry: dict[str, object] | None = None) -> int:
    config = load_fleet(path)
    steps: list[Step] = list(config.choreography)
    if steps_file is not None:
        steps = load_choreography(steps_file, config)
    # bricks given to a lab host are started there (nxtfleet up --host NAME)
    sup = Supervisor(config, [b.name for b in config.bricks if b.host is None])
    try:
        session = sup.open_router()
    except zenoh.ZError as e:
        raise CommandError(f"cannot listen on {', '.join(config.zenoh.listen)}: {e} "
                           "(another fleet running? change zenoh.listen)") from None
    stop = until_signal()  # after zenoh.open, which installs its own; before any viewer
    try:
        recorder = start_recorder(session, config, telemetry or {})
    except (OSError, RuntimeError) as e:
        sup.close_router()
        raise CommandError(f"cannot start the recording: {e}") from None
    relays: list[RelayWorker] = []
    keeper: Keeper | None = None
    ready = None  # the fleet's liveliness token, once every brick is prepared
    fleet = Fleet(session, config, name=f"{config.name}-up", principal=lab.ORCHESTRATOR)
    t0 = time.monotonic()

    def run() -> int:
        nonlocal keeper, ready, relays
        sup.start()
        waiting([b.name for b in config.bricks])
        keeper = Keeper(fleet, config)
        missing = keeper.prepare_as_alive(timeout, said_alive, sup.refused)
        if refused := missing & sup.refused():
            raise CommandError(f"{', '.join(sorted(refused))}: the bridge refused to start "
                               "(its message above); not restarted")
        if missing:
            raise CommandError(f"not alive after {timeout:g} s: {', '.join(sorted(missing))}")
        keeper.start()
        ready = session.liveliness().declare_token(keys.fleet(config.name))
        relays = [RelayWorker(session, r) for r in config.relays]
        for relay in relays:
            relay.start()
        ui.say(f"fleet {config.name!r} up: {len(config.bricks)} bricks, {len(relays)} relays "
               f"in {time.monotonic() - t0:.1f} s")
        if not once:
            if ui.interactive():  # a terminal: the live view, its stop key, a summary
                from ..live import LiveView

                LiveView(fleet, config, sup).run(stop)
            else:
                ui.say("running; Ctrl-C to stop")
                stop.wait()
            return 0
        results = choreography.run(fleet, steps, lambda r: log.info("step %d: %s", r.index,
                                                                       r.detail))
        for relay in relays:
            relay.drain(2.0)
        report(config, results, relays)
        return 0 if all(r.ok for r in results) else 1

    try:  # a failure is raised, and reported once everything is stopped
        code = run()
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
    config = load_fleet(path)
    mine = [b.name for b in config.bricks if b.host == host]
    if not mine:
        hosts = sorted({b.host for b in config.bricks if b.host}) or ["none"]
        raise UsageError(f"no brick of {path} has host {host!r} (hosts: {', '.join(hosts)})")
    if config.security is not None:
        return up_secured_host(config, host, mine)
    central = [connectable(e) for e in config.zenoh.listen] + list(config.zenoh.connect)
    router = Router([], central, "peer") if peer else Router(
        [host_socket(config.name, host)], central)
    sup = Supervisor(config, mine, router)
    try:
        session = sup.open_router()
    except zenoh.ZError as e:
        raise CommandError(f"--host {host}: cannot open the Zenoh session: {e}") from None
    stop = until_signal()
    fleet = Fleet(session, config, name=f"{config.name}-{host}", principal=lab.ORCHESTRATOR)
    try:
        sup.start()
        missing = wait_for_bricks(fleet, mine, timeout)
        if missing:
            ui.say(f"host {host!r}: not alive after {timeout:g} s: "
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
    lab.require_lab(config, [lab.Principal.bridge(b) for b in mine])
    sup = Supervisor(config, mine)
    stop = until_signal()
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
    grpc_port = options.get("grpc_port") or t.grpc_port
    serve = (t.bind, grpc_port) if options.get("serve") or t.serve else None
    spawn = bool(options.get("spawn") or t.spawn)
    if path is None and serve is None and not spawn:
        return None
    from ..recorder import Recorder  # rerun takes a third of a second to import
    from ..recording import Rotation

    rotation = None if t.rotate is None else Rotation(
        None if t.rotate.max_mib is None else int(t.rotate.max_mib * 2**20),
        t.rotate.max_seconds, t.rotate.keep)
    recorder = Recorder(session, config.name, [b.name for b in config.bricks],
                        Path(str(path)).absolute() if path else None, serve, spawn,
                        on_file_error=ui.say, rotation=rotation,
                        include=tuple(t.filter.include), exclude=tuple(t.filter.exclude))
    recorder.start()
    if recorder.path is not None:
        ui.say(f"recording to {recorder.path}")
    if recorder.grpc_url:
        web, recorder.web_viewer = serve_web(recorder.grpc_url, t.bind,
                                             int(options.get("web_port") or t.web_port))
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
    files = recorder.files.paths if recorder.files else []
    shown = f"{files[0]} … {files[-1].name} ({len(files)} files)" if len(files) > 1 \
        else str(recorder.path)
    ui.say(f"recording: {shown} ({s.logged} samples, {s.dropped} dropped); "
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
