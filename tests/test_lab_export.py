"""The secured lab as a person uses it: `lab init --host ADDRESS` puts the address in every
client config (and the router listens there), and `lab export USER DIR` hands over a folder
that, moved anywhere, connects as that user."""

from __future__ import annotations

import shutil
import signal
import socket
import stat
from pathlib import Path

import pytest
from helpers import free_port, nxtfleet, run, wait_for
from test_security import FLEET, USERS

from nxtfleet.orchestrator import lab
from nxtfleet.orchestrator.config import load_fleet
from nxtfleet.orchestrator.fleet import Fleet

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)

ADDRESS = "127.0.0.2"  # another address of this host (all of 127/8 is loopback)


def reachable(host: str, port: int) -> bool:
    try:
        socket.create_connection((host, port), timeout=1).close()
    except OSError:
        return False
    return True


def test_host_address_in_every_config_and_export_connects_elsewhere(tmp_path: Path) -> None:
    home = tmp_path / "teacher"
    home.mkdir()
    port = free_port()
    path = home / "fleet.yaml"
    path.write_text(FLEET.format(port=port, security=USERS))
    init = run(home, "lab", "init", str(path), "--host", ADDRESS)
    assert init.returncode == 0, init.stderr
    assert f"clients connect to tls/{ADDRESS}:{port}" in init.stdout
    fleet = load_fleet(path)
    for principal in lab.Lab.of(fleet).principals:  # orchestrator, bridges and users alike
        config = lab.read_config(lab.config_for(fleet, principal))
        assert config["connect"]["endpoints"] == [f"tls/{ADDRESS}:{port}"], principal
    router = lab.read_config(lab.config_for(fleet, lab.ROUTER))["listen"]["endpoints"]
    assert [e.split("#")[0] for e in router] == [f"tls/127.0.0.1:{port}",
                                                 f"tls/{ADDRESS}:{port}"]

    out = run(home, "lab", "export", "alice", "for-alice")
    assert out.returncode == 0, out.stderr
    exported = home / "for-alice"
    names = sorted(str(p.relative_to(exported)) for p in exported.rglob("*") if p.is_file())
    assert names == ["ca.pem", "fleet.yaml", "keys/alice.key", "keys/alice.pem",
                     "user-alice.json5"], names
    assert stat.S_IMODE((exported / "keys/alice.key").stat().st_mode) == 0o600
    assert stat.S_IMODE((exported / "user-alice.json5").stat().st_mode) == 0o600
    assert str(home) not in (exported / "user-alice.json5").read_text()  # relative paths
    assert "ca.key" not in names and "users.txt" not in names  # nothing of anyone else's
    moved = tmp_path / "elsewhere" / "alice"
    moved.parent.mkdir()
    shutil.move(exported, moved)

    up = nxtfleet("up", "--no-record", str(path), cwd=home)
    try:
        wait_for(lambda: reachable(ADDRESS, port), timeout=60)  # the router is up
        with Fleet.connect(path, name="test") as orchestrator:  # through ADDRESS too
            assert orchestrator.wait_alive(timeout=60) == set()
        status = run(moved, "status", NXTFLEET_PRINCIPAL="alice")
        assert status.returncode == 0, status.stdout + status.stderr
        rows = [line.split()[:2] for line in status.stdout.splitlines()[2:]
                if line.strip() and not line.split()[0].endswith(":")]  # rows, not notes
        assert rows == [["arm", "yes"]], status.stdout  # only the brick alice may see
        assert f"at tls/{ADDRESS}:{port}" in status.stdout.splitlines()[0]
        stop = run(moved, "stop", NXTFLEET_PRINCIPAL="alice")  # her bricks, not the others
        assert stop.returncode == 0, stop.stdout + stop.stderr
        rows = [line.split()[0] for line in stop.stdout.splitlines()[2:] if line.strip()]
        assert rows == ["arm"], stop.stdout
        with Fleet.connect(config_file=moved / "user-alice.json5", name="alice") as alice:
            wait_for(lambda: "arm" in alice.alive(), timeout=30)
            assert alice["arm"].get_battery_level()["voltage"] > 0
    finally:
        up.send_signal(signal.SIGTERM)
        up.communicate(timeout=60)


def test_export_errors(tmp_path: Path) -> None:
    path = tmp_path / "fleet.yaml"
    path.write_text(FLEET.format(port=free_port(), security=USERS))
    out = run(tmp_path, "lab", "export", "alice", "x")
    assert out.returncode == 2 and "run `nxtfleet lab init" in out.stderr, out.stderr
    out = run(tmp_path, "lab", "export", "mallory", "x")
    assert out.returncode == 2 and "no user 'mallory'" in out.stderr, out.stderr
    assert "users: alice, visitor" in out.stderr
