"""The fleet file (``fleet.yaml``) and choreography files: load, validate, explain.

``load_fleet(path)`` gives a frozen :class:`FleetConfig`; ``load_choreography(path,
fleet)`` the steps of a choreography file checked against the fleet's bricks;
``parse_move_target("arm.A=360@75", fleet)`` / ``parse_move([...], fleet)`` read the
CLI's move arguments into the same models. Every problem is reported as
``FILE:LINE: FIELD: message``, all of them at once, sorted by line, in one
:class:`FleetFileError` (a ``ValueError``).

The modules, in the order a file goes through them:

- ``source``: the YAML within limits (size, depth, aliases, bricks), as plain data plus the
  line of every key and item;
- ``fields``, ``models``, ``security``, ``moves``, ``steps``: the models (strict, unknown
  fields refused), each checking itself alone;
- ``refs``: what items say about each other (declared bricks, roles, duplicates, writers),
  plain functions over the file's data; ``fleet``: the whole file;
- ``errors``: the problems, pydantic's errors reworded, each placed on its line;
- ``schema``: the JSON Schema of the file, from the models (``fleet.schema.json``).
"""

from .errors import FleetError, FleetFileError
from .fleet import FleetConfig
from .load import load_choreography, load_fleet
from .models import BrickSpec, ProgramFile, Rates, Relay, SensorSpec, Telemetry, ZenohSettings
from .moves import Move, MoveTarget, parse_move, parse_move_target
from .security import Security, SecurityUser
from .steps import Send, Step, Tone, Wait, WaitMessage

__all__ = [
    "BrickSpec",
    "FleetConfig",
    "FleetError",
    "FleetFileError",
    "Move",
    "MoveTarget",
    "ProgramFile",
    "Rates",
    "Relay",
    "Security",
    "SecurityUser",
    "Send",
    "SensorSpec",
    "Step",
    "Telemetry",
    "Tone",
    "Wait",
    "WaitMessage",
    "ZenohSettings",
    "load_choreography",
    "load_fleet",
    "parse_move",
    "parse_move_target",
]
