"""Shared fixtures: simulated bricks in process and as `nxtfleet sim` processes, and the
rule that lets the suite run on several pytest-xdist workers: a test marked ``alone``
(timing-sensitive: deadlines, lease windows, rates under load) runs while no other does."""

from __future__ import annotations

import fcntl
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO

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


_held: tuple[IO[str], IO[str]] | None = None  # this worker's exclusive hold, if it has one


def _files(factory: pytest.TempPathFactory) -> tuple[IO[str], IO[str]]:
    run = factory.getbasetemp().parent  # one directory for all workers of a run
    return open(run / "alone.gate", "a"), open(run / "alone.lock", "a")


def _take_the_machine(factory: pytest.TempPathFactory) -> None:
    """The exclusive lock, kept until a test that is not ``alone`` (or the end): the gate
    taken first keeps new shared holders out while the running ones finish."""
    global _held
    if _held is None:
        gate, lock = _files(factory)
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(lock, fcntl.LOCK_EX)
        _held = gate, lock


def _give_it_back() -> None:
    global _held
    if _held is not None:
        for f in _held:
            f.close()  # closing releases the lock
        _held = None


def _alone(node: pytest.Item | pytest.Module) -> bool:
    return node.get_closest_marker("alone") is not None


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """For ``--dist loadgroup``: each module on one worker (its module fixtures start bridges
    once), and all the modules marked ``alone`` on one worker, one after the other, so the
    machine is cleared for them once rather than once each."""
    for item in items:
        module = item.getparent(pytest.Module)
        group = "alone" if module is not None and _alone(module) else item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="module", autouse=True)
def _module_alone(request: pytest.FixtureRequest,
                  tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A module marked ``alone`` as a whole has the machine from its first fixture on."""
    if "PYTEST_XDIST_WORKER" in os.environ and _alone(request.node):
        _take_the_machine(tmp_path_factory)
    yield


@pytest.fixture(autouse=True)
def _share_the_machine(request: pytest.FixtureRequest,
                       tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Under xdist a test marked ``alone`` runs with the machine to itself; every other test
    holds the shared lock."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        yield
    elif _alone(request.node):
        _take_the_machine(tmp_path_factory)
        yield
    else:
        _give_it_back()
        gate, lock = _files(tmp_path_factory)
        with gate, lock:
            fcntl.flock(gate, fcntl.LOCK_SH)  # waits while an alone test waits or runs
            fcntl.flock(lock, fcntl.LOCK_SH)
            fcntl.flock(gate, fcntl.LOCK_UN)
            yield


def pytest_sessionfinish() -> None:
    _give_it_back()


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: two workers per core. Most tests wait (on child processes, leases,
    timers) far more than they compute; the timing-sensitive ones run alone anyway."""
    return 2 * (os.cpu_count() or 1)
