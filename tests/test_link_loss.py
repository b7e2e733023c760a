"""Link loss and return: the simulated brick's process is killed, then started again.

The bridge (a real process) talks to `nxtfleet sim` over a pty symlink. While the
brick is gone, ``@alive/brick`` is withdrawn, queries fail fast with
``link_down`` and nothing hangs; when it is back the token returns, the sensor
modes are re-applied and telemetry flows again.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import zenoh
from helpers import call, client_config, start_bridge, start_sim


def info(s: zenoh.Session) -> dict:
    return json.loads(next(iter(s.get("nxt/lossy/info", timeout=5))).ok.payload.to_bytes())


def test_link_lost_and_back(tmp_path: Path) -> None:
    link = str(tmp_path / "brick.pty")
    sim = start_sim("lossy", "--pty", link)
    bridge = start_bridge("lossy", f"serial:{link}", "--motor-rate", "20", "--sensor-rate", "0",
                          "--battery-rate", "0")
    try:
        with zenoh.open(client_config(bridge.endpoint)) as s:
            alive = s.liveliness().declare_subscriber("nxt/lossy/@alive/brick",
                                                      zenoh.handlers.FifoChannel(16),
                                                      history=True)
            lost_events = s.declare_subscriber("nxt/lossy/event/link_lost",
                                               zenoh.handlers.FifoChannel(16))
            up_events = s.declare_subscriber("nxt/lossy/event/link_up",
                                             zenoh.handlers.FifoChannel(16))
            motors = s.declare_subscriber("nxt/lossy/state/motor/A",
                                          zenoh.handlers.RingChannel(1))
            assert alive.recv().kind == zenoh.SampleKind.PUT
            ok, out = call(s, "lossy", "set_input_mode", {"port": "S1", "sensor_type": "SWITCH",
                                                          "sensor_mode": "BOOLEANMODE",
                                                          "reply": True})
            assert ok, out
            motors.recv()

            sim.proc.kill()  # the brick vanishes: cable pulled
            sim.proc.wait()
            assert alive.recv().kind == zenoh.SampleKind.DELETE
            lost = json.loads(lost_events.recv().payload.to_bytes())
            assert "error" in lost
            t0 = time.monotonic()
            ok, out = call(s, "lossy", "get_battery_level", {})
            assert not ok and json.loads(out)["error"] == "link_down"
            assert time.monotonic() - t0 < 5  # failed fast, not at the query timeout
            ok, out = call(s, "lossy", "sync", {"t_start_ns": time.time_ns() + 10**9,
                                                "commands": [{"command": "keep_alive"}]})
            assert not ok and json.loads(out)["error"] == "link_down"
            assert info(s)["alive"] is False

            sim = start_sim("lossy", "--pty", link)  # plugged back in (a fresh brick)
            assert alive.recv().kind == zenoh.SampleKind.PUT
            up = json.loads(up_events.recv().payload.to_bytes())
            while up["t_ns"] < lost["t_ns"]:  # the first link_up may still be queued
                up = json.loads(up_events.recv().payload.to_bytes())
            assert up["link"] == f"serial:{link}"
            ok, out = call(s, "lossy", "get_input_values", {"port": "S1"})
            assert ok and json.loads(out)["sensor_type"] == 1  # SWITCH re-applied
            while motors.try_recv() is not None:
                pass
            sample = motors.recv()  # telemetry resumed
            assert json.loads(sample.payload.to_bytes())["t_ns"] > lost["t_ns"]
            stats = info(s)["link_stats"]
            assert stats["reconnects"] >= 1 and stats["errors"] >= 1
        assert bridge.stop() == 0
    finally:
        bridge.stop()
        sim.stop()
