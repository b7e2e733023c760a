"""The shipped programs (programs/*.nxc, compiled by nbc and committed as .rxe) on the VM:
the simulated brick's default flash holds them, and STARTPROGRAM runs them."""

from __future__ import annotations

from pathlib import Path

import pytest

from nxtfleet.bridge.protocol import (
    EmptyMailboxError,
    NoActiveProgramError,
    command,
    decode_reply,
    encode_request,
)
from nxtfleet.bridge.sim.brick import SimBrick
from nxtfleet.bridge.sim.clock import ManualClock
from nxtfleet.bridge.sim.programs import shipped
from nxtfleet.bridge.sim.vm import Prog, nbc

PROGRAMS = Path(__file__).resolve().parent.parent / "programs"


def call(brick: SimBrick, name: str, **fields: object) -> dict:
    reply = brick.handle(encode_request(name, reply=True, **fields))
    assert reply is not None
    return decode_reply(command(name), reply)


def running(name: str) -> tuple[SimBrick, ManualClock]:
    clock = ManualClock()
    brick = SimBrick("VM", clock=clock, program_start_delay=0)  # its default flash
    call(brick, "start_program", file_name=name)
    return brick, clock


def advance(brick: SimBrick, clock: ManualClock, seconds: float, step: float = 0.001) -> None:
    for _ in range(round(seconds / step)):
        clock.advance(step)
        brick.advance()


def test_the_default_flash_holds_the_committed_programs_at_their_sizes() -> None:
    committed = {p.name: p.read_bytes() for p in PROGRAMS.glob("*.rxe")}
    assert sorted(committed) == ["echo.rxe", "idle.rxe", "report.rxe"]
    assert shipped() == committed  # read from the installed package (importlib.resources)
    flash = SimBrick("VM").system.flash
    assert sorted(flash.files()) == sorted((n, len(d)) for n, d in committed.items())
    assert all(flash.get(n).is_linear and flash.get(n).content == d
               for n, d in committed.items())


@pytest.mark.skipif(nbc.find() is None, reason=nbc.MISSING)
def test_committed_programs_are_what_nbc_makes() -> None:
    assert sorted(p.name for p in PROGRAMS.glob("*.nxc")) == ["echo.nxc", "idle.nxc", "report.nxc"]
    assert nbc.stale(PROGRAMS) == []
    assert nbc.main(["--check", str(PROGRAMS)]) == 0


def test_echo_returns_every_message_unchanged_in_box_k_plus_10() -> None:
    brick, clock = running("echo.rxe")
    advance(brick, clock, 0.01)
    sent = {k: [f"m{k}.{i}" for i in range(3)] for k in range(10)}
    sent[4] = ["x", "y" * 58, bytes(range(1, 200, 7)).decode("latin-1")]  # 1 to 58 bytes
    for i in range(3):
        for k in range(10):
            call(brick, "message_write", inbox=k, message=sent[k][i].encode("latin-1"))
        advance(brick, clock, 0.03)  # more than one round of polling (20 ms)
    for k in range(10):
        got = []
        while True:
            try:
                reply = call(brick, "message_read", remote_inbox=k + 10, local_inbox=0,
                             remove=True)
            except EmptyMailboxError:
                break
            got.append(reply["message"].decode("latin-1"))
        assert got == sent[k], k
    assert brick.program.vm.state == Prog.RUNNING


def test_echo_keeps_up_with_five_messages_per_inbox_between_polls() -> None:
    brick, clock = running("echo.rxe")
    advance(brick, clock, 0.01)
    for i in range(5):  # a queue holds five: all arrive within one millisecond
        call(brick, "message_write", inbox=0, message=f"burst{i}".encode())
    advance(brick, clock, 0.02)
    got = [call(brick, "message_read", remote_inbox=10, local_inbox=0, remove=True)["message"]
           for _ in range(5)]
    assert got == [f"burst{i}".encode() for i in range(5)]


def test_idle_runs_until_it_is_stopped() -> None:
    brick, clock = running("idle.rxe")
    advance(brick, clock, 30.0, step=0.5)
    vm = brick.program.vm
    assert vm.state == Prog.RUNNING
    assert vm.executed < 30 * 10  # a few instructions per round of a second
    call(brick, "stop_program")
    advance(brick, clock, 0.01)  # the program is gone in the next tick
    with pytest.raises(NoActiveProgramError):
        call(brick, "get_current_program_name")
