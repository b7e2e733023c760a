"""Errors that say what is wrong, fast: the CLI run as a user runs it, against a real bridge.

Nothing reachable, a brick that is down, one that does not exist (a lab's "denied" is
test_acl's), link options checked per scheme, one exit code per mistake in every tool, the
viewer without a display, Bluetooth without sockets, and dead-man events only for motors
actually stopped.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from helpers import ROOT, BridgeProcess, client_config, free_port, run, start_bridge, wait_for

from bench.harness import child_env, nxtfleet_argv
from nxtfleet.bridge.link import LinkURLError, check_url
from nxtfleet.cli import TOOLS
from nxtfleet.cli import main as cli_main
from nxtfleet.orchestrator.fleet import Fleet, Unreachable

QUIET = ("--sensor-rate", "0", "--battery-rate", "0", "--motor-rate", "0")
REACHING = {  # the tools that talk to a running fleet: their arguments for brick B
    "status": ("status", "{b}"),
    "send": ("send", "{b}", "0", "hi"),
    "move": ("move", "{b}.A=90@50"),
    "listen": ("listen", "{b}", "--count", "1", "--duration", "2"),
    "stop": ("stop", "{b}"),
}


def args_for(tool: str, brick: str) -> list[str]:
    return [a.format(b=brick) for a in REACHING[tool]]


def cli(cwd: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    done = run(cwd, *args, timeout=timeout)
    assert "Traceback" not in done.stderr, done.stderr
    return done


@pytest.fixture(scope="module")
def bridge() -> Iterator[BridgeProcess]:
    b = start_bridge("arm", "sim:arm", *QUIET)
    yield b
    b.stop()


@pytest.fixture(scope="module")
def fleet_dir(tmp_path_factory: pytest.TempPathFactory, bridge: BridgeProcess) -> Path:
    """A fleet file that reaches the bridge and declares a brick nobody serves."""
    where = tmp_path_factory.mktemp("errors")
    (where / "fleet.yaml").write_text(
        f"name: lab\nzenoh:\n  listen: [{bridge.endpoint}]\nbricks:\n"
        "  - {name: arm, link: 'sim:arm', motors: {A: shoulder}}\n"
        "  - {name: gone, link: 'sim:gone', motors: {A: shoulder}}\n")
    return where


# --- nothing reachable ----------------------------------------------------------------------


@pytest.mark.parametrize("tool", REACHING)
def test_nothing_reachable_is_said_at_once_naming_the_endpoint(tool: str, tmp_path: Path
                                                                ) -> None:
    """Not after the answer timeout (30 s here), and not as "brick down": within about a
    second of the session opening, with the endpoint it tried."""
    dead = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    done = cli(tmp_path, *args_for(tool, "arm"), "-e", dead, "--timeout", "30")
    assert done.returncode == 1, done
    assert done.stderr == (f"nxtfleet {tool}: nothing reachable at {dead}: no Zenoh router "
                           "or peer answered within 1 s (is the fleet up? `nxtfleet up`)\n")
    assert time.monotonic() - t0 < 25  # the 30 s answer timeout was not waited out


def test_fleet_connect_to_nothing_raises_unreachable(tmp_path: Path) -> None:
    dead = f"tcp/127.0.0.1:{free_port()}"
    path = tmp_path / "fleet.yaml"
    path.write_text(f"name: t\nzenoh: {{listen: [{dead}]}}\nbricks: [{{name: a, link: sim}}]\n")
    with pytest.raises(Unreachable, match=f"nothing reachable at {dead}: no Zenoh router or "
                                          r"peer answered within 0.5 s"):
        Fleet.connect(path, reach=0.5)
    with pytest.raises(Unreachable, match=f"nothing reachable at {dead}"):
        Fleet.connect(None, [dead])


def test_fleet_connect_to_a_bridge_reaches_it_and_wait_alive_says_what_it_waits_for(
        bridge: BridgeProcess, caplog: pytest.LogCaptureFixture) -> None:
    """The check is for nothing at all: one peer (a bridge) is enough. A wait that lasts
    names the tokens it waits for and where; quiet when all are there."""
    with Fleet.connect(None, [bridge.endpoint]) as fleet:
        assert fleet.wait_alive(["arm"], timeout=30) == set()
        assert not caplog.records
        assert fleet.wait_alive(["arm", "nobody"], timeout=3) == {"nobody"}
    said = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert said == [f"waiting up to 3 s for nxt/nobody/@alive/brick at {bridge.endpoint}",
                    "gave up after 3 s: no nxt/nobody/@alive/brick"], said


# --- down, unknown ----------------------------------------------------------------------------


@pytest.mark.parametrize("tool", REACHING)
def test_an_unknown_brick_is_a_usage_error_in_every_tool(tool: str, fleet_dir: Path) -> None:
    done = cli(fleet_dir, *args_for(tool, "armm"))
    assert done.returncode == 2, done
    assert done.stderr.startswith(f"nxtfleet {tool}: ") and \
        "unknown brick 'armm', did you mean 'arm'? (declared: arm, gone)" in done.stderr


@pytest.mark.parametrize("tool", ["status", "send", "move"])
def test_a_down_brick_is_said_alike_in_every_tool(tool: str, fleet_dir: Path,
                                                  bridge: BridgeProcess) -> None:
    done = cli(fleet_dir, *args_for(tool, "gone"), "--timeout", "1")
    assert done.returncode == 1, done
    assert (f"nxtfleet {tool}: brick 'gone' is down: no bridge answered within 1 s at "
            f"{bridge.endpoint} (is nxt/gone/@alive/bridge up?)") in done.stderr


# --- one exit code per mistake, in every tool -------------------------------------------------


def main(*args: str) -> int:
    """``nxtfleet ARGS…`` in this process (the same ``main``), for mistakes caught before
    any tool starts: its exit code."""
    try:
        return cli_main(list(args))
    except SystemExit as e:  # argparse
        return int(e.code or 0)


@pytest.mark.parametrize("tool", [t.name for t in TOOLS])
def test_every_tool_exits_2_for_an_unknown_option(tool: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main(tool, "--no-such-option") == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: nxtfleet") and "error: " in err and "Traceback" not in err


FLEET_FILE_TOOLS = {  # every tool that reads a fleet file, given one that is not there
    "up": ("up", "missing.yaml"),
    "run": ("run", "steps.yaml", "--fleet", "missing.yaml"),
    "lab": ("lab", "init", "missing.yaml"),
    **{t: (*args_for(t, "arm"), "--fleet", "missing.yaml") for t in REACHING},
}


@pytest.mark.parametrize("tool", FLEET_FILE_TOOLS)
def test_every_tool_exits_2_for_a_missing_fleet_file(tool: str, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "steps.yaml").write_text("- wait: 0.1\n")
    assert main(*FLEET_FILE_TOOLS[tool]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"nxtfleet {tool}: missing.yaml") and len(err.splitlines()) == 1, err


# --- link options, checked before anything starts ------------------------------------------


@pytest.mark.parametrize(("link", "message"), [
    ("sim:a?profile=wifi", "unknown profile 'wifi' (expected none, usb, bluetooth)"),
    ("usb:b?timout=2", "unknown option 'timout', did you mean 'timeout'? (a usb: link takes "
                       "timeout, backend)"),
])
def test_link_options_are_checked_with_the_fleet_file(link: str, message: str,
                                                      tmp_path: Path) -> None:
    port = free_port()
    (tmp_path / "fleet.yaml").write_text(
        f"name: t\nzenoh: {{listen: [tcp/127.0.0.1:{port}]}}\nbricks:\n  - name: a\n"
        f"    link: {link}\n")
    done = cli(tmp_path, "up", "--once")
    assert (done.returncode, done.stdout) == (2, "")  # nothing started, nothing said
    assert done.stderr == f"nxtfleet up: fleet.yaml:5: bricks[0].link: {message}\n"
    with socket.socket() as s:  # no router was started on the fleet's endpoint
        s.bind(("127.0.0.1", port))
    bridge = cli(tmp_path, "bridge", "--brick", "a", "--link", link)
    assert bridge.returncode == 2
    assert bridge.stderr == f"nxtfleet bridge: link {link!r}: {message}\n"


# --- the viewer, Bluetooth --------------------------------------------------------------------


def test_view_without_a_display_suggests_the_web_viewer(tmp_path: Path) -> None:
    recording = tmp_path / "r.rrd"
    recording.write_bytes(b"")
    env = {k: v for k, v in child_env().items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    done = subprocess.run(nxtfleet_argv("view", str(recording)), cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 1, done
    assert done.stderr == (f"nxtfleet view: no display (DISPLAY and WAYLAND_DISPLAY are not "
                           f"set): the native viewer cannot open; serve it to a browser "
                           f"instead: nxtfleet view {recording} --web\n")


def test_bluetooth_without_sockets_says_what_is_missing(monkeypatch: pytest.MonkeyPatch,
                                                        tmp_path: Path) -> None:
    had = hasattr(socket, "AF_BLUETOOTH")
    monkeypatch.delattr(socket, "AF_BLUETOOTH", raising=False)
    with pytest.raises(LinkURLError, match=r"no Bluetooth sockets \(socket.AF_BLUETOOTH"):
        check_url("bt:00:16:53:AA:BB:CC")
    if not had:  # this Python lacks them: the bridge says so and exits at once
        done = cli(tmp_path, "bridge", "--brick", "b", "--link", "bt:00:16:53:AA:BB:CC")
        assert done.returncode == 2 and "this Python has no Bluetooth sockets" in done.stderr



@pytest.mark.skipif(hasattr(socket, "AF_BLUETOOTH"), reason="this Python has Bluetooth sockets")
def test_up_stops_waiting_for_a_bridge_that_refused_its_link(tmp_path: Path) -> None:
    """A bridge that exits 2 (here: bt: without Bluetooth sockets) is not restarted, and up
    says which brick and why as soon as only such bricks are missing, not after its wait."""
    (tmp_path / "fleet.yaml").write_text(textwrap.dedent(f"""\
        name: bt
        zenoh: {{listen: [tcp/127.0.0.1:{free_port()}]}}
        bricks:
          - {{name: a, link: "sim:a"}}
          - {{name: b, link: "bt:00:16:53:AA:BB:CC"}}
        telemetry: {{record: null}}
        """))
    done = cli(tmp_path, "up", "--once", "--timeout", "50")
    assert done.returncode == 1, done
    assert "this Python has no Bluetooth sockets" in done.stderr
    assert "bridge b refused its link or arguments (exit 2" in done.stderr
    assert done.stderr.rstrip().endswith(
        "nxtfleet up: b: the bridge refused to start (its message above); not restarted")
    assert "restarts: none" in done.stdout and "restarting" not in done.stderr


# --- dead-man events only for what was stopped ------------------------------------------------

RUNNER = textwrap.dedent("""
    import sys, time
    from nxtfleet.orchestrator.fleet import Fleet
    with Fleet.connect(None, [sys.argv[1]], name="runner") as fleet:
        fleet["arm"].motor("B").run(30)  # no limit: under this commander until it goes
        print("ok", flush=True)
        time.sleep(60)
""")


def test_no_dead_man_event_for_clients_that_leave_nothing_running(
        bridge: BridgeProcess, fleet_dir: Path) -> None:
    """A move (motors braked at its end) and a send, each from a CLI process that then
    exits: no event. Then a client killed with a motor running: its event is the first."""
    with zenoh.open(client_config(bridge.endpoint)) as s:
        events = s.declare_subscriber("nxt/arm/event/dead_man", zenoh.handlers.FifoChannel(16))
        for args in (("move", "arm.shoulder=90@60"), ("send", "arm", "0", "hi")):
            done = cli(fleet_dir, *args)
            assert done.returncode in (0, 1), done  # send: no program runs (exit 1)
        time.sleep(1.0)  # a CLI's token is gone with its transport: handled by now
        runner = subprocess.Popen([sys.executable, "-c", RUNNER, bridge.endpoint],
                                  stdout=subprocess.PIPE, text=True, cwd=ROOT, env=child_env())
        try:
            assert runner.stdout is not None and runner.stdout.readline().strip() == "ok"
        finally:
            runner.kill()
            runner.wait()
        event = json.loads(wait_for(lambda: events.try_recv(), timeout=30).payload.to_bytes())
        assert event["commander"].startswith("nxtfleet/commander/") and "runner" in \
            event["commander"] and event["ports"] == ["B"], event


def test_a_queryable_that_never_answers_is_no_reply_not_a_remote_error() -> None:
    """Zenoh itself answers a query whose queryable stays silent past the timeout, with an
    error reply reading "Timeout" (the oracle: a real session and queryable); the API
    takes it for what it is, no bridge answering, as it does for no queryable at all."""
    from nxtfleet.orchestrator.remote import NoReply, query

    config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(config) as session:
        held: list[zenoh.Query] = []  # never answered
        session.declare_queryable("nxt/slow/@cmd/stop", held.append)
        with pytest.raises(NoReply, match="no bridge answered in time"):
            query(session, "slow", "stop", {}, timeout=0.5)
        assert held  # the query did reach the silent queryable
