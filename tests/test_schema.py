"""The JSON Schema of fleet.yaml: shipped as the models give it, and in agreement with the
loader, checked by an independent validator (jsonschema) on files both read."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml
from helpers import TWO_BRICKS

from nxtfleet.orchestrator.config import FleetFileError, load_fleet
from nxtfleet.orchestrator.config.schema import SHIPPED, schema_text

ROOT = Path(__file__).resolve().parent.parent
SCHEMA = json.loads(SHIPPED.read_text(encoding="utf-8"))
VALIDATOR = jsonschema.Draft202012Validator(SCHEMA)

BRICKS = TWO_BRICKS


def readme_fleet() -> str:
    """The annotated fleet.yaml of the README's 'fleet.yaml' section."""
    section = (ROOT / "README.md").read_text().split("## fleet.yaml", 1)[1]
    match = re.search(r"```yaml\n(.*?)```", section, re.S)
    assert match is not None
    return match.group(1)


def as_editor_sees(text: str) -> Any:
    """The YAML's data as JSON (keys are strings, as a YAML language server reads them)."""
    return json.loads(json.dumps(yaml.safe_load(text)))


def loads(tmp_path: Path, text: str | Path) -> bool:
    """Whether the loader takes a fleet file (a shipped one where it is: its paths are
    relative to it)."""
    path = text if isinstance(text, Path) else tmp_path / "fleet.yaml"
    if not isinstance(text, Path):
        path.write_text(text)
    try:
        load_fleet(path)
    except FleetFileError:
        return False
    return True


def test_the_shipped_schema_is_what_the_models_give() -> None:
    assert SHIPPED.read_text(encoding="utf-8") == schema_text(), \
        "fleet.schema.json is stale: python -m nxtfleet.orchestrator.config.schema --write"
    jsonschema.Draft202012Validator.check_schema(SCHEMA)


def test_the_module_prints_it() -> None:
    out = subprocess.run([sys.executable, "-m", "nxtfleet.orchestrator.config.schema"],
                         capture_output=True, text=True, timeout=60, check=True).stdout
    assert json.loads(out) == SCHEMA


SHIPPED_FLEETS = [ROOT / "fleet.yaml", ROOT / "programs/examples/fleet.yaml"]


@pytest.mark.parametrize("path", SHIPPED_FLEETS, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_shipped_fleet_names_the_shipped_schema(path: Path) -> None:
    first = path.read_text().splitlines()[0]
    assert first.startswith("# yaml-language-server: $schema=")
    assert (path.parent / first.partition("$schema=")[2]).resolve() == SHIPPED.resolve()


GOOD: dict[str, str | Path] = {
    **{str(p.relative_to(ROOT)): p for p in SHIPPED_FLEETS},
    "README's fleet.yaml": readme_fleet(),
    "short forms": textwrap.dedent("""\
        name: t
        zenoh: {mode: client, connect: tcp/10.0.0.1:7447}
        bricks:
          - name: a
            link: sim
            sensors: {1: touch, s4: {kind: light, role: floor}}
            rates: {battery: 0}
        relays:
        choreography:
          - move: {a.A: +90@10, a.C: -90@10}
            finish: coast
            sync: true
            timeout: 3
        """),
    "security": BRICKS + textwrap.dedent("""\
        relays:
          - {from: arm/10, to: base/0, writers: alice}
        telemetry: {record: null, serve: true}
        choreography:
          - tone: {brick: arm, frequency: 440}
          - send: {to: base/9, message: hi}
          - wait_message: {from: base/19, equals: hi}
        security:
          dir: /srv/lab
          users:
            alice: {bricks: arm, destructive: true}
            visitor: {observe: true}
        """),
}


@pytest.mark.parametrize("text", GOOD.values(), ids=GOOD.keys())
def test_a_file_the_loader_takes_passes_the_schema(tmp_path: Path, text: str | Path) -> None:
    assert loads(tmp_path, text)
    VALIDATOR.validate(as_editor_sees(text.read_text() if isinstance(text, Path) else text))


def step(text: str) -> str:
    return BRICKS + f"choreography: [{text}]\n"


# Mistakes within one item, and where the schema places them: the schema sees them as the
# loader does. (Mistakes across items, such as an undeclared brick, are the loader's alone.)
BAD = {
    "": BRICKS + "relay: []\n",
    "bricks/1": BRICKS + "    moters: {A: x}\n",
    "bricks/2": BRICKS + "  - name: scout\n",
    "bricks/2/link": BRICKS + "  - {name: s, link: usbx:s}\n",
    "bricks/2/name": BRICKS + "  - {name: my arm, link: sim}\n",
    "bricks/2/motors": BRICKS + "  - {name: s, link: sim, motors: {D: turret}}\n",
    "bricks/2/sensors": BRICKS + "  - {name: s, link: sim, sensors: {S5: touch}}\n",
    "bricks/2/sensors/S1": BRICKS + "  - {name: s, link: sim, sensors: {S1: tuch}}\n",
    "bricks/1/rates/motor": BRICKS + "    rates: {motor: 500}\n",
    "bricks/1/rates/sensor": BRICKS + "    rates: {sensor: fast}\n",
    "bricks/1/program": BRICKS + "    program: a-very-long-program.rxe\n",
    "bricks": "name: t\nbricks: []\n",
    "relays/0/from": BRICKS + "relays: [{from: arm/3, to: base/0}]\n",
    "relays/0/to": BRICKS + "relays: [{from: arm/10, to: base/12}]\n",
    "relays/0": BRICKS + "relays: [{from: arm/10, to: base/0, writer: [a]}]\n",
    "choreography/0/move/arm.A": step("{move: {arm.A: 360x75}}"),
    "choreography/0/move": step("{move: {arm: 1@1}}"),
    "choreography/0": step("{jump: 3}"),
    "choreography/0/finish": step("{move: {arm.A: 1@1}, finish: stop}"),
    "choreography/0/wait": step("{wait: 0}"),
    "choreography/0/tone/frequency": step("{tone: {brick: arm, frequency: 100}}"),
    "choreography/1": step("{wait: 1}, {tone: {brick: arm, frequency: 440}, x: 1}"),
    "choreography/0/send/to": step("{send: {to: base/10, message: hi}}"),
    "choreography/0/send/message": step(f"{{send: {{to: base/0, message: {'x' * 59}}}}}"),
    "choreography/0/wait_message/from": step("{wait_message: {from: base/0}}"),
    "zenoh/mode": BRICKS + "zenoh: {mode: router}\n",
    "zenoh/listen": BRICKS + "zenoh: {listen: 'tcp:127.0.0.1:7447'}\n",
    "telemetry/serve": BRICKS + "telemetry: {serve: maybe}\n",
    "security/users": BRICKS + "security: {users: {two words: {observe: true}}}\n",
    "security": BRICKS + "security: {dirr: x}\n",
}


@pytest.mark.parametrize(("where", "text"), BAD.items(), ids=[w or "top" for w in BAD])
def test_a_mistake_the_schema_sees_the_loader_refuses(tmp_path: Path, where: str,
                                                      text: str) -> None:
    assert not loads(tmp_path, text)
    error = jsonschema.exceptions.best_match(VALIDATOR.iter_errors(as_editor_sees(text)))
    assert error is not None and "/".join(map(str, error.absolute_path)) == where
