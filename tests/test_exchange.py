"""Step-wise exchanges (protocol/exchange.py): one generator per multi-telegram exchange,
run straight through by a link (the Brick client) and one telegram per turn by the
bridge's link thread, so that more urgent jobs go between its steps."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

from nxtfleet.bridge.client import Brick
from nxtfleet.bridge.link import LinkTimeout, open_link
from nxtfleet.bridge.protocol import (
    NoActiveProgramError,
    StatusError,
    encode_request,
    lookup_opcode,
)
from nxtfleet.bridge.protocol.exchange import Exchange, Expired, Pause, ls_query, read_boxes
from nxtfleet.bridge.service.owner import MOTOR, POLL, LinkOwner
from nxtfleet.bridge.sim.registry import wire_for

DISTANCE = bytes([0x02, 0x42])


def ultrasonic(brick: Brick, name: str, cm: int) -> None:
    """The simulated ultrasonic on S4 of brick ``name`` sees ``cm``; the port set up for it
    and valid (LSWRITE waits for that: data is invalid a while after SETINPUTMODE)."""
    wire_for(name).brick.ultrasonic.distance_cm = cm
    brick.set_input_mode(port="S4", sensor_type="LOWSPEED_9V", sensor_mode="RAWMODE",
                         reply=True)
    deadline = time.monotonic() + 5
    while not brick.get_input_values(port="S4")["valid"]:
        assert time.monotonic() < deadline, "S4 never valid"
        time.sleep(0.005)


def names(arrivals: list[tuple[int, bytes]]) -> list[str]:
    """The commands a brick received, in order."""
    return [cmd.name for _, telegram in arrivals
            if (cmd := lookup_opcode(telegram[0], telegram[1])) is not None]


def test_the_client_runs_the_i2c_query_straight_through(brick_name: str) -> None:
    with Brick(f"sim:{brick_name}") as brick:
        ultrasonic(brick, brick_name, 42)
        sim = wire_for(brick_name).brick
        before = len(sim.arrivals)
        assert brick.ls_query("S4", DISTANCE, 1) == bytes([42])
        sent = names(list(sim.arrivals)[before:])
        assert sent[0] == "ls_write" and sent[-1] == "ls_read"
        assert set(sent[1:-1]) == {"ls_get_status"} and len(sent) >= 3


def test_an_exchange_out_of_time_is_a_link_timeout(brick_name: str) -> None:
    def forever() -> Exchange[None]:
        yield encode_request("keep_alive")
        raise Expired("never done")

    with open_link(f"sim:{brick_name}") as link, \
            pytest.raises(LinkTimeout, match=f"sim:{brick_name}: never done"):
        link.run(forever())


def test_a_status_error_ends_an_exchange(brick_name: str) -> None:
    """S1 is no I2C port: LSWRITE's error (not a pending status) ends the query at once."""
    with Brick(f"sim:{brick_name}") as brick, pytest.raises(StatusError):
        brick.ls_query("S1", DISTANCE, 1)


def test_the_client_drains_the_response_boxes_in_order(brick_name: str) -> None:
    """echo.rxe copies inbox k into box k+10; read_boxes takes them box by box, each box
    oldest first, and they are gone after."""
    with Brick(f"sim:{brick_name}") as brick:
        with pytest.raises(NoActiveProgramError):  # no program: no boxes
            brick.read_boxes()
        brick.start_program(file_name="echo.rxe")
        deadline = time.monotonic() + 10
        while True:
            try:
                brick.get_current_program_name()
                break
            except NoActiveProgramError:
                assert time.monotonic() < deadline, "echo.rxe never ran"
                time.sleep(0.01)
        for inbox, text in ((2, "b1"), (0, "a"), (2, "b2")):
            brick.message_write(inbox=inbox, message=text, reply=True)
        got: list[tuple[int, bytes]] = []
        while len(got) < 3 and time.monotonic() < deadline:
            got += brick.read_boxes()
            time.sleep(0.01)
        assert sorted(got, key=lambda m: m[0]) == [(10, b"a"), (12, b"b1"), (12, b"b2")]
        assert [m for m in got if m[0] == 12] == [(12, b"b1"), (12, b"b2")]
        assert brick.read_boxes() == []


def test_read_boxes_reports_each_empty_box(brick_name: str) -> None:
    emptied: list[int] = []
    with Brick(f"sim:{brick_name}") as brick:
        brick.start_program(file_name="echo.rxe")
        deadline = time.monotonic() + 10
        while True:
            try:
                assert brick.link.run(read_boxes(lambda *_: None, emptied=emptied.append)) == 0
                break
            except NoActiveProgramError:
                assert time.monotonic() < deadline, "echo.rxe never ran"
                time.sleep(0.01)
    assert emptied == list(range(10, 20))


def owner_of(brick_name: str) -> LinkOwner:
    owner = LinkOwner(f"sim:{brick_name}", lambda link: None, lambda e: None)
    owner.start()
    assert owner.up.wait(10), "link never came up"
    return owner


def test_the_link_thread_lets_motor_jobs_in_between_the_steps(brick_name: str) -> None:
    """The bridge's I2C query is three or more telegrams: a motor command submitted while
    it runs reaches the brick before its LSREAD, not after the whole exchange."""
    with Brick(f"sim:{brick_name}") as brick:
        ultrasonic(brick, brick_name, 77)
    sim = wire_for(brick_name).brick
    owner = owner_of(brick_name)
    result: dict[str, Any] = {}
    finished = threading.Event()
    written = threading.Event()

    def steps() -> Exchange[bytes]:  # the query, telling when its LSWRITE was answered
        query = ls_query(3, DISTANCE, 1)
        reply = None
        while True:
            try:
                step = query.send(reply)
            except StopIteration as stop:
                return stop.value
            if isinstance(step, Pause) and not written.is_set():
                written.set()
                time.sleep(0.05)  # on the timer thread: time for the motor job to queue
            reply = yield step

    def done(data: bytes | None, error: Exception | None) -> None:
        result.update(data=data, error=error)
        finished.set()

    stop = encode_request("set_output_state", reply=False, port="A", power=0, mode=0,
                          run_state=0)
    try:
        before = len(sim.arrivals)
        assert owner.run_exchange(POLL, steps(), done)
        assert written.wait(5)
        assert owner.submit(MOTOR, stop, lambda *_: None)
        assert finished.wait(10)
        assert result == {"data": bytes([77]), "error": None}
        sent = names(list(sim.arrivals)[before:])
        assert sent.index("ls_write") < sent.index("set_output_state") < sent.index("ls_read")
    finally:
        owner.stop()


def test_the_link_thread_reports_an_exchange_that_fails(brick_name: str) -> None:
    owner = owner_of(brick_name)
    result: dict[str, Any] = {}
    finished = threading.Event()
    try:
        assert owner.run_exchange(POLL, ls_query(0, DISTANCE, 1),
                                  lambda d, e: (result.update(d=d, e=e), finished.set()))
        assert finished.wait(10)
        assert result["d"] is None and isinstance(result["e"], StatusError)
    finally:
        owner.stop()


def test_no_exchange_starts_while_the_link_is_down(brick_name: str) -> None:
    wire = wire_for(brick_name)
    owner = owner_of(brick_name)
    called: list[object] = []
    started: list[bool] = []

    def exchange() -> Exchange[None]:
        started.append(True)
        yield encode_request("keep_alive")

    try:
        wire.drop()
        deadline = time.monotonic() + 10
        while owner.up.is_set():  # the next exchange finds the link gone
            owner.submit(POLL, encode_request("keep_alive"), lambda *_: None)
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert not owner.run_exchange(POLL, exchange(), lambda *a: called.append(a))
        assert called == [] and started == []
    finally:
        wire.restore()
        owner.stop()
