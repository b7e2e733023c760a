"""`nxtfleet status|move|send|listen|scan|router` as child processes against real bridges."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from helpers import (
    BridgeProcess,
    client_config,
    free_port,
    nxtfleet,
    run,
    start_bridge,
    wait_for,
)

import nxtfleet as nxtfleet_package
from nxtfleet.cli import build_parser
from nxtfleet.orchestrator.cli.status import shortfall_cause

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)

QUIET = ("--sensor-rate", "0", "--battery-rate", "0")
COMMANDS = ("status", "move", "send", "listen", "scan", "router")


def cli(cwd: Path, *args: str, timeout: float = 60, **extra: str
        ) -> subprocess.CompletedProcess[str]:
    """`nxtfleet ARGS…` run in ``cwd`` (not the repository: its fleet.yaml would be used)."""
    done = run(cwd, *args, timeout=timeout, **extra)
    assert "Traceback" not in done.stderr, done.stderr
    return done


def spawn(cwd: Path, *args: str) -> subprocess.Popen[str]:
    return nxtfleet(*args, cwd=cwd)


def row(output: str, brick: str) -> list[str]:
    """The cells of a brick's row in a plain (piped) table: columns are 2+ spaces apart."""
    for line in output.splitlines():
        cells = re.split(r"\s{2,}", line.strip())
        if cells[0] == brick:
            return cells
    raise AssertionError(f"no row for {brick!r} in:\n{output}")


@pytest.fixture(scope="module")
def bridges() -> Iterator[dict[str, BridgeProcess]]:
    started = {name: start_bridge(name, f"sim:{name}", *QUIET) for name in ("arm", "base")}
    yield started
    for b in started.values():
        b.stop()


@pytest.fixture
def e(bridges: dict[str, BridgeProcess]) -> list[str]:
    """-e options reaching both bridges."""
    return [opt for b in bridges.values() for opt in ("-e", b.endpoint)]


def write_fleet(tmp_path: Path, bridges: dict[str, BridgeProcess], extra: str = "") -> Path:
    path = tmp_path / "fleet.yaml"
    listen = ", ".join(b.endpoint for b in bridges.values())
    path.write_text(f"name: lab\nzenoh:\n  listen: [{listen}]\nbricks:\n"
                    "  - {name: arm, link: 'sim:arm', motors: {A: shoulder}}\n"
                    "  - {name: base, link: 'sim:base', motors: {B: left, C: right}}\n"
                    f"{extra}")
    return path


# --- help and usage -----------------------------------------------------------------------


@pytest.mark.parametrize("command", COMMANDS)
def test_help_of_every_command(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        build_parser().parse_args([command, "--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert f"usage: nxtfleet {command}" in out and "examples:" in out
    assert f"nxtfleet {command}" in out.split("examples:")[1]
    assert ("--usb-backend NAME" in out) == (command == "scan")  # scan's, documented


def test_version(tmp_path: Path) -> None:
    done = cli(tmp_path, "--version")
    assert (done.returncode, done.stdout) == (0, f"nxtfleet {nxtfleet_package.__version__}\n")


HEAVY = ("zenoh", "rich", "pydantic", "yaml", "rerun", "numpy", "pyarrow", "cryptography")


def imported(importtime: str) -> set[str]:
    """The modules a ``-X importtime`` report (stderr) lists."""
    return {line.rsplit("|", 1)[1].strip() for line in importtime.splitlines()
            if line.startswith("import time:") and "|" in line} - {"package"}


def test_help_imports_no_tool(tmp_path: Path) -> None:
    """`nxtfleet --help` reads the table of tools, no tool's module."""
    done = cli(tmp_path, "--help", PYTHONPROFILEIMPORTTIME="1")
    assert done.returncode == 0 and all(f"    {t}  " in done.stdout for t in COMMANDS)
    ours = {m for m in imported(done.stderr) if m.startswith("nxtfleet")}
    assert ours == {"nxtfleet", "nxtfleet._version", "nxtfleet.cli", "nxtfleet.tool"}, ours
    assert not {m.split(".")[0] for m in imported(done.stderr)} & set(HEAVY)


def test_a_bridge_process_imports_the_bridge_alone() -> None:
    """A running bridge (link open, telemetry polled, a command served) loads nothing of the
    orchestrator and none of its heavy dependencies: only zenoh."""
    bridge = start_bridge("lean", "sim:lean", env={"PYTHONPROFILEIMPORTTIME": "1"})
    try:
        with zenoh.open(client_config(bridge.endpoint)) as session:
            wait_for(lambda: list(session.get("nxt/lean/@cmd/get_battery_level",
                                               payload="{}", timeout=5)), timeout=20)
    finally:
        assert bridge.stop() == 0
    assert bridge.proc.stderr is not None
    modules = imported(bridge.proc.stderr.read())
    assert "nxtfleet.bridge.service" in modules and "nxtfleet.bridge.sim.brick" in modules
    assert not {m for m in modules if m.startswith("nxtfleet.orchestrator")}
    assert {m.split(".")[0] for m in modules} & set(HEAVY) == {"zenoh"}


def test_verbose_before_or_after_the_tool(tmp_path: Path) -> None:
    def bridge(brick: str, *verbose: str, after: bool = False) -> str:
        args = ["bridge", "--brick", brick, "--link", f"sim:{brick}",
                "-l", f"tcp/127.0.0.1:{free_port()}", *QUIET]
        proc = nxtfleet(*([*args, *verbose] if after else [*verbose, *args]), cwd=tmp_path)
        assert proc.stdout is not None and proc.stdout.readline().startswith("bridge ")
        time.sleep(0.5)  # the link comes up right after the first line
        proc.terminate()
        return proc.communicate(timeout=30)[1]

    link_up = r" INFO nxtfleet\.bridge\.[\w.]+: sim:{}: link up"
    assert re.search(link_up.format("v1"), bridge("v1", "-v"))
    assert re.search(link_up.format("v2"), bridge("v2", "-v", after=True))
    assert " INFO " not in bridge("v3")


def test_one_exit_code_rule(tmp_path: Path) -> None:
    """2 for the command line and the files it names, 1 for what fails at run time; one
    line on stderr, prefixed by the tool."""
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(f"name: lab\nzenoh: {{listen: [tcp/127.0.0.1:{free_port()}]}}\n"
                     "bricks: [{name: arm, link: 'sim:arm', host: lab1}]\n")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cases = [
            (2, "up", ["up", str(fleet), "--host", "nowhere"], "no brick of"),
            (2, "bridge", ["bridge", "--brick", "a b", "--link", "sim:x"], "brick name"),
            (2, "view", ["view", str(tmp_path / "none.rrd")], "no such recording"),
            (1, "sim", ["sim", "--tcp", f"127.0.0.1:{port}"], "cannot listen on"),
            (1, "router", ["router", "-l", f"tcp/127.0.0.1:{port}"], "cannot start a router"),
        ]
        for code, tool, args, text in cases:
            done = cli(tmp_path, *args, timeout=30)
            assert done.returncode == code, (args, done.stderr)
            assert done.stderr.startswith(f"nxtfleet {tool}: ") and text in done.stderr, \
                (args, done.stderr)
            assert len(done.stderr.strip().splitlines()) == 1, done.stderr


def test_no_fleet_file_and_no_endpoint_is_a_usage_error(tmp_path: Path) -> None:
    done = cli(tmp_path, "status")
    assert done.returncode == 2
    assert "--fleet FILE" in done.stderr and "-e ENDPOINT" in done.stderr


def test_a_bad_fleet_file_names_file_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: lab\nbricks:\n  - {name: arm, link: 'foo:arm'}\n")
    for command in (["status"], ["move", "arm.A=90@50"], ["send", "arm", "0", "x"],
                    ["listen"]):
        done = cli(tmp_path, *command, "--fleet", str(bad))
        assert done.returncode == 2, (command, done.stderr)
        assert f"{bad}:3: bricks[0].link: unknown link scheme 'foo'" in done.stderr
        assert len(done.stderr.strip().splitlines()) == 1


def test_nothing_answering_fails_cleanly(tmp_path: Path) -> None:
    nobody = f"tcp/127.0.0.1:{free_port()}"
    for args in (("status",), ("send", "arm", "0", "x")):  # nothing there: not "down"
        done = cli(tmp_path, *args, "-e", nobody, "--timeout", "1")
        assert done.returncode == 1 and f"nothing reachable at {nobody}" in done.stderr


# --- status -------------------------------------------------------------------------------


def test_status_with_endpoints(tmp_path: Path, e: list[str]) -> None:
    done = cli(tmp_path, "status", *e)
    assert done.returncode == 0, done.stderr
    for brick in ("arm", "base"):
        cells = row(done.stdout, brick)
        assert cells[1] == "yes" and cells[2] == f"sim:{brick} (usb)"
        assert re.fullmatch(r"\d+ mV", cells[3]) and 8900 <= int(cells[3].split()[0]) <= 9000
        assert cells[4] == "1.29" and cells[5].endswith(" ms")
        assert cells[7] == "ok"  # motors at 10 Hz on a fast link: as configured
    as_json = cli(tmp_path, "status", "--json", *e)
    assert as_json.returncode == 0, as_json.stderr
    report = json.loads(as_json.stdout)
    assert report["fleet"] is None and report["endpoints"] == ", ".join(e[1::2])
    bricks = {b["brick"]: b for b in report["bricks"]}
    for brick in ("arm", "base"):
        b = bricks[brick]
        assert b["alive"] == "yes" and b["link"] == f"sim:{brick}" and b["link_type"] == "usb"
        assert isinstance(b["battery_mv"], int) and 8900 <= b["battery_mv"] <= 9000
        assert b["firmware"] == "1.29" and isinstance(b["rtt_ms"], float)
        assert b["tokens"] == ["brick", "bridge"] and b["errors"] == {}
        assert b["telemetry"]["motor"]["configured"] == 10  # numbers, not text


def test_status_says_when_telemetry_falls_short(tmp_path: Path) -> None:
    """A Bluetooth brick at every port's default rates: status shows the achieved rates
    against the configured ones, once, and says so under the table."""
    bt = start_bridge("slow", "sim:slow?profile=bluetooth")
    try:
        def short() -> subprocess.CompletedProcess[str] | None:
            done = cli(tmp_path, "status", "-e", bt.endpoint)
            return done if "motor " in row(done.stdout, "slow")[7] else None
        done = wait_for(short, timeout=20, step=0.5)
    finally:
        bt.stop()
    cell = row(done.stdout, "slow")[7]
    motor = re.search(r"motor (\S+)/10 Hz", cell)
    assert motor and 0 < float(motor.group(1)) < 9, cell
    assert done.stdout.count("slow: telemetry below its configured rates") == 1, done.stdout


def test_a_shortfall_says_whether_the_link_or_the_host_is_short() -> None:
    """A target the link's budget cut, or targets the link allows that the bridge does not
    keep (CI saw 6.8 of 10 Hz on USB with the machine loaded: not the link's doing)."""
    cut = {"motor": {"configured": 10, "target": 4.4, "achieved": 4.3}}
    behind = {"motor": {"configured": 10, "target": 10, "achieved": 6.8}}
    assert "its link carries no more beside commands" in shortfall_cause(cut)
    assert "the bridge samples slower: is its host short of CPU?" in shortfall_cause(behind)


def test_status_with_a_fleet_file_shows_a_missing_brick_as_down(
        tmp_path: Path, bridges: dict[str, BridgeProcess]) -> None:
    write_fleet(tmp_path, bridges, "  - {name: ghost, link: 'sim:ghost'}\n")
    done = cli(tmp_path, "status")  # ./fleet.yaml
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("fleet lab")
    assert row(done.stdout, "arm")[3].endswith(" mV") and row(done.stdout, "base")[4] == "1.29"
    assert row(done.stdout, "ghost") == ["ghost", *["down"] * 7]
    only = cli(tmp_path, "status", "base")
    assert only.returncode == 0 and "arm" not in only.stdout and row(only.stdout, "base")
    unknown = cli(tmp_path, "status", "nope")
    assert unknown.returncode == 2 and "unknown brick 'nope'" in unknown.stderr


# --- move ---------------------------------------------------------------------------------


def test_move_by_ports(tmp_path: Path, e: list[str]) -> None:
    done = cli(tmp_path, "move", "arm.A=180@75", "base.B=-90@50", *e)
    assert done.returncode == 0, done.stderr
    arm, base = row(done.stdout, "arm"), row(done.stdout, "base")  # one row per brick
    assert re.fullmatch(r"A \+\d+°", arm[1]) and re.fullmatch(r"B -\d+°", base[1]), done.stdout
    assert arm[2].endswith(" ms") and arm[3] == base[3] == "ok"
    latest = re.search(r"^start skew \d+\.\d{3} ms, \d+\.\d\d s, latest (\w+) \+\S+ ms: ok$",
                       done.stdout, re.M)  # the brick that started latest, and by how much
    assert latest and latest.group(1) in ("arm", "base"), done.stdout
    as_json = cli(tmp_path, "move", "arm.A=-180@75", "base.B=90@50", "--json", *e)
    assert as_json.returncode == 0, as_json.stderr
    result = json.loads(as_json.stdout)
    assert result["ok"] and result["error"] is None and result["skew_ms"] >= 0
    assert set(result["bricks"]) == {"arm", "base"} and result["latest"] in ("arm", "base")
    assert result["bricks"]["arm"]["turned"]["A"] <= -180  # a number, signed as asked
    assert result["bricks"]["base"]["turned"]["B"] >= 90
    assert result["bricks"]["arm"]["sync"] == "sent"


def test_listen_json_gives_state_as_values(tmp_path: Path, e: list[str]) -> None:
    done = cli(tmp_path, "listen", "nxt/arm/state/motor/A", "--count", "1", "--json", *e)
    assert done.returncode == 0, done.stderr
    line = json.loads(done.stdout)
    assert line["key"] == "nxt/arm/state/motor/A" and line["text"] is None is line["hex"]
    assert isinstance(line["value"]["tacho_count"], int) and line["value"]["t_ns"] > 0


def test_move_by_roles_with_a_fleet_file(tmp_path: Path,
                                         bridges: dict[str, BridgeProcess]) -> None:
    fleet = write_fleet(tmp_path, bridges)
    done = cli(tmp_path, "move", "arm.shoulder=90@50", "base.left=90@50", "base.right=90@50",
               "--finish", "coast", "--fleet", str(fleet))
    assert done.returncode == 0, done.stderr
    assert row(done.stdout, "arm")[3] == row(done.stdout, "base")[3] == "ok", done.stdout


def test_move_errors(tmp_path: Path, e: list[str], bridges: dict[str, BridgeProcess]) -> None:
    role = cli(tmp_path, "move", "arm.shoulder=90@50", *e)  # a role needs the fleet file
    assert role.returncode == 2 and "arm.shoulder" in role.stderr
    bad = cli(tmp_path, "move", "arm.A=90", *e)
    assert bad.returncode == 2 and "DEGREES@POWER" in bad.stderr
    gone = cli(tmp_path, "move", "ghost.A=90@50", *e, "--timeout", "1")
    assert gone.returncode == 1 and "ghost" in gone.stderr and "nothing moved" in gone.stderr
    write_fleet(tmp_path, bridges)
    unknown = cli(tmp_path, "move", "nope.A=90@50")
    assert unknown.returncode == 2 and "unknown brick 'nope'" in unknown.stderr
    late = cli(tmp_path, "move", "arm.A=90@50", "--max-late", "2000")
    assert late.returncode == 2 and "max_late_ms: must be between 0 and 1000 ms" in late.stderr
    lead = cli(tmp_path, "move", "arm.A=90@50", "--lead", "soon")
    assert lead.returncode == 2 and "'soon' is not a number of milliseconds" in lead.stderr


# --- send and listen ------------------------------------------------------------------------


def start_echo(endpoint: str, brick: str) -> None:
    with zenoh.open(client_config(endpoint)) as session:
        def started() -> bool:  # retried: a new session's routes take a moment
            replies = list(session.get(f"nxt/{brick}/@cmd/start_program",
                                       payload=json.dumps({"file_name": "echo.rxe"}),
                                       timeout=5))
            return bool(replies) and replies[0].ok is not None
        wait_for(started, timeout=20, step=0.1)


def ready(proc: subprocess.Popen[str]) -> None:
    assert proc.stderr is not None
    line = proc.stderr.readline()
    assert line.startswith("listening on "), line + proc.stderr.read()


def test_send_and_listen(tmp_path: Path, e: list[str],
                         bridges: dict[str, BridgeProcess]) -> None:
    start_echo(bridges["arm"].endpoint, "arm")
    text = spawn(tmp_path, "listen", "--count", "1", "arm/10", *e)
    as_json = spawn(tmp_path, "listen", "--count", "2", "--json", "nxt/arm/mailbox/*", *e)
    try:
        ready(text)
        ready(as_json)
        time.sleep(0.5)  # the subscriptions reach the bridges
        sent = cli(tmp_path, "send", "arm", "0", "hi", *e)
        assert sent.returncode == 0 and sent.stdout.strip() == "sent", sent.stderr
        sent = cli(tmp_path, "send", "arm", "1", "00 ff 41", "--hex", *e)
        assert sent.returncode == 0, sent.stderr
        out, err = text.communicate(timeout=30)
        assert text.returncode == 0, err
        assert re.fullmatch(r"\d\d:\d\d:\d\d\.\d{3}  nxt/arm/mailbox/10  hi\n", out), out
        out, err = as_json.communicate(timeout=30)
        assert as_json.returncode == 0, err
        lines = [json.loads(line) for line in out.splitlines()]
        assert [(d["key"], d["text"], d["hex"]) for d in lines] == [
            ("nxt/arm/mailbox/10", "hi", None), ("nxt/arm/mailbox/11", None, "00ff41")]
    finally:
        for proc in (text, as_json):
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


def test_listen_duration_and_bad_patterns(tmp_path: Path, e: list[str]) -> None:
    done = cli(tmp_path, "listen", "base/19", "--duration", "0.5", *e)
    assert done.returncode == 0 and done.stdout == "", done.stderr
    short = cli(tmp_path, "listen", "base/19", "--count", "1", "--duration", "0.5", *e)
    assert short.returncode == 1 and "0 of 1" in short.stderr
    for pattern in ("arm/3", "a b"):
        bad = cli(tmp_path, "listen", pattern, *e)
        assert bad.returncode == 2 and repr(pattern) in bad.stderr


def test_send_errors(tmp_path: Path, e: list[str], bridges: dict[str, BridgeProcess]) -> None:
    assert cli(tmp_path, "send", "arm", "12", "x", *e).returncode == 2  # not an inbox
    hexed = cli(tmp_path, "send", "arm", "0", "zz", "--hex", *e)
    assert hexed.returncode == 2 and "not hex" in hexed.stderr
    long = cli(tmp_path, "send", "arm", "0", "x" * 59, *e)
    assert long.returncode == 2 and "at most 58" in long.stderr
    no_program = cli(tmp_path, "send", "base", "0", "x", *e)  # base runs no program
    assert no_program.returncode == 1 and "no_active_program" in no_program.stderr
    write_fleet(tmp_path, bridges)
    unknown = cli(tmp_path, "send", "nope", "0", "x")
    assert unknown.returncode == 2 and "unknown brick 'nope'" in unknown.stderr


# --- scan and router --------------------------------------------------------------------------


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="bluetoothctl is Linux's")
def test_scan_with_the_simulated_usb_bus(tmp_path: Path) -> None:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    done = cli(tmp_path, "scan", "--usb-backend", "sim", PATH=str(bin_dir))
    assert done.returncode == 0, done.stderr
    for name in ("arm", "base"):
        cells = row(done.stdout, name)
        assert cells[1].startswith("00:16:53:") and cells[2].startswith("bus 1 address ")
        assert cells[3] == f"usb:{name}"
    assert "Bluetooth: bluetoothctl not found" in done.stdout
    fake = bin_dir / "bluetoothctl"  # stands in for BlueZ's tool
    fake.write_text("#!/bin/sh\n[ \"$1\" = devices ] && [ \"$2\" = Paired ] || exit 1\n"
                    "echo 'Device 00:16:53:0A:75:7B NXT'\necho 'Device AA:BB:CC:DD:EE:FF Phone'\n")
    fake.chmod(0o755)
    done = cli(tmp_path, "scan", "--usb-backend", "sim", PATH=f"{bin_dir}:/usr/bin:/bin")
    assert done.returncode == 0, done.stderr
    assert row(done.stdout, "NXT") == ["NXT", "00:16:53:0A:75:7B", "bt:00:16:53:0A:75:7B"]
    assert "AA:BB:CC" not in done.stdout


def test_router_serves_clients_and_stops_on_sigterm(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = spawn(tmp_path, "router", "-l", endpoint)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == f"router listening on {endpoint}"
        config = client_config(endpoint)
        config.insert_json5("mode", '"client"')  # a client's open fails without a router
        with zenoh.open(config) as a, zenoh.open(config) as b:
            sub = a.declare_subscriber("test/commands", zenoh.handlers.FifoChannel(8))
            wait_for(lambda: b.put("test/commands", "hello") or sub.try_recv(), timeout=10,
                     step=0.1)
        busy = cli(tmp_path, "router", "-l", endpoint)  # the port is taken
        assert busy.returncode == 1 and "cannot start a router" in busy.stderr
        proc.terminate()
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
