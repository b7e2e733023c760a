"""Reading a fleet file or a choreography file: the models, or every problem at its line."""

from __future__ import annotations

from pathlib import Path

from pydantic import ValidationError

from .errors import Problem, convert, describe
from .fleet import FleetConfig
from .refs import Roster
from .source import Document
from .steps import Step, parse_steps


def load_fleet(path: str | Path) -> FleetConfig:
    """Read and validate a fleet file; FleetFileError listing every problem."""
    doc = Document.read(path)
    if doc.data is None and not doc.errors:
        raise doc.fail([((), "the file is empty; a fleet needs at least a name and bricks")])
    try:
        fleet = FleetConfig.model_validate(doc.data, context={"base_dir": Path(path).parent})
    except ValidationError as e:
        raise doc.fail(convert(e, FleetConfig)) from None
    if doc.errors:
        raise doc.fail([])
    return fleet


def load_choreography(path: str | Path, fleet: FleetConfig) -> list[Step]:
    """The steps of a choreography file (a list of steps or ``{steps: [...]}``), checked
    against the fleet's bricks and roles."""
    doc = Document.read(path)
    data, prefix = doc.data, ()
    if data is None and not doc.errors:
        raise doc.fail([((), "the file is empty; expected a list of steps")])
    problems: list[Problem] = []
    if isinstance(data, dict):
        problems = [((k,), f"unknown field {k!r} (expected steps)") for k in data if k != "steps"]
        if "steps" not in data:
            raise doc.fail([*problems, (("steps",), "required field is missing")])
        data, prefix = data["steps"], ("steps",)
    if not isinstance(data, list):
        raise doc.fail([*problems, (prefix, f"expected a list of steps, got {describe(data)}")])
    steps, step_problems = parse_steps(data, Roster.of(fleet.bricks))
    problems += [((*prefix, *p), m) for p, m in step_problems]
    if problems or doc.errors:
        raise doc.fail(problems)
    return steps
