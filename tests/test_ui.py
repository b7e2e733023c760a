"""Tables people read: a row of twelve bricks stays within a terminal's width when piped."""

from __future__ import annotations

import io
import re
from contextlib import redirect_stdout

from nxtfleet.orchestrator import ui

TWELVE = [f"brick{i:02d}" for i in range(12)]


def test_a_twelve_brick_row_wraps_within_its_column() -> None:
    out = io.StringIO()
    with redirect_stdout(out):
        ui.table("fleet: choreography", ["#", "step", "bricks", "result"],
                 [(1, "move", ", ".join(TWELVE), "ok, motors done 0.66 s after the start"),
                  (2, "wait", "-", "ok")])
    lines = out.getvalue().splitlines()
    assert max(len(line) for line in lines) <= 120, lines  # 330+ characters before
    assert all(name in out.getvalue() for name in TWELVE)
    column = lines[1].index("bricks")
    first, more = lines[2], lines[3]  # the row goes on below, in the same column
    assert first.startswith("1") and re.match(rf" {{{column}}}brick", more), lines
    assert lines[4].split()[:2] == ["2", "wait"]
