"""`nxtfleet init`: a starter fleet.yaml that `nxtfleet up` runs at once, from an installed
package outside the clone.

setuptools cannot build a wheel offline here, so ``installed`` lays out what the wheel
holds, by pyproject.toml's own rules (its packages' .py files and its package-data globs,
the symlinked halves followed): a file init needs that the wheel would leave out fails it.
"""

from __future__ import annotations

import os
import shutil
import tomllib
from pathlib import Path

import pytest
import yaml
from helpers import ROOT, free_port, run

from nxtfleet.orchestrator.config import load_fleet


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A site directory with the wheel's files of this tree, and nothing of the clone."""
    site = tmp_path_factory.mktemp("site")
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    globs = data["package-data"]
    for folder, dirs, files in os.walk(ROOT / "nxtfleet", followlinks=True):
        dirs[:] = [d for d in dirs if d != "__pycache__"]
        here = Path(folder)
        if "__init__.py" not in files:
            continue  # not a package: only a package-data glob takes its files
        package = ".".join(here.relative_to(ROOT).parts)
        wanted = [here / f for f in files if f.endswith(".py")]
        wanted += [f for g in globs.get(package, []) for f in here.glob(g) if f.is_file()]
        for f in wanted:
            dest = site / here.relative_to(ROOT) / f.relative_to(here)
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, dest)
    return site


def test_init_then_up_outside_the_clone(installed: Path, tmp_path: Path) -> None:
    out = run(tmp_path, "init", "--sim", PYTHONPATH=str(installed))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "wrote fleet.yaml (three simulated bricks)" in out.stdout
    path = tmp_path / "fleet.yaml"
    text = path.read_text()
    schema = text.splitlines()[0].split("$schema=")[1]
    assert Path(schema).is_file() and installed in Path(schema).parents  # the package's
    assert f"name: {tmp_path.name}" in text
    with path.open("a") as f:  # the one change: a free port, not 7447 of a running lab
        f.write(f"zenoh: {{listen: [tcp/127.0.0.1:{free_port()}]}}\n")
    out = run(tmp_path, "up", "--once", "--no-record", PYTHONPATH=str(installed), timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "6 of 6 steps succeeded" in out.stdout


def test_the_simulated_starter_is_the_repository_fleet(tmp_path: Path) -> None:
    """One default fleet: the repository's fleet.yaml is what init writes (but for the
    schema's path, and the fleet's name)."""
    assert run(tmp_path, "init", "--sim", "--name", "demo").returncode == 0
    written = (tmp_path / "fleet.yaml").read_text().splitlines()
    assert written[1:] == (ROOT / "fleet.yaml").read_text().splitlines()[1:]


def test_init_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    (tmp_path / "fleet.yaml").write_text("name: mine\n")
    out = run(tmp_path, "init")
    assert out.returncode == 2 and "fleet.yaml exists" in out.stderr and "--force" in out.stderr
    assert (tmp_path / "fleet.yaml").read_text() == "name: mine\n"
    out = run(tmp_path, "init", "--force", "--sim")
    assert out.returncode == 0 and load_fleet(tmp_path / "fleet.yaml").name == tmp_path.name


def test_init_writes_the_bricks_scan_finds(tmp_path: Path) -> None:
    out = run(tmp_path, "init", "lab room", "--usb-backend", "sim")  # two simulated USB NXTs
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 bricks found: arm, base" in out.stdout and "cd lab room" in out.stdout
    fleet = load_fleet(tmp_path / "lab room" / "fleet.yaml")
    assert fleet.name == "lab-room"
    assert [(b.name, b.link) for b in fleet.bricks] == [("arm", "usb:arm"), ("base", "usb:base")]
    data = yaml.safe_load((tmp_path / "lab room" / "fleet.yaml").read_text())
    assert "choreography" not in data  # a choreography of motors it cannot know: commented


def test_init_errors(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    out = run(tmp_path, "init", "file")
    assert out.returncode == 2 and "file is not a directory" in out.stderr, out.stderr
    out = run(tmp_path, "init", "--name", "two words", "--sim")
    assert out.returncode == 2 and "fleet name 'two words'" in out.stderr, out.stderr
    assert not (tmp_path / "fleet.yaml").exists()
