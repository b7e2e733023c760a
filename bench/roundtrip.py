"""Round trip of one direct command over each simulated link, side by side in one run.

Every link talks to the same kind of simulated brick with the latency profile
off, so the figures are the cost of the host-side path itself: in process,
a pty with Bluetooth framing (pyserial), TCP (nxt-server protocol) and pyusb
through the simulated USB backend. This is the baseline the bridge's
overhead is measured against.

    python -m bench.roundtrip [--n 2000] [--command get_battery_level]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from nxtfleet.bridge.link import Link, open_link
from nxtfleet.bridge.protocol import encode_request
from nxtfleet.bridge.sim.endpoints import PtyEndpoint, TcpEndpoint
from nxtfleet.bridge.sim.registry import wire_for
from nxtfleet.bridge.sim.usb_backend import SimUsbBackend


def percentile(values: list[float], p: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(p / 100 * (len(ordered) - 1)))]


def measure(link: Link, telegram: bytes, n: int, warmup: int) -> list[float]:
    samples = []
    for i in range(warmup + n):
        t0 = time.perf_counter()
        link.transact(telegram)
        if i >= warmup:
            samples.append((time.perf_counter() - t0) * 1e6)
    return samples


def links(tmp: Path) -> list[tuple[str, Callable[[], Link], Callable[[], None]]]:
    """(label, open, cleanup) for each link kind, each with its own brick."""
    pty = PtyEndpoint(wire_for("bench-pty"), str(tmp / "pty")).start()
    tcp = TcpEndpoint(wire_for("bench-tcp"), port=0).start()
    usb = SimUsbBackend([wire_for("bench-usb")])
    return [
        ("in process (sim:)", lambda: open_link("sim:bench-sim"), lambda: None),
        ("pty + pyserial (serial:)", lambda: open_link(f"serial:{tmp / 'pty'}"), pty.close),
        ("TCP nxt-server (tcp:)", lambda: open_link(f"tcp:127.0.0.1:{tcp.port}"), tcp.close),
        ("pyusb, simulated backend (usb:)", lambda: open_link("usb", backend=usb),
         lambda: None),
    ]


def main(argv: list[str] | None = None) -> list[dict[str, float | str]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2000, help="round trips per link")
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--command", default="get_battery_level",
                        help="a direct command without request fields")
    args = parser.parse_args(argv)
    telegram = encode_request(args.command, reply=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, opener, cleanup in links(Path(tmp)):
            with opener() as link:
                us = measure(link, telegram, args.n, args.warmup)
            cleanup()
            rows.append({"link": label, "median_us": statistics.median(us),
                         "p99_us": percentile(us, 99), "n": len(us)})
    print(f"round trip of {args.command} (0x{telegram[1]:02X}), latency profile off, "
          f"n={args.n} per link")
    print(f"{'link':34s} {'median':>10s} {'p99':>10s}")
    for r in rows:
        print(f"{r['link']:34s} {r['median_us']:8.1f}us {r['p99_us']:8.1f}us")
    return rows


if __name__ == "__main__":
    main()
