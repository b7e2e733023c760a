"""bench.vm runs end to end and returns sane rows (speeds are reported, not asserted)."""

from __future__ import annotations

import math

import pytest

from bench import vm
from nxtfleet.bridge.sim.vm import nbc


@pytest.mark.skipif(nbc.find() is None, reason=nbc.MISSING)
def test_vm_bench_rows() -> None:
    rows = vm.main(["--seconds", "0.5", "--instructions", "20000"])
    assert [r["row"][:8] for r in rows] == ["firmware", "VM, busy", "VM, busy", "echo.rxe",
                                            "echo.rxe"]
    for r in rows:
        assert math.isfinite(r["instr_per_s"]) and r["instr_per_s"] > 0
    assert rows[2]["instr_per_s"] == vm.BUDGET * 1000  # the budget is the pace exactly
    assert all(0 < r["core_share"] < 1 for r in rows[2:])
    assert rows[4]["echoed"].split("/")[0] != "0"
