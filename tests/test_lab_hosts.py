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
import os
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from helpers import ROOT

from bench.lab import namespaces_possible, sh

# timing-sensitive: runs while no other test does
pytestmark = [pytest.mark.alone, pytest.mark.timeout(300)]


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[dict[str, str]]:
    reason = namespaces_possible()
    if reason:
        pytest.skip(reason)
    tag = uuid.uuid4().hex[:4]
    ns = {"orch": f"nxo{tag}", "lab1": f"nx1{tag}", "lab2": f"nx2{tag}"}
    try:
        for name in ns.values():
            sh("ip", "netns", "add", name)
            sh("ip", "-n", name, "link", "set", "lo", "up")
        o = ns["orch"]
        sh("ip", "-n", o, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", o, "addr", "add", "10.77.0.1/24", "dev", "br0")
        sh("ip", "-n", o, "link", "set", "br0", "up")
        for i, host in ((1, "lab1"), (2, "lab2")):
            outer, inner = f"vo{i}{tag}", f"vi{i}{tag}"
            sh("ip", "link", "add", outer, "netns", o, "type", "veth", "peer", inner,
               "netns", ns[host])
            sh("ip", "-n", o, "link", "set", outer, "master", "br0", "up")
            sh("ip", "-n", ns[host], "addr", "add", f"10.77.0.1{i}/24", "dev", inner)
            sh("ip", "-n", ns[host], "link", "set", inner, "up")
        yield {**ns, "cut1": f"vo1{tag}", "tag": tag}
    finally:
        for name in ns.values():
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)


def in_ns(ns: str, *argv: str, cwd: Path, **kw) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *argv], cwd=cwd,
                            env=env, text=True, **kw)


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
    procs = [in_ns(lab["orch"], "-m", "nxtfleet", "-v", "up", str(path),
                   "--no-record", cwd=tmp_path, stdout=logs["orch"], stderr=subprocess.STDOUT)]
    for host in ("lab1", "lab2"):
        procs.append(in_ns(lab[host], "-m", "nxtfleet", "-v", "up", str(path),
                           "--host", host, cwd=tmp_path, stdout=logs[host],
                           stderr=subprocess.STDOUT))
    try:
        scenario = in_ns(lab["orch"], str(ROOT / "tests" / "lab_scenario.py"), str(path),
                         lab["orch"], lab["cut1"], lab["lab1"], cwd=tmp_path,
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
