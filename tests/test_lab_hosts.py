"""A lab on three "hosts" made of Linux network namespaces: an orchestrator host and two
lab hosts, each lab host with a Zenoh router and a simulated brick.

    nxo (orchestrator, router 10.77.0.1:PORT on bridge br0) ── veth ── nx1 (lab1: arm)
                                                            └─ veth ── nx2 (lab2: base)

The scenario runs inside the orchestrator namespace (tests/lab_scenario.py) and reports
what it saw as JSON: a synchronized move across hosts, a relay across hosts, then a
partition of lab1 (its veth down) and the heal. Skipped where namespaces cannot be made.
"""

from __future__ import annotations

import json
import subprocess
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from helpers import ROOT

from bench.harness import in_ns, namespaces, namespaces_possible

# timing-sensitive: runs while no other test does
pytestmark = [pytest.mark.quiet, pytest.mark.timeout(300)]


@pytest.fixture
def lab() -> Iterator[dict[str, str]]:
    reason = namespaces_possible()
    if reason:
        pytest.skip(reason)
    with namespaces(uuid.uuid4().hex[:4], "10.77.0") as ns:
        yield ns


def test_a_lab_across_three_hosts_with_a_partition(lab: dict[str, str], tmp_path: Path) -> None:
    fleet = {
        "name": f"lab{lab['tag']}",
        "zenoh": {"listen": ["tcp/10.77.0.1:7447"]},
        "bricks": [
            {"name": "arm", "link": "sim:arm", "host": "lab1", "motors": {"A": "shoulder"},
             "program": "echo.rxe"},
            {"name": "base", "link": "sim:base", "host": "lab2", "motors": {"B": "left"},
             "program": "echo.rxe"},
        ],
        "relays": [{"from": "arm/10", "to": "base/0"}],
    }
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(fleet, sort_keys=False))
    logs = {name: (tmp_path / f"{name}.log").open("w")
            for name in ("orch", "lab1", "lab2")}
    procs = [in_ns(lab["orch"], ["-m", "nxtfleet", "-v", "up", str(path), "--no-record"],
                   cwd=tmp_path, stdout=logs["orch"], stderr=subprocess.STDOUT)]
    for host in ("lab1", "lab2"):
        procs.append(in_ns(lab[host], ["-m", "nxtfleet", "-v", "up", str(path), "--host", host],
                           cwd=tmp_path, stdout=logs[host], stderr=subprocess.STDOUT))
    try:
        scenario = in_ns(lab["orch"], [str(ROOT / "tests" / "lab_scenario.py"), str(path),
                          lab["orch"], lab["lab1_outer"], lab["lab1"]], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        out, err = scenario.communicate(timeout=240)
        report = "\n".join(f"--- {n}\n{(tmp_path / f'{n}.log').read_text()[-3000:]}"
                           for n in logs)
        assert scenario.returncode == 0, f"{out}\n{err}\n{report}"
        seen = json.loads(out.strip().splitlines()[-1])
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
        for f in logs.values():
            f.close()
    print(json.dumps(seen, indent=1))
    assert seen["move"]["ok"] and seen["move"]["skew_ms"] is not None
    assert seen["relayed"] == seen["sent"]  # across hosts, in order, once
    assert seen["partition"]["arm_gone"] and not seen["partition"]["move_ok"]
    assert "not alive: arm" in seen["partition"]["move_error"]
    assert seen["partition"]["base_still_moves"]
    assert seen["heal"]["arm_back"]
    assert seen["heal"]["arm_power"] == 0  # the dead-man braked it during the partition
    assert seen["heal"]["during_partition"] == seen["heal"]["recovered"]  # none lost, none twice
    assert seen["heal"]["move_ok"]
