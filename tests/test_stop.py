"""`nxtfleet stop` and Fleet.stop(): the stop button, against `nxtfleet up` as a user runs it.

The oracle is the simulated brick's own output state (GETOUTPUTSTATE, c_output.c's
fields as the simulator keeps them): after a stop every motor is braked (mode BRAKE,
power 0) and its tacho count no longer moves; a sync armed before the stop never fires.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from helpers import ROOT, free_port, nxtfleet, run, wait_for

from nxtfleet.bridge.contract import payloads
from nxtfleet.bridge.protocol import Mode, NoActiveProgramError
from nxtfleet.orchestrator.fleet import Fleet
from nxtfleet.orchestrator.remote import NoReply, query

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)

BRICKS = ("arm", "base", "scout")  # usb and bluetooth profiles among them


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Fleet]]:
    """The repository's default fleet (programs running) brought up once for the module."""
    tmp = tmp_path_factory.mktemp("stop")
    data = yaml.safe_load((ROOT / "fleet.yaml").read_text())
    data.update(zenoh={"listen": [f"tcp/127.0.0.1:{free_port()}"]}, choreography=[],
                relays=[], telemetry={})
    (tmp / "fleet.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    proc = nxtfleet("up", "--no-record", str(tmp / "fleet.yaml"))
    try:
        with Fleet.connect(tmp / "fleet.yaml", name="test", timeout=20, reach=30) as fleet:
            assert fleet.wait_alive(timeout=60) == set()
            wait_for(lambda: any(r.ok is not None for r in fleet.session.liveliness().get(
                "nxtfleet/fleet/demo", timeout=1.0)), timeout=60)  # prepared
            yield tmp, fleet
    finally:
        proc.terminate()
        proc.communicate(timeout=30)


def spin(fleet: Fleet) -> dict[str, str]:
    """Port A or B of every brick turning without limit; {brick: port}."""
    ports = {"arm": "A", "base": "B", "scout": "A"}
    for brick, port in ports.items():
        fleet[brick].motor(port).run(60)
    for brick, port in ports.items():  # turning, as the brick reports it
        wait_for(lambda b=brick, p=port: abs(fleet[b].motor(p).state()["tacho_count"]) > 20)
    return ports


def assert_braked(fleet: Fleet, brick: str) -> None:
    for port in "ABC":
        state = fleet[brick].motor(port).state()
        assert state["power"] == 0 and state["mode"] & Mode.BRAKE, (brick, port, state)
    before = [fleet[brick].motor(p).state()["tacho_count"] for p in "ABC"]
    time.sleep(0.3)
    assert [fleet[brick].motor(p).state()["tacho_count"] for p in "ABC"] == before


def test_stop_brakes_every_motor_of_the_fleet(lab: tuple[Path, Fleet]) -> None:
    cwd, fleet = lab
    spin(fleet)
    out = run(cwd, "stop", "--timeout", "20")
    assert out.returncode == 0, out.stdout + out.stderr
    for brick in BRICKS:
        assert brick in out.stdout
        assert_braked(fleet, brick)
    assert "Traceback" not in out.stderr


def test_stop_named_bricks_leaves_the_others_running(lab: tuple[Path, Fleet]) -> None:
    cwd, fleet = lab
    spin(fleet)
    out = run(cwd, "stop", "arm", "scout", "--timeout", "20")
    assert out.returncode == 0, out.stdout + out.stderr
    assert_braked(fleet, "arm")
    assert_braked(fleet, "scout")
    t0 = fleet["base"].motor("B").state()["tacho_count"]
    wait_for(lambda: abs(fleet["base"].motor("B").state()["tacho_count"] - t0) > 20)
    assert fleet.stop(["base"]).ok
    assert_braked(fleet, "base")


def test_stop_cancels_an_armed_sync(lab: tuple[Path, Fleet]) -> None:
    cwd, fleet = lab
    fleet.stop()
    start = time.time_ns() + 8_000_000_000  # far enough for a CLI to start on a busy host
    body = payloads.sync_request(start, "armed-then-stopped", fleet.commander, {
        "base": [{"command": "set_output_state", "port": "C", "power": 70,
                  "mode": ["MOTORON", "REGULATED"], "regulation_mode": "MOTOR_SPEED",
                  "run_state": "RUNNING", "tacho_limit": 0}]})
    ack = json.loads(query(fleet.session, "base", "sync", body))
    assert ack["armed"] == 1
    tacho = fleet["base"].motor("C").state()["tacho_count"]
    out = run(cwd, "stop", "base", "--timeout", "20")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "armed-then-stopped" in out.stdout
    time.sleep(max(0.0, (start - time.time_ns()) / 1e9) + 0.5)  # past its deadline
    assert fleet["base"].motor("C").state()["tacho_count"] == tacho  # it never fired


def test_stop_programs_stops_them_and_the_api_says_what_it_did(lab: tuple[Path, Fleet]
                                                               ) -> None:
    _, fleet = lab
    assert fleet["arm"].get_current_program_name()["file_name"] == "echo.rxe"
    result = fleet.stop(["arm"], programs=True)
    assert result.ok and result.stopped["arm"]["program_stopped"]
    assert result.stopped["arm"]["braked"] == ["A", "B", "C"]
    with pytest.raises(NoActiveProgramError):
        fleet["arm"].get_current_program_name()
    assert fleet["base"].get_current_program_name()["file_name"] == "echo.rxe"  # untouched


def test_stop_of_a_brick_with_no_bridge_fails_naming_it(lab: tuple[Path, Fleet],
                                                       tmp_path: Path) -> None:
    cwd, fleet = lab
    result = fleet.stop(["arm", "ghost"], timeout=3.0)
    assert "arm" in result.stopped and isinstance(result.failed["ghost"], NoReply)
    out = run(cwd, "stop", "ghost")  # not a brick of ./fleet.yaml: the command line's fault
    assert out.returncode == 2 and "unknown brick 'ghost'" in out.stderr, out.stderr
    out = run(tmp_path, "stop", "-e", fleet.config.zenoh.listen[0], "arm", "ghost",
              "--timeout", "3")  # no fleet file: whatever answers there
    assert out.returncode == 1, out.stdout + out.stderr
    assert "not stopped: ghost" in out.stderr and "down" in out.stdout


def test_stop_refuses_a_bad_request(lab: tuple[Path, Fleet]) -> None:
    _, fleet = lab
    for bad in (b"[1]", b'{"programs": "yes"}', b'{"motors": 1}', b"\xff"):
        replies = list(fleet.session.get("nxt/arm/@cmd/stop", payload=bad, timeout=5))
        assert len(replies) == 1 and replies[0].err is not None, bad
        assert json.loads(replies[0].err.payload.to_bytes())["error"] == "invalid_request"
