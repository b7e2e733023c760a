"""Shared fixtures: simulated bricks in process and as `nxtfleet sim` processes."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import SimProcess, start_sim

from nxtfleet.bridge.sim import registry


@pytest.fixture
def brick_name() -> Iterator[str]:
    """A fresh in-process simulated brick name (forgotten afterwards)."""
    name = "t" + uuid.uuid4().hex[:8]
    yield name
    registry.forget(name)


@pytest.fixture
def sim_process(tmp_path: Path) -> Iterator[SimProcess]:
    """`nxtfleet sim` with a pty (symlinked) and a TCP endpoint on a free port."""
    sim = start_sim("SIMPROC", "--pty", str(tmp_path / "nxt.pty"), "--tcp", "127.0.0.1:0")
    yield sim
    sim.stop()
