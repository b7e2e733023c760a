"""nxt-python, an independent client nobody here wrote, drives `nxtfleet sim`.

nxt-python (GPL-3.0) is only installed by the test extra and runs as a client
of a separate simulator process, over the pty (its devfile backend, real
Bluetooth framing) and over TCP (its socket backend, the nxt-server protocol).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest

nxt_locator = pytest.importorskip("nxt.locator")
import nxt.error  # noqa: E402
import nxt.motor  # noqa: E402
import nxt.sensor  # noqa: E402
import nxt.sensor.generic  # noqa: E402
import nxt.telegram  # noqa: E402
from helpers import start_sim  # noqa: E402


@pytest.fixture(params=["devfile", "socket"])
def nxt_brick(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[object]:
    # The usb latency profile: with none, loopback answers faster than any real link and
    # nxt-python's 30 back-to-back LSGETSTATUS polls end before the I2C bytes are clocked in.
    sim = start_sim("PYNXT", "--pty", str(tmp_path / "rfcomm"), "--tcp", "127.0.0.1:0",
                    "--distance", "42", "--profile", "usb")
    if request.param == "devfile":
        brick = nxt_locator.find(backends=["devfile"], filename=str(tmp_path / "rfcomm"),
                                 config=None, name="PYNXT")
    else:
        host, port = sim.tcp.rsplit(":", 1)
        brick = nxt_locator.find(backends=["socket"], server_host=host,
                                 server_port=int(port), config=None, name="PYNXT")
    yield brick
    brick.close()
    assert sim.stop() == 0


def test_battery_and_firmware(nxt_brick) -> None:
    assert nxt_brick.get_battery_level() == 9000
    protocol, firmware = nxt_brick.get_firmware_version()
    assert protocol == (1, 124) and firmware == (1, 29)
    name, host, _, _ = nxt_brick.get_device_info()
    assert name == "PYNXT" and host.startswith("00:16:53:")
    assert nxt_brick.keep_alive() == 600_000


def test_motor_to_tacho_limit(nxt_brick) -> None:
    """nxt-python's emulated turn polls every 0.1 s, so it lands within a poll's travel."""
    motor = nxt_brick.get_motor(nxt.motor.Port.A)
    before = motor.get_tacho().rotation_count
    motor.turn(30, 360, brake=True)
    state = nxt_brick.get_output_state(nxt.motor.Port.A)
    assert state[1] == 0 and state[5] == nxt.motor.RunState.RUNNING  # braked: holding
    time.sleep(0.05)  # the brake stops the motor within ~10 ms (bridge/sim/outputs.py _move)
    turned = motor.get_tacho().rotation_count - before
    assert 360 - 70 <= turned <= 360 + 100, turned
    time.sleep(0.2)
    assert motor.get_tacho().rotation_count - before == turned  # and it stays put


def test_ultrasonic(nxt_brick) -> None:
    sonar = nxt_brick.get_sensor(nxt.sensor.Port.S4, nxt.sensor.generic.Ultrasonic)
    assert sonar.get_distance() == 42


def test_mailbox_round_trip_through_echo(nxt_brick) -> None:
    with pytest.raises(nxt.error.NoActiveProgramError):
        nxt_brick.message_write(1, b"too early")
    nxt_brick.start_program("echo.rxe")
    deadline = time.monotonic() + 5
    while True:
        try:
            assert nxt_brick.get_current_program_name() == "echo.rxe"
            break
        except nxt.error.NoActiveProgramError:
            assert time.monotonic() < deadline
            time.sleep(0.01)
    nxt_brick.message_write(3, b"hello brick")
    local, message = echoed(nxt_brick, 13, 3, remove=True)
    assert (local, message) == (3, b"hello brick\0")  # nxt-python keeps the NUL
    with pytest.raises(nxt.error.EmptyMailboxError):
        nxt_brick.message_read(13, 3, True)
    nxt_brick.stop_program()


def echoed(brick, box: int, local: int, remove: bool, timeout: float = 5.0) -> tuple:
    """MESSAGEREAD of response box ``box`` once echo.rxe (on the VM, looking at its inboxes
    every 20 ms) has put something there."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return brick.message_read(box, local, remove)
        except nxt.error.EmptyMailboxError:
            assert time.monotonic() < deadline
            time.sleep(0.005)


# -- firmware semantics nxt-python sees (issue 11; docs/fidelity.md) -------------------

def program_name(brick, timeout: float = 5.0) -> str | None:
    """The running program's name, waiting up to ``timeout`` for one; None if none runs."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return brick.get_current_program_name()
        except nxt.error.NoActiveProgramError:
            if time.monotonic() > deadline:
                return None
            time.sleep(0.01)


def test_start_while_running_keeps_the_running_program(nxt_brick) -> None:
    nxt_brick.start_program("idle.rxe")
    assert program_name(nxt_brick) == "idle.rxe"
    nxt_brick.start_program("echo.rxe")  # the brick says 0x00: no exception
    time.sleep(0.5)
    assert nxt_brick.get_current_program_name() == "idle.rxe"
    nxt_brick.stop_program()


def test_stop_then_immediate_start_is_lost(nxt_brick) -> None:
    nxt_brick.start_program("idle.rxe")
    assert program_name(nxt_brick) == "idle.rxe"
    nxt_brick.stop_program()
    nxt_brick.start_program("echo.rxe")  # during the end-of-program display: lost
    assert program_name(nxt_brick, timeout=1.5) is None
    nxt_brick.start_program("echo.rxe")  # the display is over now
    assert program_name(nxt_brick) == "echo.rxe"
    nxt_brick.stop_program()


def test_no_reply_message_read_consumes_nothing(nxt_brick) -> None:
    nxt_brick.start_program("echo.rxe")
    assert program_name(nxt_brick) == "echo.rxe"
    nxt_brick.message_write(2, b"keep me")
    assert echoed(nxt_brick, 12, 2, remove=False) == (2, b"keep me\0")  # a peek
    # nxt-python's own telegram, sent without a reply request (its private send-only path)
    tgram = nxt.telegram.Telegram(nxt.telegram.Opcode.DIRECT_MESSAGE_READ, reply_req=False)
    for value in (12, 2):
        tgram.add_u8(value)
    tgram.add_bool(True)
    nxt_brick._cmd_noreply(tgram)
    assert nxt_brick.message_read(12, 2, True) == (2, b"keep me\0")
    nxt_brick.stop_program()


def test_running_without_motoron_reads_back_idle(nxt_brick) -> None:
    nxt_brick.set_output_state(nxt.motor.Port.B, 60, nxt.motor.Mode.BRAKE,
                               nxt.motor.RegulationMode.IDLE, 0, nxt.motor.RunState.RUNNING, 0)
    state = nxt_brick.get_output_state(nxt.motor.Port.B)
    assert (state[1], state[2], state[5]) == (60, nxt.motor.Mode.BRAKE, nxt.motor.RunState.IDLE)


def test_rampup_with_limit_0_ends(nxt_brick) -> None:
    nxt_brick.set_output_state(nxt.motor.Port.A, 50, nxt.motor.Mode.ON,
                               nxt.motor.RegulationMode.IDLE, 0, nxt.motor.RunState.RAMP_UP, 0)
    time.sleep(0.05)
    assert nxt_brick.get_output_state(nxt.motor.Port.A)[5] == nxt.motor.RunState.IDLE
