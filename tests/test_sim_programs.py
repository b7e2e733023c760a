"""The program lifecycle of the simulated firmware (bridge/sim/runner.py), on a ManualClock.

Sources: c_cmd.c cCmdHandleRemoteCommands (STARTPROGRAM, STOPPROGRAM, MESSAGEREAD),
cCmdCtrl (VM states), c_ui.c cUiCtrl and Functions.inl cUiFileRun (the UI's run and its
end-of-program display), d_loader.c (FINDFIRST patterns). See docs/fidelity.md.
"""

from __future__ import annotations

import pytest
from test_sim import MOTOR_ON, Sim

from nxtfleet.bridge.protocol import EmptyMailboxError, NoActiveProgramError, encode_request
from nxtfleet.bridge.sim.runner import DISPLAY_S

TICK = 0.001


def running(sim: Sim) -> str | None:
    try:
        return sim.call("get_current_program_name")["file_name"]
    except NoActiveProgramError:
        return None


@pytest.fixture
def sim() -> Sim:
    return Sim()


# -- starting --------------------------------------------------------------------------

def test_program_start_is_delayed(sim: Sim) -> None:
    assert sim.call("start_program", file_name="echo.rxe") == {}
    reply = sim.raw(encode_request("get_current_program_name"))
    assert reply == bytes.fromhex("02 11 ec") + bytes(20)
    with pytest.raises(NoActiveProgramError):
        sim.call("message_write", inbox=0, message="too early")
    sim.run(0.01)
    assert running(sim) == "echo.rxe"
    sim.call("message_write", inbox=0, message="now")


def test_program_start_resets_outputs_and_inputs(sim: Sim) -> None:
    sim.call("set_output_state", port="B", power=60, tacho_limit=1000, **MOTOR_ON)
    sim.call("set_input_mode", port="S2", sensor_type="LIGHT_ACTIVE", sensor_mode="PCTFULLSCALE")
    sim.run(0.5)
    assert sim.motor(1)["tacho_count"] > 100
    sim.start()
    m = sim.motor(1)
    assert (m["power"], m["mode"], m["run_state"], m["tacho_limit"]) == (0, 0, 0, 0)
    assert m["tacho_count"] <= 30 and m["block_tacho_count"] <= 30  # zeroed, then coasting
    s = sim.sensor(1)
    assert (s["sensor_type"], s["sensor_mode"], s["scaled_value"]) == (0, 0, 0)
    sim.run(0.025)
    assert sim.sensor(1)["valid"] is True  # c_input makes the data valid again by itself


@pytest.mark.parametrize(("sent", "runs"), [
    ("echo.rxe", "echo.rxe"), ("ECHO.RXE", "echo.rxe"), ("Idle.Rxe", "idle.rxe"),
    ("echo.*", "echo.rxe"), ("*.rxe", "report.rxe"), ("*.*", "report.rxe"),  # newest first
])
def test_start_program_finds_the_file_as_the_loader_does(sim: Sim, sent: str, runs: str) -> None:
    """FINDFIRST is case-insensitive with the loader's wildcards; the program runs under the
    name as sent (cCmdActivateProgram keeps pFileName as ActiveProgName)."""
    assert sim.call("start_program", file_name=sent) == {}
    sim.run(0.01)
    assert running(sim) == sent
    sim.call("message_write", inbox=2, message="which?")
    sim.run(0.03)  # echo.rxe looks at its inboxes every 20 ms
    if runs == "echo.rxe":  # only the echo answers in box 12
        assert sim.call("message_read", remote_inbox=12, remove=True)["message"] == b"which?"
    else:
        with pytest.raises(EmptyMailboxError):
            sim.call("message_read", remote_inbox=12)


@pytest.mark.parametrize("name", ["nope.rxe", "ech*.rxe", "echo.rx", "echo"])
def test_start_program_of_a_missing_file_is_0xc0(sim: Sim, name: str) -> None:
    assert sim.status("start_program", file_name=name) == 0xC0
    sim.run(0.1)
    assert running(sim) is None


def test_a_start_waits_for_the_sound(sim: Sim) -> None:
    """cUiFileRun waits for SOUND_IDLE before it asks the VM to run the file."""
    sim.call("play_tone", frequency=440, duration=300)
    sim.call("start_program", file_name="idle.rxe")
    sim.run(0.29)
    assert running(sim) is None
    sim.run(0.02)
    assert running(sim) == "idle.rxe"


def test_a_looping_sound_holds_a_start_until_it_is_stopped(sim: Sim) -> None:
    sim.call("play_sound_file", loop=True, file_name="! Attention.rso")
    sim.call("start_program", file_name="idle.rxe")
    sim.run(5.0)
    assert running(sim) is None
    sim.call("stop_sound_playback")
    sim.run(0.01)
    assert running(sim) == "idle.rxe"


# -- a start while a program runs -------------------------------------------------------

def test_start_while_running_keeps_the_running_program(sim: Sim) -> None:
    sim.start("idle.rxe")
    sim.call("message_write", inbox=4, message="kept")
    assert sim.call("start_program", file_name="echo.rxe") == {}  # 0x00, and nothing else
    sim.run(1.0)
    assert running(sim) == "idle.rxe"
    assert sim.call("message_read", remote_inbox=4)["message"] == b"kept"  # queues intact


def test_the_waiting_start_is_dropped_when_a_remote_program_ends(sim: Sim) -> None:
    sim.start("idle.rxe")
    sim.call("start_program", file_name="echo.rxe")
    sim.call("stop_program")
    sim.run(DISPLAY_S + 1.0)
    assert running(sim) is None  # UI_EXECUTE_LMS_FILE went down with the idle run


def test_a_start_waits_for_a_program_started_on_the_brick(sim: Sim) -> None:
    """A run from the brick's menu leaves UI_EXECUTE_LMS_FILE alone: the request waits,
    and the UI picks it up when the run and its display are over."""
    assert sim.brick.run_from_menu("idle.rxe")
    sim.run(0.01)
    assert running(sim) == "idle.rxe"
    sim.call("start_program", file_name="echo.rxe")
    sim.run(0.5)
    assert running(sim) == "idle.rxe"
    sim.call("stop_program")
    sim.run(DISPLAY_S - 0.01)
    assert running(sim) is None
    sim.run(0.03)
    assert running(sim) == "echo.rxe"


# -- stopping --------------------------------------------------------------------------

def test_stop_program_takes_effect_in_the_next_tick(sim: Sim) -> None:
    assert sim.status("stop_program") == 0xEC
    sim.start()
    sim.call("message_write", inbox=3, message="doomed")
    sim.call("set_output_state", port="A", power=50, **MOTOR_ON)
    assert sim.call("stop_program") == {}
    # same tick: DeactivateFlag is set, the VM drops the program in the next one
    assert running(sim) == "idle.rxe"
    sim.run(TICK)
    with pytest.raises(NoActiveProgramError):
        sim.call("message_read", remote_inbox=3)
    m = sim.motor(0)
    assert (m["run_state"], m["power"]) == (0, 0)  # an abort resets the devices at once
    assert sim.status("stop_program") == 0xEC


def test_queues_are_destroyed_and_made_anew(sim: Sim) -> None:
    sim.start("echo.rxe")
    sim.call("message_write", inbox=1, message="old")
    sim.run(0.03)  # echoed into box 11 (echo.rxe looks every 20 ms)
    assert sim.call("message_read", remote_inbox=11)["message"] == b"old"
    sim.call("stop_program")
    sim.run(DISPLAY_S + 0.05)
    sim.start("echo.rxe")
    with pytest.raises(EmptyMailboxError):
        sim.call("message_read", remote_inbox=11)


@pytest.mark.parametrize(("delay", "started"), [
    (0.0, False), (TICK + DISPLAY_S - 0.005, False), (TICK + DISPLAY_S + 0.005, True)])
def test_a_start_during_the_end_of_program_display_is_lost(sim: Sim, delay: float,
                                                            started: bool) -> None:
    sim.start("idle.rxe")
    sim.call("stop_program")
    sim.run(delay)
    assert sim.call("start_program", file_name="echo.rxe") == {}  # 0x00 either way
    sim.run(2.0)
    assert running(sim) == ("echo.rxe" if started else None)


# -- a program that ends by itself ------------------------------------------------------

def run_to(sim: Sim, after_start: float) -> None:
    """Advance to ``after_start`` seconds after the running program was activated."""
    sim.run(sim.brick.runner.started_at + after_start - sim.clock.now())


def run_to_its_end(sim: Sim) -> None:
    """Advance tick by tick until the running program has ended by itself (its last
    instruction ran; the VM drops it in the next tick)."""
    for _ in range(2000):
        if sim.brick.runner.phase != "running":
            return
        sim.run(TICK)
    raise AssertionError("the program did not end")


def report_results(sim: Sim) -> list[bytes]:
    got = []
    while True:
        try:
            got.append(sim.call("message_read", remote_inbox=10, remove=True)["message"])
        except EmptyMailboxError:
            return got


def test_results_read_before_the_end_arrive(sim: Sim) -> None:
    sim.start("report.rxe")
    run_to(sim, 0.49)
    assert report_results(sim) == []
    run_to(sim, 0.55)  # posted at 0.5 s, ends at 0.6 s
    assert report_results(sim) == [f"result {i}".encode() for i in range(5)]
    run_to(sim, 0.595)
    assert running(sim) == "report.rxe"
    run_to(sim, 0.61)
    assert running(sim) is None


def test_results_not_read_before_the_end_are_destroyed(sim: Sim) -> None:
    sim.start("report.rxe")
    run_to(sim, 0.55)
    run_to_its_end(sim)
    assert 0.6 <= sim.brick.now - sim.brick.runner.started_at < 0.61
    assert sim.brick.mailboxes[10]  # the results are there until the end's next tick
    sim.run(TICK)
    with pytest.raises(NoActiveProgramError):
        sim.call("message_read", remote_inbox=10)


def test_a_program_that_ends_by_itself_leaves_the_motors_until_the_display_is_over(
        sim: Sim) -> None:
    """VM_RESET1 resets the devices only after an abort; a normal end waits for the UI
    (PROG_RESET), so a motor the program left running runs on meanwhile."""
    sim.start("report.rxe")
    sim.call("set_output_state", port="C", power=40, **MOTOR_ON)
    sim.run(0.7)
    assert running(sim) is None
    assert sim.motor(2)["run_state"] == 0x20
    sim.run(DISPLAY_S)
    assert sim.motor(2)["run_state"] == 0 and sim.motor(2)["power"] == 0


@pytest.mark.parametrize("stop", [True, False])
def test_a_stop_between_the_end_and_its_drop_aborts_the_next_program(sim: Sim,
                                                                     stop: bool) -> None:
    """In the tick after a program's own end its handle still exists: STOPPROGRAM says
    0x00 and leaves DeactivateFlag set, which the next program meets in its first tick."""
    sim.start("report.rxe")
    run_to_its_end(sim)  # it has ended; the VM drops it at the next tick
    if stop:
        assert sim.call("stop_program") == {}
    sim.run(DISPLAY_S + 0.01)
    sim.call("start_program", file_name="idle.rxe")
    sim.run(0.5)
    assert running(sim) == (None if stop else "idle.rxe")


# -- mailboxes and no-reply queries -----------------------------------------------------

def test_no_reply_message_read_consumes_nothing(sim: Sim) -> None:
    """RC_MESSAGE_READ runs only 'if (SendResponse == TRUE)'."""
    sim.start()
    sim.call("message_write", inbox=5, message="stay")
    sim.send("message_read", remote_inbox=5, remove=True)
    assert sim.call("message_read", remote_inbox=5, remove=True)["message"] == b"stay"


def test_no_reply_ls_read_reads_nothing(sim: Sim) -> None:
    sim.call("set_input_mode", port="S4", sensor_type="LOWSPEED_9V")
    sim.run(0.05)
    sim.brick.ultrasonic.distance_cm = 77
    sim.call("ls_write", port=3, tx_data=bytes([0x02, 0x42]), rx_data_length=1)
    sim.run(0.01)
    sim.send("ls_read", port=3)
    assert sim.call("ls_read", port=3)["rx_data"] == bytes([77])


def test_message_write_takes_boxes_0_to_19(sim: Sim) -> None:
    sim.start()
    sim.call("message_write", inbox=19, message="planted")
    assert sim.call("message_read", remote_inbox=19, remove=True)["message"] == b"planted"


@pytest.mark.parametrize(("status", "kept"), [(0x00, True), (0x20, True), (0xDD, False)])
def test_a_slave_reply_is_kept_unless_its_status_is_an_error(sim: Sim, status: int,
                                                             kept: bool) -> None:
    """The REPLY branch checks !IS_ERR(status): any status below 0x80 passes."""
    sim.start()
    sim.raw(bytes([0x02, 0x13, status, 6, 3]) + b"ok\0".ljust(59, b"\0"))
    if kept:
        assert sim.call("message_read", remote_inbox=6)["message"] == b"ok"
    else:
        with pytest.raises(EmptyMailboxError):
            sim.call("message_read", remote_inbox=6)


def test_a_program_starts_when_the_firmware_started_it_not_when_asked_next(sim: Sim) -> None:
    """The simulator catches up lazily: a program activated in the past counts its time
    from its activation, so nothing it did meanwhile is missed or delayed."""
    sim.call("start_program", file_name="report.rxe")
    sim.run(0.005 + 0.595)  # no telegram in between: it runs from its activation
    assert running(sim) == "report.rxe" and len(sim.brick.mailboxes[10]) == 5
    sim.run(0.015)  # it ended 0.6 s after its activation, and was dropped
    assert running(sim) is None


# -- Command.mod's ProgStatus: how the last program ended, readable from outside ---------

PROG_IDLE, PROG_OK, PROG_RUNNING, PROG_ERROR, PROG_ABORT = range(5)  # c_cmd.iom


def prog_status(sim: Sim) -> int:
    """ProgStatus as a host reads it: READ IO MAP of Command.mod at 28 (NXC's
    CommandOffsetProgStatus)."""
    reply = sim.raw(encode_request("read_io_map", module_id=0x00010001, offset=28,
                                   bytes_to_read=1))
    assert reply is not None and reply[2] == 0
    return reply[-1]


@pytest.mark.parametrize(("how", "status"), [("stop", PROG_ABORT), ("end", PROG_OK)])
def test_prog_status_says_how_a_program_ended_until_the_display_is_over(
        sim: Sim, how: str, status: int) -> None:
    """c_cmd.c cCmdCtrl sets PROG_OK / PROG_ABORT at the end; the UI sets PROG_RESET when
    its display is over (Functions.inl cUiFileRun), and the VM then PROG_IDLE."""
    assert prog_status(sim) == PROG_IDLE
    sim.start("report.rxe")
    assert prog_status(sim) == PROG_RUNNING
    if how == "stop":
        sim.call("stop_program")
        sim.run(TICK)
    else:
        run_to_its_end(sim)
    assert prog_status(sim) == status
    sim.run(DISPLAY_S - 0.01)
    assert prog_status(sim) == status
    sim.run(0.02)
    assert prog_status(sim) == PROG_IDLE
    assert sim.brick.runner.ending.status == status


def test_a_program_whose_file_went_ends_with_prog_error(sim: Sim) -> None:
    """The UI picks a start up after the sound; a file deleted meanwhile cannot be opened
    (cCmdActivateProgram: ERR_FILE), and the end is shown like any other."""
    sim.call("play_tone", frequency=440, duration=100)
    sim.call("start_program", file_name="idle.rxe")
    assert sim.call("delete", file_name="idle.rxe") == {"file_name": "idle.rxe"}
    sim.run(0.2)
    assert running(sim) is None and prog_status(sim) == PROG_ERROR
    assert sim.brick.runner.ending.error == "cannot open idle.rxe: file not found"
