"""The benchmarks run end to end and return sane rows (no speed is asserted, so only the
one whose synchronized moves need an unloaded machine runs alone)."""

from __future__ import annotations

import math

import pytest

from bench import deploy, footprint, latency, roundtrip

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)


def positive(value: object) -> bool:
    return isinstance(value, float) and math.isfinite(value) and value > 0


def test_roundtrip_rows() -> None:
    rows = roundtrip.main(["--n", "50", "--warmup", "5"])
    assert [r["link"] for r in rows] == ["in process (sim:)", "pty + pyserial (serial:)",
                                         "TCP nxt-server (tcp:)",
                                         "pyusb, simulated backend (usb:)"]
    for r in rows:
        assert r["n"] == 50
        assert positive(r["median_us"]) and positive(r["p99_us"])
        assert r["p99_us"] >= r["median_us"]


def test_latency_rows() -> None:
    rows = latency.main(["--n", "50", "--warmup", "5", "--seconds", "0.2", "--threads", "1", "2",
                         "--link", "sim", "--link", "tcp"])
    for link in ("sim:", "tcp:"):
        lat = {r["path"]: r for r in rows if r["kind"] == "latency" and r["link"] == link}
        assert set(lat) == {"direct", "bridge", "bridge, raw", "bridge, telemetry on"}
        assert lat["direct"]["n"] == 100  # the baseline is interleaved with both passes
        for path, r in lat.items():
            assert positive(r["median_us"]) and positive(r["p99_us"])
            assert r["p99_us"] >= r["median_us"]
            if path != "direct":
                assert r["n"] == 50
                assert math.isclose(r["overhead_median_us"],
                                    r["median_us"] - lat["direct"]["median_us"])
                assert math.isfinite(r["overhead_p99_us"]) and positive(r["ratio_median"])
                assert isinstance(r["target_met"], bool)
        rate = {r["path"]: r for r in rows if r["kind"] == "rate" and r["link"] == link}
        assert set(rate) == {"direct, 1 thread", "bridge, 1 thread", "bridge, 2 threads"}
        assert rate["direct, 1 thread"]["ratio"] == 1.0
        for r in rate.values():
            assert positive(r["cmds_per_s"]) and positive(r["ratio"])


def test_telemetry_rows() -> None:
    from bench import telemetry

    rows = telemetry.main(["--sizes", "2", "--seconds", "2", "--warmup", "1"])
    assert [(r["source"], r["bricks"]) for r in rows] == [("synthetic", 2), ("bridges", 2)]
    for r in rows:
        assert {"hz_per_port", "offered_per_s", "recorded_per_s", "dropped", "recorder_dropped",
                "cpu_core", "latency_median_ms", "latency_p99_ms", "target_met"} <= set(r)
        assert positive(r["offered_per_s"]) and positive(r["recorded_per_s"])
        assert r["entities"] == 2 * telemetry.PORTS  # every port of every brick in the file
        assert positive(r["cpu_core"]) and positive(r["latency_median_ms"])
        assert r["latency_p99_ms"] >= r["latency_median_ms"]
        assert r["target_met"] is None  # far below the target's load


@pytest.mark.quiet  # its moves must not miss their deadlines: no ordinary test meanwhile
@pytest.mark.timeout(300)
def test_lab_rows() -> None:
    from bench import lab

    rows = lab.main(["--n", "50", "--warmup", "5", "--opens", "2", "--trials", "2"])
    tls = [r for r in rows if r["kind"] != "skew"]
    assert [(r["kind"], r["setup"]) for r in tls] == [
        (kind, setup) for kind in ("round trip", "session open")
        for setup in (lab.PLAIN, lab.ACL, lab.TLS)]
    for r in tls:
        assert r["n"] == (50 if r["kind"] == "round trip" else 2)
        assert positive(r["median"]) and positive(r["p99"]) and r["p99"] >= r["median"]
        assert positive(r["ratio_median"]) and math.isfinite(r["overhead_median"])
    skew = [r for r in rows if r["kind"] == "skew"]
    if "skipped" in skew[0]:  # no network namespaces here (not root, no ip, …)
        assert len(skew) == 1 and skew[0]["skipped"]
        return
    assert skew[0]["network"] == "veth, no delay"
    for r in skew:
        if "skipped" in r:  # the netem pass, where tc netem does not work
            assert r["network"] and r["skipped"]
            continue
        assert r["trials"] == 2
        for key in ("sync_median_ms", "sync_max_ms", "serial_median_ms", "serial_max_ms"):
            assert positive(r[key])
        assert r["sync_max_ms"] >= r["sync_median_ms"]
        assert r["serial_max_ms"] >= r["serial_median_ms"]
        assert r["reported_median_ms"] is not None and r["reported_median_ms"] >= 0


def test_footprint_rows() -> None:
    rows = footprint.main(["--n", "2", "--settle", "1"])
    memory = [r for r in rows if r["kind"] == "memory"]
    assert [r["process"].split(" ")[:2] for r in memory] == [
        ["bare", "Python"], ["bare", "Zenoh"], ["nxtfleet", "bridge,"], ["the", "same"]]
    assert all(positive(r["rss_mb"]) and r["peak_mb"] >= r["rss_mb"] for r in memory)
    assert memory[1]["vs_bare_zenoh"] == 1.0 and memory[2]["samples"] > 0  # it published
    assert memory[3]["rss_mb"] > memory[2]["rss_mb"]  # the orchestrator's stack costs memory
    assert isinstance(memory[2]["target_met"], bool)
    start = [r for r in rows if r["kind"] == "start"]
    assert [r["command"] for r in start[:2]] == ["python -c pass", "python -m nxtfleet --help"]
    assert all(positive(r["ms"]) for r in start) and start[0]["vs_bare_python"] == 1.0
    assert all(isinstance(r["target_met"], bool) for r in start[1:])


def test_deploy_rows() -> None:
    rows = deploy.main(["--size", "2000", "--trials", "1", "--profiles", "none,usb",
                        "--bricks", "2"])
    assert [r.get("profile") for r in rows[:2]] == ["none", "usb"]
    for r in rows[:2]:
        assert positive(r["nxtfleet_s"]) and positive(r["skip_s"])
        assert "nxt_push_s" not in r or isinstance(r["nxt_push_s"], float)
    assert rows[2]["bricks"] == 2 and positive(rows[2]["parallel_s"])
    assert positive(rows[2]["serial_s"])
