"""`nxtfleet up` as a real process: the default fleet end to end, and a bridge restarted."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
import yaml
from helpers import ROOT, free_port, nxtfleet, wait_for

from nxtfleet.bridge.protocol import NoActiveProgramError
from nxtfleet.orchestrator.fleet import Fleet

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)


def fleet_file(tmp_path: Path, **changes) -> tuple[Path, str]:
    """The repository's default fleet.yaml, listening on a free loopback port."""
    data = yaml.safe_load((ROOT / "fleet.yaml").read_text())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data["zenoh"] = {"listen": [endpoint]}
    data.update(changes)
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path, endpoint


def program(fleet: Fleet, brick: str) -> str | None:
    try:
        return fleet[brick].get_current_program_name()["file_name"]
    except NoActiveProgramError:
        return None


def test_up_once_runs_the_default_choreography(tmp_path: Path) -> None:
    path, _ = fleet_file(tmp_path)
    proc = nxtfleet("up", "--once", str(path))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, out + err
    assert "6 of 6 steps succeeded" in out, out
    assert "got 'hello'" in out and "arm/10 -> base/0" in out
    assert "Traceback" not in err


def test_up_restarts_a_killed_bridge_and_stops_everything(tmp_path: Path) -> None:
    path, _ = fleet_file(tmp_path, choreography=[], relays=[])
    proc = nxtfleet("up", str(path))
    try:
        with Fleet.connect(path, name="test", reach=30) as fleet:  # up starts meanwhile
            assert fleet.wait_alive(timeout=60) == set()
            wait_for(lambda: any(r.ok is not None for r in fleet.session.liveliness().get(
                "nxtfleet/fleet/demo", timeout=1.0)), timeout=30)  # prepared: programs run
            first = fleet["arm"].info()["pid"]
            pids = {b: fleet[b].info()["pid"] for b in fleet.names()}
            os.kill(first, signal.SIGKILL)
            wait_for(lambda: "arm" not in fleet.alive(), timeout=10)
            assert fleet.wait_alive(["arm"], timeout=30) == set()
            assert fleet["arm"].info()["pid"] != first  # a new process
            assert fleet["arm"].get_battery_level()["voltage"] > 0
            # the supervisor prepared the new brick again: its program runs
            wait_for(lambda: program(fleet, "arm") == "echo.rxe", timeout=10)
            pids["arm"] = fleet["arm"].info()["pid"]
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, out + err
        assert "restarting" in err  # the supervisor logged the restart
        time.sleep(0.2)
        for pid in pids.values():  # every bridge is gone
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                continue
            raise AssertionError(f"bridge pid {pid} still running")
    finally:
        if proc.poll() is None:
            proc.kill()
            print(proc.communicate()[1])


def tgkill(pid: int, tid: int, sig: int) -> None:
    """Send ``sig`` to one thread of another process (kill(2) lets the kernel choose)."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    tgkill = getattr(libc, "tgkill", None)
    if tgkill is None:  # glibc before 2.30: the raw syscall (x86-64's number)
        if os.uname().machine != "x86_64":
            pytest.skip("no tgkill here")
        def tgkill(p: int, t: int, s: int) -> int:
            return libc.syscall(234, p, t, s)
    if tgkill(pid, tid, sig) != 0:
        raise OSError(ctypes.get_errno(), f"tgkill {pid} {tid}")


def test_up_stops_on_a_sigterm_that_lands_on_another_thread(tmp_path: Path) -> None:
    """A process-wide signal reaches whichever thread the kernel picks, often one of
    Zenoh's; up's main thread, waiting for the signal, still wakes and stops (before, it
    slept on, and a supervisor's SIGTERM was lost)."""
    path, _ = fleet_file(tmp_path, choreography=[], relays=[], bricks=[
        {"name": "arm", "link": "sim:arm"}])
    proc = nxtfleet("up", "--no-record", str(path))
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # piped: "running; Ctrl-C to stop" once up
            if line.startswith("running;"):
                break
        others = [int(t) for t in os.listdir(f"/proc/{proc.pid}/task") if int(t) != proc.pid]
        assert others, "up runs Zenoh's threads beside its own"
        tgkill(proc.pid, others[-1], signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "fleet 'demo' down" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
