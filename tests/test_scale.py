"""Many bricks on one host (issue 16), through bench/scale.py's runs of `nxtfleet up`: the
supervisor with the machine loaded, and (marked soak) cycles of `up --once`.

No speed is asserted; the figures are the bench's (README, Benchmarks).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bench import scale

pytestmark = pytest.mark.alone  # three CPU hogs, or many bridges: nothing else meanwhile


@pytest.mark.timeout(300)
def test_the_supervisor_under_load_restarts_the_dead_and_only_them(tmp_path: Path) -> None:
    """16 bridges and three CPU-bound processes on two cores; three bridges killed -9 one
    after the other once the fleet is up: each is restarted exactly once, no other bridge
    is (a bridge slow to start or to answer is not taken for dead), and every bridge
    stops cleanly at the end."""
    (row,) = scale.under_load(3, 16, 3, 5.0, tmp_path)
    assert row["restarted"] == dict.fromkeys(row["killed"], 1), row
    assert row["as_expected"] and len(row["killed"]) == 3
    assert (row["stopped_cleanly"], row["unclean"], row["exit"]) == (16, 0, 0), row


@pytest.mark.soak
@pytest.mark.timeout(900)
def test_ten_cycles_of_eight_bricks_exit_clean_and_leave_nothing(tmp_path: Path) -> None:
    """`nxtfleet up --once` ten times with eight bricks (a move of all, a relay, a round
    trip): every cycle exits 0 with every step ok and every bridge stopped cleanly, and
    none leaves a process, a socket on its port, a pty, a namespace, a temporary file or a
    shared-memory file behind; the host's available memory comes back (the bench's full
    run is 100 cycles of 32). The lifecycle is what this checks, not the skew: the move
    allows 50 ms of lateness, as README's moves on a busy machine advise (with the
    default 5 ms, 3 moves in 10 of eight bricks were refused at load 6, on main too)."""
    (row,) = scale.cycles(10, 8, tmp_path, max_late_ms=50)
    assert (row["exit_0"], row["steps_ok"], row["unclean_exits"]) == (10, 10, 0), row
    assert row["left_behind"] == [], row
    # what could hold memory after a cycle is counted above (processes, tmpfs and shared
    # memory files, sockets); this is the coarse check that nothing else did, loose
    # because other work on the machine moves MemAvailable by a few hundred MB too
    assert row["mem_after_mb"] > row["mem_before_mb"] - 300, row
