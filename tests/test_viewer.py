"""No orphans: `up --serve` and `view --web` leave no Rerun process behind, whether they
end by themselves or get SIGTERM; the ports are configurable (telemetry.grpc_port,
telemetry.web_port, --grpc-port, --web-port, view --port).

The oracle is the kernel: /proc/net/tcp* lists no socket listening on the ports, and no
process in /proc runs with the web port on its command line.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from helpers import free_port, nxtfleet, reaped, run, terminated, wait_for


def listening(port: int) -> bool:
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in list(f)[1:]:
                local, state = line.split()[1], line.split()[3]
                if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:
                    return True
    return False


def viewers(port: int) -> list[int]:
    """Pids of processes with ``port`` as an argument (a rerun serving it)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                args = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if str(port).encode() in args and any(b"rerun" in a for a in args):
                pids.append(int(entry.name))
    return pids


def assert_no_orphans(*ports: int) -> None:
    for port in ports:  # a dying viewer may take a moment to let go
        wait_for(lambda p=port: not listening(p) and not viewers(p), timeout=10)


@pytest.fixture(scope="module")
def one_brick(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    tmp = tmp_path_factory.mktemp("viewer")
    (tmp / "fleet.yaml").write_text(yaml.safe_dump({
        "name": "viewer", "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]},
        "bricks": [{"name": "solo", "link": "sim:solo", "motors": {"A": "arm"}}],
        "choreography": [{"move": {"solo.arm": "90@60"}}]}, sort_keys=False))
    yield tmp


def test_up_serve_once_leaves_no_viewer(one_brick: Path) -> None:
    grpc, web = free_port(), free_port()
    out = run(one_brick, "up", "--once", "--serve", "--grpc-port", str(grpc), "--web-port",
              str(web), "--record", "solo.rrd", timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert f":{grpc}" in out.stdout and f":{web}/" in out.stdout  # the ports it was given
    assert_no_orphans(grpc, web)


def test_up_serve_sigterm_leaves_no_viewer(one_brick: Path) -> None:
    grpc, web = free_port(), free_port()
    data = yaml.safe_load((one_brick / "fleet.yaml").read_text())
    data["telemetry"] = {"serve": True, "grpc_port": grpc, "web_port": web}  # from the file
    (one_brick / "served.yaml").write_text(yaml.safe_dump(data))
    with reaped(nxtfleet("up", "--no-record", str(one_brick / "served.yaml"),
                         cwd=one_brick)) as proc:
        wait_for(lambda: listening(web) and listening(grpc), timeout=60)
        wait_for(lambda: viewers(web), timeout=10)  # a rerun process serves it
        stdout, stderr = terminated(proc, timeout=60)
        assert proc.returncode == 0, stdout + stderr
    assert_no_orphans(grpc, web)


def test_view_web_sigterm_leaves_no_viewer(one_brick: Path) -> None:
    recording = one_brick / "solo.rrd"
    if not recording.is_file():  # written by the first test, or now
        assert run(one_brick, "up", "--once", "--record", "solo.rrd").returncode == 0
    web = free_port()
    with reaped(nxtfleet("view", "--web", str(recording), "--port", str(web),
                         cwd=one_brick)) as proc:
        wait_for(lambda: listening(web), timeout=60)
        stdout, stderr = terminated(proc)
        assert proc.returncode == 0, stdout + stderr
    assert_no_orphans(web)


def test_bad_ports_are_usage_errors(one_brick: Path) -> None:
    out = run(one_brick, "up", "--serve", "--web-port", "70000")
    assert out.returncode == 2 and "'70000' is not a TCP port" in out.stderr, out.stderr
    data = yaml.safe_load((one_brick / "fleet.yaml").read_text())
    data["telemetry"] = {"grpc_port": 0}
    (one_brick / "bad.yaml").write_text(yaml.safe_dump(data))
    out = run(one_brick, "up", "bad.yaml")
    assert out.returncode == 2 and "telemetry.grpc_port" in out.stderr, out.stderr
