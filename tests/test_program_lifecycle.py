"""Programs on real firmware semantics, end to end: the bridge's drain and `nxtfleet up`.

The simulator runs programs as LEGO 1.29 does (tests/test_sim_programs.py): a start
only asks the UI, a running program keeps running, queues die with the program. Here
the bridge (a real process, spoken to over Zenoh) and the orchestrator must cope.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
import zenoh
from helpers import (
    BridgeProcess,
    call,
    client_config,
    free_port,
    nxtfleet,
    reaped,
    start_bridge,
    start_sim,
    terminated,
    wait_for,
)

from nxtfleet.bridge.client import Brick
from nxtfleet.bridge.link import open_link
from nxtfleet.bridge.protocol import EmptyMailboxError
from nxtfleet.bridge.sim.vm import nbc
from nxtfleet.orchestrator import program
from nxtfleet.orchestrator.fleet import Fleet
from nxtfleet.orchestrator.remote import RemoteBrick, RemoteError

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)


@pytest.fixture
def bridge(request: pytest.FixtureRequest) -> Iterator[tuple[zenoh.Session, str]]:
    name = f"life{request.node.name.__hash__() & 0xFFFF:x}"
    b: BridgeProcess = start_bridge(name, f"sim:{name}", "--motor-rate", "0",
                                    "--sensor-rate", "0", "--battery-rate", "0")
    with zenoh.open(client_config(b.endpoint)) as s:
        wait_for(lambda: list(s.liveliness().get(f"nxt/{name}/@alive/brick", timeout=1)))
        yield s, name
    assert b.stop() == 0


def collect(sub: zenoh.Subscriber, until, timeout: float = 10.0) -> list[zenoh.Sample]:
    got: list[zenoh.Sample] = []
    deadline = time.monotonic() + timeout
    while not until(got) and time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.005)
        else:
            got.append(sample)
    return got


def events(samples: list[zenoh.Sample], kind: str) -> list[dict]:
    return [json.loads(s.payload.to_bytes()) for s in samples
            if str(s.key_expr).endswith(f"/event/{kind}")]


@pytest.mark.quiet  # the drain's or the brick's timing: no ordinary test meanwhile
@pytest.mark.parametrize("wait", ["sleep", "retry"])
def test_30_messages_at_33_hz_after_start_program_all_arrive(bridge, wait: str) -> None:
    """The drain starts as soon as the bridge's own start is confirmed ("sleep": no query
    of the client shows the program) or a reply shows it alive ("retry": MESSAGEWRITE
    until it is 0x00); with a 1 Hz poll only the last 5 of these arrived."""
    s, brick = bridge
    sub = s.declare_subscriber(f"nxt/{brick}/mailbox/*", zenoh.handlers.FifoChannel(1000))
    assert call(s, brick, "start_program", {"file_name": "echo.rxe"})[0]
    if wait == "sleep":
        time.sleep(0.2)  # the brick starts it within milliseconds
    else:
        wait_for(lambda: call(s, brick, "message_write", {"inbox": 0, "message": "m0"})[0],
                 step=0.001)
    for i in range(0 if wait == "sleep" else 1, 30):
        ok, body = call(s, brick, "message_write", {"inbox": 0, "message": f"m{i}"})
        assert ok, body
        time.sleep(1 / 33)
    got = collect(sub, lambda g: len(g) >= 30)
    assert [x.payload.to_bytes() for x in got] == [f"m{i}".encode() for i in range(30)]
    call(s, brick, "stop_program", {})


@pytest.mark.quiet  # the drain's or the brick's timing: no ordinary test meanwhile
def test_a_program_that_ends_by_itself_is_drained_and_reported(bridge) -> None:
    """report.rxe posts five results 0.5 s after its start and ends 0.1 s later; the
    drain takes them in time, and the end event says so."""
    s, brick = bridge
    sub = s.declare_subscriber(f"nxt/{brick}/**", zenoh.handlers.FifoChannel(1000))
    assert call(s, brick, "start_program", {"file_name": "report.rxe"})[0]
    got = collect(sub, lambda g: events(g, "program_ended"))
    assert events(got, "program_started") == [
        {"program": "report.rxe", "t_ns": events(got, "program_started")[0]["t_ns"]}]
    results = [x.payload.to_bytes() for x in got if str(x.key_expr).endswith("/mailbox/10")]
    assert results == [f"result {i}".encode() for i in range(5)]
    (ended,) = events(got, "program_ended")
    assert (ended["program"], ended["cause"], ended["drained"], ended["unread"]) == (
        "report.rxe", "ended", {"10": 5}, [])
    assert ended["status"] == "PROG_OK" and "error" not in ended  # Command.mod's ProgStatus
    assert 0 < ended["unchecked_ms"] < 1000  # every box was read empty shortly before


@pytest.mark.quiet  # the drain's or the brick's timing: no ordinary test meanwhile
def test_a_stopped_program_is_reported_with_what_was_drained(bridge) -> None:
    s, brick = bridge
    sub = s.declare_subscriber(f"nxt/{brick}/event/program_$*", zenoh.handlers.FifoChannel(100))
    assert call(s, brick, "start_program", {"file_name": "echo.rxe"})[0]
    wait_for(lambda: call(s, brick, "message_write", {"inbox": 3, "message": "one"})[0])
    time.sleep(0.3)  # drained
    assert call(s, brick, "stop_program", {})[0]
    got = collect(sub, lambda g: events(g, "program_ended"))
    (ended,) = events(got, "program_ended")
    assert (ended["program"], ended["cause"], ended["drained"]) == ("echo.rxe", "stopped",
                                                                    {"13": 1})
    assert ended["status"] == "PROG_ABORT"


@pytest.mark.skipif(nbc.find() is None, reason=nbc.MISSING)
@pytest.mark.parametrize("link", ["sim", "tcp"])
def test_a_failing_program_is_reported_with_its_error(tmp_path: Path, link: str) -> None:
    """A program that indexes past an array ends with PROG_ERROR: the end event says so
    on any link (ProgStatus, read over READ IO MAP); a sim: link adds the error, clump and
    program counter; `nxtfleet sim` logs them."""
    source = 'task main() { int a[2]; int i = 9; Wait(200); NumOut(0, 0, a[i]); }'
    (tmp_path / "fail.rxe").write_bytes(nbc.compile_nxc(source))
    name = f"fail{link}"
    sim = None
    if link == "sim":
        url = f"sim:{name}?program={tmp_path / 'fail.rxe'}"
    else:
        sim = start_sim(name, "--tcp", "127.0.0.1:0", "--program", str(tmp_path / "fail.rxe"))
        url = f"tcp:{sim.tcp}"
    b = start_bridge(name, url, "--motor-rate", "0", "--sensor-rate", "0")
    try:
        with zenoh.open(client_config(b.endpoint)) as s:
            wait_for(lambda: list(s.liveliness().get(f"nxt/{name}/@alive/brick", timeout=1)))
            sub = s.declare_subscriber(f"nxt/{name}/event/program_$*",
                                       zenoh.handlers.FifoChannel(100))
            assert call(s, name, "start_program", {"file_name": "fail.rxe"})[0]
            (ended,) = events(collect(sub, lambda g: events(g, "program_ended")),
                              "program_ended")
    finally:
        assert b.stop() == 0
        if sim is not None:
            sim.stop()
    assert (ended["program"], ended["cause"], ended["status"]) == ("fail.rxe", "ended",
                                                                   "PROG_ERROR")
    if link == "sim":
        assert ended["error"].startswith("ERR_ARG in clump 0") and "index 9" in ended["error"]
        assert ended["clump"] == 0 and ended["pc"] > 0
    else:
        assert "error" not in ended  # a tcp: link knows what a brick tells: ProgStatus
        err = sim.proc.stderr.read()
        assert "fail.rxe ended with PROG_ERROR: ERR_ARG in clump 0" in err and "pc " in err


# -- ensure_program (what `up` and its keeper do) on the simulated firmware -----------------

class Local(Brick):
    """The local client (bridge/client.py) with a name: on an in-process sim link, or on
    ``url``."""

    def __init__(self, name: str, url: str | None = None) -> None:
        super().__init__(open_link(url or f"sim:{name}"))
        self.name, self.sim = name, getattr(self.link, "brick", None)


def echoed(brick: Brick, box: int) -> bytes | None:
    try:
        return brick.message_read(remote_inbox=box, remove=True)["message"]
    except EmptyMailboxError:
        return None


def test_ensure_program_stops_another_waits_out_the_display_and_confirms(brick_name) -> None:
    brick = Local(brick_name)
    brick.start_program(file_name="idle.rxe")
    wait_for(lambda: program.running(brick) == "idle.rxe")
    t0 = time.monotonic()
    program.ensure_program(brick, "echo.rxe")
    assert program.running(brick) == "echo.rxe"
    assert time.monotonic() - t0 >= program.END_DISPLAY_S  # it waited the display out


def test_ensure_program_keeps_the_same_program_and_its_queues(brick_name) -> None:
    brick = Local(brick_name)
    brick.start_program(file_name="echo.rxe")
    wait_for(lambda: program.running(brick))
    brick.message_write(inbox=1, message="kept")
    program.ensure_program(brick, "ECHO.RXE")  # the loader's names are case-blind
    assert program.running(brick) == "echo.rxe"
    assert wait_for(lambda: echoed(brick, 11)) == b"kept"  # echo.rxe polls every 20 ms


@pytest.mark.quiet  # the drain's or the brick's timing: no ordinary test meanwhile
def test_ensure_program_retries_a_start_lost_in_an_unseen_end_display(brick_name) -> None:
    brick = Local(brick_name)
    brick.start_program(file_name="idle.rxe")
    wait_for(lambda: program.running(brick))
    brick.stop_program()  # just stopped: the brick shows the end for 0.75 s
    program.ensure_program(brick, "echo.rxe")
    assert program.running(brick) == "echo.rxe"
    assert sum(1 for _, t in brick.sim.arrivals if t[1] == 0x00) == 3  # idle, lost, echo


def test_ensure_program_gives_up_with_the_brick_and_what_it_saw(brick_name) -> None:
    brick = Local(brick_name)
    brick.play_sound_file(loop=True, file_name="! Attention.rso")  # starts wait for it
    with pytest.raises(program.ProgramStartError) as info:
        program.ensure_program(brick, "echo.rxe", attempts=2)
    assert str(info.value) == (f"{brick_name}: cannot start echo.rxe after 2 attempts: no "
                               f"program running {program.CONFIRM_S:g} s after STARTPROGRAM")


# -- nxtfleet up on a brick that already runs another program ------------------------------

def test_up_once_ends_with_the_configured_program_on_a_tcp_brick_running_another(
        tmp_path: Path) -> None:
    """A brick (nxtfleet sim --tcp) already runs idle.rxe; the fleet says echo.rxe and its
    choreography needs the echo: up stops idle, waits out the end display, starts echo and
    confirms it by name."""
    sim = start_sim("TCPUP", "--tcp", "127.0.0.1:0")
    try:
        b = start_bridge("pre", f"tcp:{sim.tcp}", "--motor-rate", "0", "--sensor-rate", "0")
        with zenoh.open(client_config(b.endpoint)) as s:
            wait_for(lambda: list(s.liveliness().get("nxt/pre/@alive/brick", timeout=1)))
            assert call(s, "pre", "start_program", {"file_name": "idle.rxe"})[0]
            wait_for(lambda: json.loads(call(s, "pre", "get_current_program_name", {})[1])
                     .get("file_name") == "idle.rxe")
        assert b.stop() == 0
        fleet = {"name": "tcpup", "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]},
                 "bricks": [{"name": "solo", "link": f"tcp:{sim.tcp}", "program": "echo.rxe"}],
                 "choreography": [{"send": {"to": "solo/0", "message": "ping"}},
                                  {"wait_message": {"from": "solo/10", "timeout": 5,
                                                    "equals": "ping"}}]}
        path = tmp_path / "fleet.yaml"
        path.write_text(yaml.safe_dump(fleet, sort_keys=False))
        proc = nxtfleet("up", "--once", "--no-record", str(path))
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, out + err
        assert "2 of 2 steps succeeded" in out, out
        assert "Traceback" not in err
    finally:
        sim.stop()


def running_once_linked(brick: RemoteBrick) -> str | None:
    """The program running, or None while the restarted bridge's link is not up yet (the
    simulated brick may still be closing the killed bridge's connection)."""
    try:
        return program.running(brick)
    except RemoteError as e:
        if e.error != "link_down":
            raise
        return None


def test_the_keeper_restores_the_configured_program_after_a_bridge_restart(
        tmp_path: Path) -> None:
    """While the fleet runs, someone swaps the brick's program; its bridge is killed and
    restarted by the supervisor: the keeper ends with the configured program again."""
    sim = start_sim("KEEP", "--tcp", "127.0.0.1:0")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fleet = {"name": "keep", "zenoh": {"listen": [endpoint]},
             "bricks": [{"name": "solo", "link": f"tcp:{sim.tcp}", "program": "echo.rxe"}]}
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(fleet, sort_keys=False))
    try:
        with reaped(nxtfleet("up", "--no-record", str(path))) as proc:
            with Fleet.connect(path, name="test", reach=30) as f:  # up starts meanwhile
                wait_for(lambda: any(r.ok is not None for r in f.session.liveliness().get(
                    "nxtfleet/fleet/keep", timeout=1.0)), timeout=30)  # prepared
                assert program.running(f["solo"]) == "echo.rxe"
                with Local("solo", f"tcp:{sim.tcp}") as other:  # a second client of the brick
                    program.ensure_program(other, "idle.rxe")
                pid = f["solo"].info()["pid"]
                os.kill(pid, signal.SIGKILL)
                wait_for(lambda: f["solo"].info()["pid"] != pid, timeout=30)
                wait_for(lambda: running_once_linked(f["solo"]) == "echo.rxe", timeout=30)
            out, err = terminated(proc)
            assert proc.returncode == 0, out + err
    finally:
        sim.stop()
