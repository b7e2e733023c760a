"""Program deployment on a running fleet: `nxtfleet push`, `files`, `rm`, `rename`, the
bridge's whole-file queries, and the priority queue during an upload.

One fleet for the module, started by `nxtfleet up`: three bricks on simulated links of
each latency profile (usb, bluetooth, none) inside their bridges, and a fourth, `lossy`,
on a pty to a separate `nxtfleet sim` process, killed mid-upload like a pulled cable.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
import zenoh
from helpers import ROOT, SimProcess, free_port, nxtfleet, run, start_sim, wait_for

from nxtfleet.orchestrator.fleet import Fleet

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)

THREE = ("u1", "b1", "n1")
PROFILES = {"u1": "usb", "b1": "bluetooth", "n1": "none"}
ECHO = (ROOT / "programs" / "echo.rxe").read_bytes()  # a real program


class Lab:
    def __init__(self, tmp: Path) -> None:
        self.tmp, self.pty, self.flash = tmp, str(tmp / "lossy.pty"), str(tmp / "flash")
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        bricks = [{"name": n, "link": f"sim:{n}?profile={p}",
                   "rates": {"motor": 0, "sensor": 0, "battery": 0}}
                  for n, p in PROFILES.items()]
        bricks.append({"name": "lossy", "link": f"serial:{self.pty}",
                       "rates": {"motor": 0, "sensor": 0, "battery": 0}})
        self.path = tmp / "fleet.yaml"
        self.path.write_text(yaml.safe_dump({"name": "deploy", "zenoh": {
            "listen": [self.endpoint]}, "bricks": bricks}, sort_keys=False))
        self.sim: SimProcess | None = None

    def start_lossy(self) -> None:
        self.sim = start_sim("lossy", "--pty", self.pty, "--flash", self.flash,
                             "--profile", "bluetooth")

    def nxtfleet(self, *args: str, timeout: float = 120) -> tuple[int, str, str]:
        done = run(self.tmp, *args, "--fleet", str(self.path), timeout=timeout)
        return done.returncode, done.stdout, done.stderr


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    lab = Lab(tmp_path_factory.mktemp("deploy"))
    lab.start_lossy()
    up = nxtfleet("up", str(lab.path))
    try:
        with Fleet.connect(lab.path, name="test", reach=30) as fleet:  # up starts
            assert fleet.wait_alive(timeout=60) == set()
        yield lab
    finally:
        up.terminate()
        up.communicate(timeout=30)
        if lab.sim is not None:
            lab.sim.stop()


@pytest.fixture
def fleet(lab: Lab) -> Iterator[Fleet]:
    with Fleet.connect(lab.path, name="test") as fleet:
        assert fleet.wait_alive(timeout=30) == set()
        yield fleet


def a_file(tmp: Path, name: str, size: int, seed: int = 0) -> Path:
    path = tmp / name
    path.write_bytes(bytes((i * 7 + seed) % 251 for i in range(size)))
    return path


def rows(out: str) -> dict[tuple[str, str], str]:
    """(brick, file) -> result, from push's plain table."""
    table = {}
    for line in out.splitlines():
        cells = line.split()
        if len(cells) >= 4 and cells[-1] == "s" and cells[0] in (*PROFILES, "lossy", "ghost"):
            table[cells[0], cells[1]] = " ".join(cells[2:-2])
    return table


def test_push_to_three_bricks_all_hold_it_and_a_second_push_skips_all(lab: Lab, fleet: Fleet,
                                                                       tmp_path: Path) -> None:
    path = a_file(tmp_path, "deploy.rxe", 3000)
    code, out, err = lab.nxtfleet("push", str(path), "--to", *THREE)
    assert code == 0, out + err
    assert rows(out) == {(b, "deploy.rxe"): "uploaded" for b in THREE}, out
    for b in THREE:  # each brick lists it with its size and gives back the same bytes
        listed = {f["file_name"]: f["file_size"] for f in fleet[b].files()["files"]}
        assert listed["deploy.rxe"] == 3000
        assert fleet[b].download("deploy.rxe") == path.read_bytes()
    code, out, err = lab.nxtfleet("push", str(path), "--to", *THREE)
    assert code == 0, out + err
    assert rows(out) == {(b, "deploy.rxe"): "skipped" for b in THREE}, out


def test_the_same_content_put_there_otherwise_is_skipped_by_reading_it_back(
        lab: Lab, tmp_path: Path) -> None:
    """echo.rxe is preloaded on every simulated brick: no digest, the content read back."""
    (tmp_path / "echo.rxe").write_bytes(ECHO)
    code, out, err = lab.nxtfleet("push", str(tmp_path / "echo.rxe"), "--to", "n1", "u1")
    assert code == 0, out + err
    assert rows(out) == {("n1", "echo.rxe"): "skipped", ("u1", "echo.rxe"): "skipped"}, out


def test_a_different_file_of_the_name_is_replaced_and_started(lab: Lab, fleet: Fleet,
                                                                tmp_path: Path) -> None:
    (tmp_path / "swap.rxe").write_bytes(ECHO[:-2] + b"\0\0")  # differs in padding only
    assert lab.nxtfleet("push", str(tmp_path / "swap.rxe"), "--to", "n1")[0] == 0
    (tmp_path / "swap.rxe").write_bytes(ECHO)
    code, out, err = lab.nxtfleet("push", str(tmp_path / "swap.rxe"), "--to", "n1", "--start")
    assert code == 0, out + err
    assert rows(out) == {("n1", "swap.rxe"): "started"}, out  # the last row of the brick
    assert "replaced" in out
    assert fleet["n1"].get_current_program_name()["file_name"] == "swap.rxe"
    assert fleet["n1"].download("swap.rxe") == ECHO
    # replacing the running program stops it first (DELETE would be refused, 0x8B)
    (tmp_path / "swap.rxe").write_bytes(ECHO[:-1] + b"\x01")
    code, out, err = lab.nxtfleet("push", str(tmp_path / "swap.rxe"), "--to", "n1")
    assert code == 0 and rows(out) == {("n1", "swap.rxe"): "replaced"}, out + err
    assert fleet["n1"].delete("swap.rxe")


def test_no_space_names_the_brick_and_how_much_is_free(lab: Lab, fleet: Fleet,
                                                       tmp_path: Path) -> None:
    big = a_file(tmp_path, "big.rdt", 120_000)  # 121,124 when empty
    code, out, err = lab.nxtfleet("push", str(big), "--to", "n1")
    assert code == 1 and "Traceback" not in err, out + err
    free = fleet["n1"].files()["free_flash"]
    assert err.startswith("nxtfleet push: 1 of 1 brick(s) failed: n1: big.rdt: no space: "
                          f"120000 bytes do not fit in the free flash ({free} bytes free)"), err
    assert "big.rdt" not in {f["file_name"] for f in fleet["n1"].files()["files"]}


def test_a_link_lost_mid_upload_fails_that_brick_only_and_leaves_no_file(
        lab: Lab, fleet: Fleet, tmp_path: Path) -> None:
    path = a_file(tmp_path, "cut.rxe", 8000)  # ~4 s over Bluetooth
    events = fleet.session.declare_subscriber("nxt/lossy/event/upload",
                                              zenoh.handlers.FifoChannel(1024))
    push = nxtfleet("push", str(path), "--to", "lossy", "n1", "--fleet", str(lab.path),
                    cwd=lab.tmp)
    while json.loads(events.recv().payload.to_bytes()).get("state") != "writing":
        pass  # the first chunks are on the brick
    assert lab.sim is not None
    lab.sim.proc.kill()  # the brick is gone mid-upload: its cable pulled
    lab.sim.proc.wait()
    out, err = push.communicate(timeout=60)
    assert push.returncode == 1 and "Traceback" not in err, out + err
    assert "1 of 2 brick(s) failed: lossy: cut.rxe: link lost after " in err, err
    assert "of 8000 bytes" in err
    assert rows(out)[("n1", "cut.rxe")] == "uploaded", out
    lab.start_lossy()  # plugged back in: the bridge reconnects and deletes the name
    assert fleet.wait_alive(["lossy"], timeout=30) == set()
    while (event := json.loads(events.recv().payload.to_bytes()))["state"] != "removed":
        assert event["state"] in ("writing", "failed"), event
    assert event["file_name"] == "cut.rxe"
    wait_for(lambda: "cut.rxe" not in {f["file_name"] for f in fleet["lossy"].files()["files"]},
             timeout=10)
    code, out, err = lab.nxtfleet("push", str(path), "--to", "lossy", timeout=180)
    assert code == 0 and rows(out) == {("lossy", "cut.rxe"): "uploaded"}, out + err
    events.undeclare()


def test_a_motor_command_and_a_synchronized_start_go_out_between_two_writes(
        fleet: Fleet) -> None:
    """A 60 KB upload over the usb profile is ~1,000 WRITEs; a motor command and a
    synchronized move made while it runs are done while later progress events still
    come."""
    u1 = fleet["u1"]
    events = fleet.session.declare_subscriber("nxt/u1/event/upload",
                                              zenoh.handlers.FifoChannel(4096))
    data = bytes(i % 253 for i in range(60_000))  # ~1,000 WRITEs: some seconds
    result: dict = {}
    upload = threading.Thread(target=lambda: result.update(u1.upload(data, "big.rxe")))
    upload.start()
    try:
        while json.loads(events.recv().payload.to_bytes()).get("state") != "writing":
            pass
        u1.motor("A").run(30)  # with a reply: sent and answered by the brick
        assert u1.get_output_state(port="A")["run_state"] == 0x20  # RUNNING
        move = fleet.move(["u1.B=90@60"])  # armed, fired at its deadline, completed
        assert move.ok, move.error
        t_moved = time.time_ns()
        later = json.loads(events.recv().payload.to_bytes())
        while later["t_ns"] < t_moved:
            later = json.loads(events.recv().payload.to_bytes())
        assert later["state"] == "writing" and later["bytes_written"] < len(data), later
    finally:
        upload.join(60)
        u1.motor("A").stop()
        events.undeclare()
    assert result["result"] in ("uploaded", "replaced"), result
    assert u1.delete("big.rxe")


def test_files_rm_and_rename(lab: Lab, fleet: Fleet, tmp_path: Path) -> None:
    a_file(tmp_path, "a.txt", 500)
    assert lab.nxtfleet("push", str(tmp_path / "a.txt"), "--to", "n1", "u1")[0] == 0
    code, out, err = lab.nxtfleet("files", "n1", "u1", "--json")
    assert code == 0, out + err
    lists = {one["brick"]: one for one in map(json.loads, out.splitlines())}
    for b in ("n1", "u1"):
        assert {"file_name": "a.txt", "file_size": 500} in lists[b]["files"]
        assert lists[b]["free_flash"] == fleet[b].get_device_info()["free_flash"]
    code, out, err = lab.nxtfleet("files", "n1")
    assert code == 0 and "a.txt" in out and "(free flash)" in out, out + err
    code, out, err = lab.nxtfleet("rm", "n1", "a.txt")
    assert code == 0 and "deleted a.txt" in out, out + err
    assert "a.txt" not in {f["file_name"] for f in fleet["n1"].files()["files"]}
    code, out, err = lab.nxtfleet("rm", "n1", "a.txt")
    assert code == 1 and err.strip() == "nxtfleet rm: n1: a.txt: no such file", err
    code, out, err = lab.nxtfleet("rename", "u1", "Ulysses")
    assert code == 0, out + err
    assert fleet["u1"].get_device_info()["brick_name"] == "Ulysses"
    code, out, err = lab.nxtfleet("rename", "u1", "a-name-far-too-long")
    assert code == 2 and "1 to 15" in err, err


def test_bad_files_are_refused_before_anything_is_sent(lab: Lab, tmp_path: Path) -> None:
    code, _, err = lab.nxtfleet("push", str(tmp_path / "missing.rxe"))
    assert code == 2 and "missing.rxe: no such file" in err, err
    a_file(tmp_path, "program.backup", 10)
    code, _, err = lab.nxtfleet("push", str(tmp_path / "program.backup"))
    assert code == 2 and "15.3" in err, err


@pytest.mark.parametrize("brick", ["b1", "n1"])  # Bluetooth (121-byte WRITEs) and USB
def test_nxt_push_and_nxt_pythons_file_api_through_the_gateway(lab: Lab, brick: str,
                                                              tmp_path: Path) -> None:
    nxt_locator = pytest.importorskip("nxt.locator")
    import nxt.error

    exe = shutil.which("nxt-push")
    if exe is None:
        pytest.skip("nxt-push (nxt-python's command-line tool) is not installed")
    port = free_port()
    gateway = nxtfleet("gateway", brick, "-e", lab.endpoint, "--port", str(port))
    try:
        assert gateway.stdout.readline().startswith(f"gateway {brick!r} on "), \
            gateway.stderr.read()
        path = a_file(tmp_path, "pushed.rxe", 1000, seed=3)
        for _ in range(2):  # the second time nxt-push deletes, then writes
            done = subprocess.run(
                [exe, "--backend", "socket", "--server-host", "127.0.0.1", "--server-port",
                 str(port), "--name", brick, "--config-filename", os.devnull, str(path)],
                capture_output=True, text=True, timeout=60)
            assert done.returncode == 0, done.stdout + done.stderr
        client = nxt_locator.find(backends=["socket"], server_host="127.0.0.1",
                               server_port=port, config=None, name=brick)
        try:
            assert ("pushed.rxe", 1000) in list(client.find_files("*.*"))
            with client.open_file("pushed.rxe", "rb") as f:
                assert f.read() == path.read_bytes()
            data = bytes(range(256)) * 12  # 3 KB written and read back
            with client.open_file("api.dat", "wb", len(data)) as f:
                f.write(data)
            with client.open_file("api.dat", "rb") as f:
                assert f.read() == data
            with pytest.raises(nxt.error.FileExistsError):
                client.open_file("api.dat", "wb", 10)
            client.file_delete("api.dat")
            client.file_delete("pushed.rxe")
            with pytest.raises(nxt.error.FileNotFoundError):
                client.open_file("api.dat", "rb")
        finally:
            client.close()
    finally:
        gateway.terminate()
        gateway.communicate(timeout=30)


def test_a_brick_that_is_not_up_is_reported_at_once(lab: Lab, tmp_path: Path) -> None:
    a_file(tmp_path, "x.rxe", 100)
    t0 = time.monotonic()
    done = run(tmp_path, "push", str(tmp_path / "x.rxe"), "--to", "n1", "ghost",
               "-e", lab.endpoint)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "1 of 2 brick(s) failed: ghost: x.rxe: brick down: nxt/ghost/@alive/brick is " \
           "not up" in done.stderr, done.stderr
    assert rows(done.stdout).get(("n1", "x.rxe")) in ("uploaded", "skipped"), done.stdout
    assert time.monotonic() - t0 < 30  # not an upload's whole timeout
