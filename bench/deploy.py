"""Program deployment: one upload per link profile against nxt-python's nxt-push, and a
fleet-wide push against pushing to the bricks one after another.

1. Per latency profile (none, usb, bluetooth), one ``nxtfleet sim --pty`` process and, on
   the same pty, in turn: nxt-python's ``nxt-push`` (unmodified; its process start and
   brick search timed apart with a 1-byte file and subtracted), and a bridge on
   ``serial:PTY`` with ``RemoteBrick.upload`` through Zenoh (skip check, delete, OPEN
   WRITE, 125-byte WRITEs, CLOSE, FIND to verify). Both delete and write the same
   30 KB file; the figure is the median of the trials.
2. ``Fleet.push`` of a 30 KB file to N simulated bricks (one bridge each, ``sim:``
   links of one profile) at once, against ``Fleet.push`` to each in turn.

    python -m bench.deploy [--size 30000] [--trials 3] [--bricks 8] [--fleet-profile usb]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import zenoh

from nxtfleet.orchestrator.fleet import Fleet

from .harness import Child, child_env, client_config, free_port

QUIET = ("--motor-rate", "0", "--sensor-rate", "0", "--battery-rate", "0", "--link-rate", "0",
         "--drain-rate", "0")
PROFILES = ("none", "usb", "bluetooth")


def program(path: Path, size: int) -> Path:
    path.write_bytes(bytes((i * 31 + 7) % 256 for i in range(size)))
    return path


def nxt_push(exe: str, pty: str, name: str, path: Path) -> float:
    """Seconds one unmodified nxt-push process takes for ``path``."""
    t0 = time.perf_counter()
    subprocess.run([exe, "--backend", "devfile", "--filename", pty, "--name", name,
                    "--config-filename", os.devnull, str(path)], check=True,
                   capture_output=True, cwd=path.parent, env=child_env(), timeout=300)
    return time.perf_counter() - t0


def per_profile(profile: str, size: int, trials: int, tmp: Path) -> dict[str, object]:
    name, pty = f"dp{profile}", str(tmp / f"{profile}.pty")
    big, tiny = program(tmp / "bench.rxe", size), program(tmp / "tiny.rxe", 1)
    row: dict[str, object] = {"profile": profile, "size": size}
    with Child("sim", "--name", name, "--pty", pty, "--profile", profile) as sim:
        sim.expect("sim ")
        exe = shutil.which("nxt-push")
        if exe is not None:  # its start-up and brick search, timed with a 1-byte file
            nxt_push(exe, pty, name, tiny)  # warm-up: the first run loads everything cold
            fixed = statistics.median(nxt_push(exe, pty, name, tiny) for _ in range(trials))
            whole = statistics.median(nxt_push(exe, pty, name, big) for _ in range(trials))
            row.update(nxt_push_s=whole - fixed, nxt_push_fixed_s=fixed)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        with Child("bridge", "--brick", name, "--link", f"serial:{pty}", "-l", endpoint,
                   *QUIET) as bridge:
            bridge.expect("bridge ")
            with zenoh.open(client_config(endpoint)) as session:
                fleet = Fleet(session, name="bench")
                if fleet.wait_alive([name], timeout=30):
                    raise SystemExit(f"bench.deploy: {name} did not come up")
                brick, data, times = fleet[name], big.read_bytes(), []
                for _ in range(trials):
                    brick.delete("bench.rxe")
                    t0 = time.perf_counter()
                    result = brick.upload(data, "bench.rxe")
                    times.append(time.perf_counter() - t0)
                    assert result["result"] == "uploaded", result
                t0 = time.perf_counter()
                assert brick.upload(data, "bench.rxe")["result"] == "skipped"
                row.update(nxtfleet_s=statistics.median(times),
                           skip_s=time.perf_counter() - t0)
                fleet.close()
    return row


def fleet_push(n: int, profile: str, size: int, tmp: Path) -> dict[str, object]:
    names = [f"fp{i}" for i in range(n)]
    path = tmp / "fleet.yaml"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    path.write_text(json.dumps({"name": "bench-deploy", "zenoh": {"listen": [endpoint]},
                                "bricks": [{"name": b, "link": f"sim:{b}?profile={profile}",
                                            "rates": {"motor": 0, "sensor": 0, "battery": 0,
                                                      "drain": 0, "link": 0}}
                                           for b in names]}))
    prog = program(tmp / "fleet.rxe", size)
    with Child("up", str(path)) as up:
        up.expect("fleet ")
        with Fleet.connect(path, name="bench") as fleet:
            if fleet.wait_alive(timeout=60):
                raise SystemExit("bench.deploy: the fleet did not come up")
            t0 = time.perf_counter()
            rows = fleet.push(prog)
            parallel = time.perf_counter() - t0
            assert all(r.result == "uploaded" for r in rows), rows
            for b in names:
                fleet[b].delete(prog.name)
            t0 = time.perf_counter()
            for b in names:
                rows = fleet.push(prog, [b])
                assert rows[0].result == "uploaded", rows
            serial = time.perf_counter() - t0
    return {"bricks": n, "profile": profile, "size": size, "parallel_s": parallel,
            "serial_s": serial}


def main(argv: list[str] | None = None) -> list[dict[str, object]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=30_000, help="bytes of the program")
    parser.add_argument("--trials", type=int, default=3, help="uploads per profile and tool")
    parser.add_argument("--profiles", default=",".join(PROFILES))
    parser.add_argument("--bricks", type=int, default=8, help="bricks of the fleet-wide push")
    parser.add_argument("--fleet-profile", default="usb", choices=PROFILES)
    args = parser.parse_args(argv)
    rows: list[dict[str, object]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for profile in args.profiles.split(","):
            rows.append(per_profile(profile, args.size, args.trials, Path(tmp)))
        if args.bricks:
            rows.append(fleet_push(args.bricks, args.fleet_profile, args.size, Path(tmp)))
    print(f"upload of a {args.size}-byte program over a pty (Bluetooth framing), median of "
          f"{args.trials}")
    print(f"{'profile':>9s} {'nxtfleet (bridge)':>18s} {'nxt-push':>10s} "
          f"{'(+ its start-up)':>17s} {'skip, same content':>19s}")
    for r in rows:
        if "profile" in r and "bricks" not in r:
            push = f"{r['nxt_push_s']:8.2f} s" if "nxt_push_s" in r else "     n/a"
            fixed = f"{r['nxt_push_fixed_s']:14.2f} s" if "nxt_push_fixed_s" in r else ""
            print(f"{r['profile']:>9s} {r['nxtfleet_s']:16.2f} s {push} {fixed:>17s} "
                  f"{r['skip_s']:17.3f} s")
    for r in rows:
        if "bricks" in r:
            print(f"push to {r['bricks']} bricks ({r['profile']} profile, {r['size']} bytes): "
                  f"at once {r['parallel_s']:.2f} s, one after another {r['serial_s']:.2f} s, "
                  f"{r['serial_s'] / r['parallel_s']:.1f}x")
    return rows


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        main()
