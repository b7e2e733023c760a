"""Telemetry to Rerun: the default fleet recorded, read back with rerun.chunk.RrdReader."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from helpers import ROOT, client_config, free_port, nxtfleet, wait_for
from rerun.chunk import RrdReader

from nxtfleet.orchestrator.recorder import Recorder

pytestmark = pytest.mark.long  # tens of seconds: handed out first (tests/conftest.py)


def read(path: Path) -> dict[str, list[tuple[int, object]]]:
    """{entity: [(wall_time ns, value)]} in time order (a compacted file's chunks are in
    Rerun's order), for every temporal row."""
    rows: dict[str, list[tuple[int, object]]] = defaultdict(list)
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        if "wall_time" not in rb.schema.names:
            continue
        times = rb.column("wall_time").to_numpy().astype("datetime64[ns]").astype(np.int64)
        name = next(n for n in rb.schema.names
                    if n.endswith((":scalars", ":text", ":state", ":buffer")))
        for t, v in zip(times, rb.column(name).to_pylist(), strict=True):
            rows[str(chunk.entity_path)].append((int(t), v[0] if isinstance(v, list) else v))
    return defaultdict(list, {e: sorted(r, key=lambda row: row[0]) for e, r in rows.items()})


def fleet_file(tmp_path: Path, record: Path, **changes) -> Path:
    data = yaml.safe_load((ROOT / "fleet.yaml").read_text())
    data["zenoh"] = {"listen": [f"tcp/127.0.0.1:{free_port()}"]}
    data["telemetry"] = {"record": str(record)}
    data.update(changes)
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    tmp = tmp_path_factory.mktemp("rec")
    record = tmp / "run.rrd"
    proc = nxtfleet("up", "--once", str(fleet_file(tmp, record)))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, out + err
    return record, out


def test_up_says_where_the_recording_went(recording) -> None:
    record, out = recording
    assert f"recording: {record}" in out and f"nxtfleet view {record}" in out


def test_the_recording_verifies_and_has_every_brick_and_port(recording) -> None:
    record, _ = recording
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(record)],
                            capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr
    rows = read(record)
    config = yaml.safe_load((ROOT / "fleet.yaml").read_text())
    for brick in config["bricks"]:
        b = brick["name"]
        for port in brick["motors"]:
            assert rows[f"/bricks/{b}/tacho/{port}"] and rows[f"/bricks/{b}/power/{port}"]
            assert rows[f"/bricks/{b}/run_state/{port}"]
        for port in brick["sensors"]:
            assert rows[f"/bricks/{b}/sensor/{port[1:]}"], (b, port)
        assert rows[f"/bricks/{b}/battery"] and rows[f"/bricks/{b}/link/rtt"]
        if brick["sensors"].get("S4") == "ultrasonic":  # read over I2C by the bridge
            assert {v for _, v in rows[f"/bricks/{b}/sensor/4/distance"]} == {255.0}
        assert any("link_up" in str(text) for _, text in rows[f"/bricks/{b}/events"])
        assert not rows.get(f"/bricks/{b}/tacho/{'C' if 'C' not in brick['motors'] else 'A'}")


def test_sample_counts_follow_the_rates_and_each_sample_is_there_once(recording) -> None:
    record, _ = recording
    rows = read(record)
    tacho = rows["/bricks/arm/tacho/A"]
    times = [t for t, _ in tacho]
    assert len(set(times)) == len(times)  # compacted: no row twice
    span = (times[-1] - times[0]) / 1e9
    expected = 10 * span  # motor rate 10 Hz (the fleet file's default)
    assert 0.5 * expected <= len(times) - 1 <= 1.2 * expected, (len(times), span)
    # the move ran the shoulder 360 degrees forward and back
    assert max(v for _, v in tacho) >= 360


def test_moves_skew_and_relayed_messages_are_recorded(recording) -> None:
    record, _ = recording
    rows = read(record)
    skews = rows["/fleet/skew_ms"]
    assert len(skews) == 2 and all(v >= 0 for _, v in skews)  # the choreography's two moves
    assert len(rows["/fleet/move_s"]) == 2
    assert [v for _, v in rows["/bricks/arm/mailbox/10"]] == ["hello"]  # arm's echo
    assert [v for _, v in rows["/bricks/base/mailbox/10"]] == ["hello"]  # relayed, echoed


def lcd(lines: dict[int, str]) -> list[int]:
    """The 64 x 100 grey image (dark 0 on light 255, top row first) of text in the
    firmware's font, from column 0 of the given text lines (0 on top)."""
    from nxtfleet.bridge.sim.vm.font import GLYPHS, WIDTH
    image = np.full((64, 100), 255, dtype=np.uint8)
    for band, text in lines.items():
        for i, ch in enumerate(text):
            for col in range(WIDTH):
                bits = GLYPHS[(ord(ch) - 0x20) * WIDTH + col]
                for r in range(8):
                    if bits >> r & 1:
                        image[8 * band + r, i * WIDTH + col] = 0
    return image.reshape(-1).tolist()


def test_each_brick_screen_is_in_the_recording(recording) -> None:
    """The fleet file reads arm's and base's LCD once a second: each is a 100 x 64 image,
    last showing what echo.rxe drew (its name, and the one message it echoed)."""
    record, _ = recording
    rows = read(record)
    for brick in ("arm", "base"):
        screens = rows[f"/bricks/{brick}/display"]
        assert len(screens) >= 2
        assert screens[-1][1] == lcd({0: "echo.rxe", 2: "1"})
    assert "/bricks/scout/display" not in rows  # its rate is the default: off
    formats = [chunk.to_record_batch().column("Image:format").to_pylist()[0][0]
               for chunk in RrdReader(str(record)).stream()
               if chunk.is_static and str(chunk.entity_path) == "/bricks/arm/display"]
    assert formats and formats[0]["width"] == 100 and formats[0]["height"] == 64


@contextlib.contextmanager
def recorder_and_publishers(record: Path, *keys: str, bricks: tuple[str, ...] = ("x1",),
                            **options) -> Iterator[tuple[Recorder, list[zenoh.Publisher]]]:
    """A Recorder of ``bricks`` in its own session, and publishers on ``keys`` in another,
    each reached by the recorder's subscriptions (their matching status, not a sleep)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = client_config(endpoint)
    config.insert_json5("connect/endpoints", "[]")
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with zenoh.open(config) as s, zenoh.open(client_config(endpoint)) as other:
        recorder = Recorder(s, "t", list(bricks), record, period=0.05, **options)
        recorder.start()
        try:
            publishers = [other.declare_publisher(k) for k in keys]
            wait_for(lambda: all(p.matching_status.matching for p in publishers))
            yield recorder, publishers
        finally:
            recorder.stop()


def test_times_come_from_the_bridge_not_from_arrival(tmp_path: Path) -> None:
    record = tmp_path / "t.rrd"
    with recorder_and_publishers(record, "nxt/x1/state/battery") as (recorder, [publisher]):
        t0 = time.time_ns() - 3600 * 10**9  # an hour ago: nothing like the receive time
        for i in range(5):
            publisher.put(json.dumps({"millivolts": 9000 - i, "t_ns": t0 + i}))
        publisher.put(b"{not json")  # counted, not fatal
        wait_for(lambda: recorder.stats.logged >= 5 and recorder.stats.dropped >= 1)
    rows = read(record)["/bricks/x1/battery"]
    assert rows == [(t0 + i, 9000.0 - i) for i in range(5)]


def test_the_recording_is_as_small_as_rerun_compacts_it(recording, tmp_path: Path) -> None:
    """Rerun's own optimizer is the oracle: compacting the recording again gains next to
    nothing (the file as the recorder writes it is 5-12x that: README, Recordings)."""
    record, _ = recording
    again = tmp_path / "again.rrd"
    done = subprocess.run([sys.executable, "-m", "rerun", "rrd", "optimize", str(record),
                           "-o", str(again)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    size, best = record.stat().st_size, again.stat().st_size
    print(f"{size} bytes, {best} compacted again")
    assert size <= 1.5 * best, (size, best)
    assert read(again) == read(record)  # and nothing was lost on the way
    assert not list(record.parent.glob("*.compacting.rrd"))


def recorder_fed(record: Path, seconds: float,
                 **options) -> tuple[Recorder, dict[str, list[int]]]:
    """A Recorder on ``record`` fed motor samples of bricks x1 and x2 at 50 Hz for
    ``seconds``, then stopped; the sample times published per brick."""
    sent: dict[str, list[int]] = defaultdict(list)
    bricks = ("x1", "x2")
    with recorder_and_publishers(record, *(f"nxt/{b}/state/motor/A" for b in bricks),
                                 bricks=bricks, **options) as (recorder, publishers):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for brick, publisher in zip(bricks, publishers, strict=True):
                t = time.time_ns()
                publisher.put(json.dumps(
                    {"tacho_count": len(sent[brick]), "power": 50, "run_state": 32, "t_ns": t}))
                sent[brick].append(t)
            time.sleep(0.02)  # 50 Hz
        wait_for(lambda: recorder.stats.logged >= sum(map(len, sent.values())))
    return recorder, sent


def test_rotated_and_filtered_files_hold_every_sample_once(tmp_path: Path) -> None:
    """Rotated every 0.6 s, x1's tacho only: the files follow one another, each whole
    (rerun rrd verify) and compacted, and together hold each of x1's samples once and
    nothing of x2 or of the power entity."""
    from nxtfleet.orchestrator.recording import Rotation
    recorder, sent = recorder_fed(
        tmp_path / "rot.rrd", 2.5, rotation=Rotation(max_seconds=0.6),
        include=("bricks/x1/**",), exclude=("bricks/*/power/*",))
    files = sorted(tmp_path.glob("rot-*.rrd"))
    assert [f.name for f in files] == [f"rot-{i:03d}.rrd" for i in range(1, len(files) + 1)]
    assert len(files) >= 3 and recorder.files is not None and recorder.files.paths == files
    times: list[int] = []
    for f in files:
        verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(f)],
                                capture_output=True, text=True, timeout=60)
        assert verify.returncode == 0, verify.stderr
        rows = read(f)
        # the run state is recorded when it changes: once, in the first file
        assert set(rows) == {"/bricks/x1/tacho/A"} | (
            {"/bricks/x1/run_state/A"} if f == files[0] else set()), set(rows)
        times += [t for t, _ in rows["/bricks/x1/tacho/A"]]
    assert sorted(times) == sent["x1"]  # every sample, once, across the files
    assert not list(tmp_path.glob("*.compacting.rrd"))


def test_rotation_keeps_the_newest_files(tmp_path: Path) -> None:
    from nxtfleet.orchestrator.recording import Rotation
    recorder, _ = recorder_fed(tmp_path / "k.rrd", 2.0,
                               rotation=Rotation(max_bytes=4096, keep=2))
    assert recorder.files is not None
    names = sorted(f.name for f in tmp_path.glob("k-*.rrd"))
    last = int(recorder.files.path.stem.split("-")[1])
    assert last >= 4, names  # rotated a few times
    assert names == [f"k-{last - 1:03d}.rrd", f"k-{last:03d}.rrd"]


def test_a_compaction_that_fails_leaves_the_file_as_written(tmp_path: Path,
                                                            caplog) -> None:
    record = tmp_path / "c.rrd"
    (tmp_path / "c.compacting.rrd").mkdir()  # where the compacted copy would go
    with caplog.at_level("WARNING", logger="nxtfleet.orchestrator.recording"):
        _, sent = recorder_fed(record, 0.5)
    assert [t for t, _ in read(record)["/bricks/x2/tacho/A"]] == sent["x2"]
    assert f"{record} left as written (compaction:" in caplog.text


def test_binary_mailbox_messages_are_recorded_as_hex(tmp_path: Path) -> None:
    record = tmp_path / "box.rrd"
    with recorder_and_publishers(record, "nxt/x1/mailbox/10") as (recorder, [publisher]):
        for i, message in enumerate([b"\x00\xffA", "héllo".encode(), b"a\x01b"]):
            publisher.put(message, attachment=json.dumps({"seq": i + 1,
                                                          "t_ns": time.time_ns()}))
        wait_for(lambda: recorder.stats.logged >= 3)
    texts = [v for _, v in read(record)["/bricks/x1/mailbox/10"]]
    assert texts == ["hex 00 ff 41", "héllo", "hex 61 01 62"]  # not mojibake


def test_a_killed_recorder_leaves_a_readable_file(tmp_path: Path) -> None:
    record = tmp_path / "killed.rrd"
    path = fleet_file(tmp_path, record, choreography=[], relays=[])
    endpoint = yaml.safe_load(path.read_text())["zenoh"]["listen"][0]
    proc = nxtfleet("up", str(path))
    seen: list[int] = []
    try:
        with zenoh.open(client_config(endpoint)) as s:
            sub = s.declare_subscriber("nxt/arm/state/motor/A",
                                       lambda x: seen.append(json.loads(x.payload.to_bytes())
                                                             ["t_ns"]))
            wait_for(lambda: len(seen) >= 30, timeout=60)
            os.kill(proc.pid, signal.SIGKILL)
            killed = time.time_ns()
            sub.undeclare()
    finally:
        proc.kill()
        proc.communicate()
    rows = read(record)  # no footer: the stream still reads
    recorded = {t for t, _ in rows["/bricks/arm/tacho/A"]}
    batch = int(0.5e9) + int(0.3e9)  # the recorder's period, plus delivery
    older = [t for t in seen if t < killed - batch]
    assert older and set(older) <= recorded  # at most the last batch is lost


def test_serve_binds_the_live_endpoint_to_loopback(tmp_path: Path) -> None:
    import socket

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = client_config(endpoint)
    config.insert_json5("connect/endpoints", "[]")
    port = free_port()
    with zenoh.open(config) as s:
        recorder = Recorder(s, "live", ["x1"], tmp_path / "live.rrd", serve=("127.0.0.1", port))
        recorder.start()
        try:
            assert recorder.grpc_url is not None and str(port) in recorder.grpc_url
            with socket.create_connection(("127.0.0.1", port), timeout=5):
                pass  # a viewer can connect on loopback
            lan = [a for a in socket.gethostbyname_ex(socket.gethostname())[2]
                   if not a.startswith("127.")]
            for address in lan:  # and nowhere else
                with pytest.raises(OSError), socket.create_connection((address, port), 2):
                    pass
        finally:
            recorder.stop()


def test_view_says_when_there_is_no_such_recording(tmp_path: Path) -> None:
    proc = nxtfleet("view", str(tmp_path / "missing.rrd"))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "no such recording" in err


# --- a full disk ------------------------------------------------------------------------------


@pytest.fixture
def full_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 256 KiB file system (tmpfs): the default fleet's recording fills it within
    the first seconds of a run. Needs root (CAP_SYS_ADMIN); skipped otherwise (the
    /dev/full test below covers the recorder without it)."""
    mount = tmp_path / "full"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_full_disk_is_reported_and_the_fleet_runs_on(tmp_path: Path, full_disk: Path) -> None:
    """Every step still succeeds; the failing file is reported when it fails and in the
    summary (samples kept, up to when); the run exits 1 at its end, without a traceback."""
    record = full_disk / "run.rrd"
    proc = nxtfleet("up", "--once", str(fleet_file(tmp_path, record)))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, out + err
    assert "Traceback" not in err and "6 of 6 steps succeeded" in out, out + err
    failed = re.search(rf"recording: cannot write {record}: No space left on device at "
                       r"\d\d:\d\d:\d\d; the fleet and its telemetry go on; the file keeps "
                       r"(\d+) samples, up to (\d\d:\d\d:\d\d\.\d{3})", out)
    summary = re.search(rf"recording FAILED: cannot write {record}: No space left on device "
                        rf"at .*; {record} keeps (\d+) samples, up to (\S+) \((\d+) samples "
                        r"received in all", out)
    assert failed and summary, out
    assert out.index(failed.group(0)) < out.index(summary.group(0))  # said when it happened
    kept, until, received = int(summary.group(1)), summary.group(2), int(summary.group(3))
    assert (kept, until) == (int(failed.group(1)), failed.group(2))
    assert 0 < kept < received  # the fleet was recorded until the disk was full, then ran on
    rows = read(record)  # the whole batches written before: a readable file
    latest = max(t for entity in rows.values() for t, _ in entity)
    assert time.strftime("%H:%M:%S", time.localtime(latest / 1e9)) + \
        f".{latest // 10**6 % 1000:03d}" == until


def test_the_recorder_goes_on_when_its_file_cannot_be_written(tmp_path: Path) -> None:
    """/dev/full, the kernel's always-full device: every write fails with ENOSPC, as on a
    full disk. Reported once; the recorder keeps taking samples (for its live sinks)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = client_config(endpoint)
    config.insert_json5("connect/endpoints", "[]")
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    errors: list[str] = []
    with zenoh.open(config) as s, zenoh.open(client_config(endpoint)) as publisher:
        recorder = Recorder(s, "t", ["x1"], Path("/dev/full"), period=0.05,
                            on_file_error=errors.append)
        recorder.start()
        time.sleep(0.5)  # the subscriptions reach the publisher

        def publish(n: int) -> None:
            for i in range(n):
                publisher.put("nxt/x1/state/battery", json.dumps({"millivolts": 9000 - i,
                                                                 "t_ns": time.time_ns()}))

        publish(5)
        wait_for(lambda: errors)
        logged = recorder.stats.logged
        publish(5)
        wait_for(lambda: recorder.stats.logged >= logged + 5)
        recorder.stop()  # no exception
    assert len(errors) == 1 and "cannot write /dev/full: No space left on device" in errors[0]
    assert recorder.file_error is not None and recorder.file_samples == 0
