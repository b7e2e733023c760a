"""The multi-host scenario of test_lab_hosts.py, run inside the orchestrator's namespace.

    lab_scenario.py FLEET ORCH_NS CUT_VETH LAB1_NS     # prints one JSON line of findings
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import zenoh

from nxtfleet.bridge.contract import keys
from nxtfleet.orchestrator.fleet import Fleet
from nxtfleet.orchestrator.supervisor import host_socket

WRITER = """
import sys, time
from nxtfleet.orchestrator.fleet import Fleet
with Fleet.connect(sys.argv[1], endpoints=[sys.argv[2]], name="lab1-writer", reach=30) as f:
    f.wait_alive(["arm"], timeout=30)
    for i in range(3):
        f.send("arm", 0, f"p{i}")
        time.sleep(0.3)  # echo copies it, the drain takes it: into the publisher's cache
"""


def until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def main(path: str, cut: str, lab1_ns: str) -> dict:
    out: dict = {}
    with Fleet.connect(path, name="scenario", timeout=10, reach=30) as fleet:
        name = fleet.config.name
        assert fleet.wait_alive(timeout=120) == set(), fleet.roster()
        assert until(lambda: any(r.ok is not None for r in fleet.session.liveliness().get(
            keys.fleet(name), timeout=1.0)), 60), "the fleet never came up"
        result = fleet.move(["arm.A=360@75", "base.B=-180@50"])
        out["move"] = {"ok": result.ok, "skew_ms": result.skew_ms, "error": result.error}

        got: list[str] = []
        lock = threading.Lock()

        def on_message(sample: zenoh.Sample) -> None:
            with lock:
                got.append(sample.payload.to_string())

        sub = fleet.session.declare_subscriber("nxt/base/mailbox/10", on_message)
        sent = [f"r{i}" for i in range(20)]
        for i, text in enumerate(sent):
            assert until(lambda i=i: len(got) > i - 4, 30), got
            fleet.send("arm", 0, text)
        until(lambda: len(got) >= len(sent), 30)
        out["sent"], out["relayed"] = sent, list(got)

        fleet["arm"].motor("A").run(40)  # a motion under this script's dead-man token
        subprocess.run(["ip", "link", "set", cut, "down"], check=True)
        t0 = time.monotonic()
        gone = until(lambda: "arm" not in fleet.alive(), 30)
        part = {"arm_gone": gone, "noticed_s": round(time.monotonic() - t0, 2)}
        result = fleet.move(["arm.A=90@50", "base.B=90@50"])
        part.update(move_ok=result.ok, move_error=result.error)
        part["base_still_moves"] = fleet.move(["base.B=90@50"]).ok
        writer = subprocess.run(["ip", "netns", "exec", lab1_ns, sys.executable, "-c", WRITER,
                                 path, host_socket(name, "lab1")], capture_output=True,
                                text=True, timeout=60)
        part["writer"] = writer.returncode, writer.stderr[-500:]
        out["partition"] = part

        subprocess.run(["ip", "link", "set", cut, "up"], check=True)
        t0 = time.monotonic()
        heal = {"arm_back": fleet.wait_alive(["arm"], timeout=60) == set(),
                "back_after_s": round(time.monotonic() - t0, 2)}
        heal["arm_power"] = fleet["arm"].get_output_state(port="A")["power"]
        partition_msgs = ["p0", "p1", "p2"]
        until(lambda: sum(m.startswith("p") for m in got) >= 3, 30)
        time.sleep(1.0)  # a duplicate would arrive by now
        heal["during_partition"] = partition_msgs
        heal["recovered"] = [m for m in got if m.startswith("p")]
        result = fleet.move(["arm.A=90@50", "base.B=90@50"])
        heal.update(move_ok=result.ok, move_error=result.error)
        out["heal"] = heal
        sub.undeclare()
    return out


if __name__ == "__main__":
    path, _orch_ns, cut, lab1_ns = sys.argv[1:5]
    print(json.dumps(main(path, cut, lab1_ns)), flush=True)
