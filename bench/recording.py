"""The size of a recording: as the recorder writes it, as it is once closed (compacted by
orchestrator/recording.py), and Rerun's own compaction of that (``rerun rrd optimize``).

``nxtfleet up`` on the default fleet.yaml (three simulated bricks, their telemetry at the
file's rates; no choreography or relays, so it runs for ``--seconds``, then Ctrl-C) with
its recording in a temp dir. The recorder logs the closed file's compaction (``-v``:
bytes as written and after); the chunks are counted with rerun.chunk.RrdReader, and the
closed file is compacted once more by Rerun for the oracle. Also reported: how long
``up`` took from Ctrl-C to its exit (the compaction is part of it).

    python -m bench.recording [--seconds 156]
"""

from __future__ import annotations

import argparse
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml
from rerun.chunk import RrdReader

from .harness import ROOT, Child, free_port

COMPACTED = re.compile(r"recording: (\S+) compacted, (\d+) -> (\d+) bytes")


def chunks(path: Path) -> int:
    return sum(1 for _ in RrdReader(str(path)).stream())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=156.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        record = Path(tmp) / "run.rrd"
        fleet = yaml.safe_load((ROOT / "fleet.yaml").read_text())
        fleet.update(zenoh={"listen": [f"tcp/127.0.0.1:{free_port()}"]}, relays=[],
                     choreography=[], telemetry={"record": str(record)})
        path = Path(tmp) / "fleet.yaml"
        path.write_text(yaml.safe_dump(fleet, sort_keys=False))
        up = Child("up", str(path), "-v", own_session=True)
        up.expect("fleet 'demo' up", timeout=60)
        time.sleep(args.seconds)
        stopped = time.monotonic()
        up.proc.send_signal(signal.SIGINT)
        up.proc.wait(timeout=300)
        exit_s = time.monotonic() - stopped
        up.stderr.seek(0)
        log = up.stderr.read()
        up.stop()
        found = COMPACTED.search(log)
        if not found:
            print(f"no compaction logged:\n{log[-2000:]}", file=sys.stderr)
            return 1
        written, closed = int(found.group(2)), int(found.group(3))
        oracle = Path(tmp) / "oracle.rrd"
        subprocess.run([sys.executable, "-m", "rerun", "rrd", "optimize", str(record), "-o",
                        str(oracle)], check=True, capture_output=True)
        best = oracle.stat().st_size
        print(f"{args.seconds:g} s of the default fleet (3 bricks):")
        print(f"  as written    {written / 2**20:7.2f} MiB")
        print(f"  as closed     {closed / 2**10:7.0f} KiB in {chunks(record)} chunks "
              f"({written / closed:.1f}x smaller)")
        print(f"  Rerun's own   {best / 2**10:7.0f} KiB in {chunks(oracle)} chunks: "
              f"closed / Rerun's = {closed / best:.2f}")
        print(f"  Ctrl-C to exit {exit_s:.1f} s (compaction included)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
