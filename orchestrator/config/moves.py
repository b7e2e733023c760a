"""A synchronized move: its model and its grammar, ``BRICK.MOTOR: DEGREES@POWER``.

The same grammar reads a fleet file's ``move: {arm.shoulder: 360@75}`` and the CLI's
``arm.A=360@75``. A motor is a port (A, B, C) or a role of the brick, which only the
fleet's bricks can tell: :func:`resolve` reads targets against a :class:`Roster`.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from typing import Annotated, Any, Protocol

from pydantic import Field, ValidationError, WithJsonSchema, field_validator, model_validator

from .errors import Problem, Problems, at, convert, describe, field_text
from .fields import (
    FINISHES,
    MAX_DEGREES,
    LeadMs,
    MaxLateMs,
    MotorPort,
    Name,
    Seconds,
    between,
    choice,
)
from .models import BrickSpec, Model
from .refs import NO_FLEET, Roster

TARGET = re.compile(r"^([A-Za-z0-9_-]+)\.([A-Za-z0-9_-]+)$")
SPEC = re.compile(r"^([+-]?\d+)\s*@\s*(\d+)$")
MOVE_FORM = "DEGREES@POWER, e.g. 360@75"


class Bricks(Protocol):
    """What reading a move needs of a fleet (a FleetConfig is one): its bricks."""

    @property
    def bricks(self) -> list[BrickSpec]: ...


class MoveTarget(Model):
    """One motor of a move: run ``degrees`` (sign = direction) at ``power`` 1..100."""

    brick: Name
    port: MotorPort
    degrees: int
    power: Annotated[int, between(1, 100)]

    @field_validator("degrees")
    @classmethod
    def _nonzero(cls, value: int) -> int:
        if value == 0 or abs(value) > MAX_DEGREES:
            raise ValueError(f"degrees must be non-zero and within ±{MAX_DEGREES}")
        return value

    def __str__(self) -> str:
        return f"{self.brick}.{self.port}={self.degrees}@{self.power}"


def parse_spec(spec: Any) -> tuple[int, int]:
    """(degrees, power) of ``360@75``."""
    m = SPEC.match(spec.strip()) if isinstance(spec, str) else None
    if m is None:
        raise ValueError(f"bad move {describe(spec)}: expected {MOVE_FORM}")
    degrees, power = int(m.group(1)), int(m.group(2))
    if degrees == 0:
        raise ValueError(f"bad move {spec!r}: degrees must not be 0 (the sign gives the "
                         "direction)")
    if abs(degrees) > MAX_DEGREES:
        raise ValueError(f"bad move {spec!r}: at most {MAX_DEGREES} degrees")
    if not 1 <= power <= 100:
        raise ValueError(f"bad move {spec!r}: power must be between 1 and 100, got {power}")
    return degrees, power


def parse_target(key: Any, spec: Any, roster: Roster) -> MoveTarget | None:
    """``arm.A`` / ``arm.shoulder`` and ``360@75``; ValueError with all that is wrong.
    None when the roster cannot tell the role's port (that brick did not validate)."""
    problems = []
    port: str | None = None
    m = TARGET.match(key) if isinstance(key, str) else None
    if m is None:
        problems.append(f"bad move target {key!r}: expected BRICK.PORT or BRICK.ROLE, "
                        "e.g. arm.A")
    else:
        try:
            port = roster.motor_port(*m.groups())
        except ValueError as e:
            problems.append(str(e))
    try:
        degrees, power = parse_spec(spec)
    except ValueError as e:
        problems.append(str(e))
    if problems:
        raise ValueError("; ".join(problems))
    if m is None or port is None:
        return None
    return MoveTarget(brick=m.group(1), port=port, degrees=degrees, power=power)


def resolve(targets: Mapping[Any, Any], roster: Roster) -> list[MoveTarget] | Problems:
    """The targets of ``{BRICK.MOTOR: DEGREES@POWER}``, or the Problems (at their keys)
    when any did not resolve (none to tell when the roster could not check a role)."""
    out: list[MoveTarget] = []
    problems: list[Problem] = []
    seen: dict[tuple[str, str], Any] = {}
    unchecked = False
    for key, spec in targets.items():
        try:
            target = parse_target(key, spec, roster)
        except ValueError as e:
            problems.append(((key,), str(e)))
            continue
        if target is None:
            unchecked = True
            continue
        motor = (target.brick, target.port)
        if motor in seen:
            problems.append(((key,), f"{key!r} is the same motor as {seen[motor]!r} "
                                     f"({target.brick}.{target.port})"))
            continue
        seen[motor] = key
        out.append(target)
    return Problems(problems) if problems or unchecked else out


_TARGETS_SCHEMA = {
    "type": "object", "minProperties": 1,
    "propertyNames": {"pattern": TARGET.pattern},
    "additionalProperties": {"type": "string", "pattern": SPEC.pattern},
    "description": "BRICK.PORT or BRICK.ROLE: DEGREES@POWER (the sign of DEGREES is the "
                   "direction, POWER 1..100), e.g. {arm.A: 360@75}"}


class Move(Model):
    """A synchronized move of motors on one or more bricks."""

    targets: Annotated[list[MoveTarget], Field(validation_alias="move"),
                       WithJsonSchema(_TARGETS_SCHEMA)]
    finish: Annotated[str, choice("finish", FINISHES)] = "brake"
    sync: bool = False
    timeout: Seconds = 10.0
    # each bridge queues its part at least this long before the start (default: its own,
    # from the link and the host's lateness), and skips it if it would go out later than
    # max_late_ms after the start (the move then aborts)
    lead_ms: LeadMs | None = None
    max_late_ms: MaxLateMs | None = None

    @field_validator("targets", mode="before")
    @classmethod
    def _targets(cls, value: Any) -> Any:
        """MoveTarget objects (or their fields), or the YAML mapping: without a fleet, by
        port only (a fleet file's steps arrive resolved: steps.py)."""
        if isinstance(value, Problems):
            raise value
        if not isinstance(value, dict | list):
            raise ValueError("expected a mapping of BRICK.PORT: DEGREES@POWER, "
                             f"e.g. {{arm.A: 360@75}}, got {describe(value)}")
        if not value:
            raise ValueError("a move needs at least one motor, e.g. {arm.A: 360@75}")
        if isinstance(value, dict):
            value = resolve(value, NO_FLEET)
            if isinstance(value, Problems):
                raise value
        return value

    @model_validator(mode="after")
    def _sync_pair(self) -> Move:
        if self.sync:
            per_brick: dict[str, int] = {}
            for t in self.targets:
                per_brick[t.brick] = per_brick.get(t.brick, 0) + 1
            if 2 not in per_brick.values() or max(per_brick.values()) > 2:
                raise at("sync needs exactly two motors of one brick in the move "
                         "(and at most two of any brick)", "sync")
        return self


# --- the CLI's move arguments --------------------------------------------------------------


def _target_of(text: str, roster: Roster) -> MoveTarget:
    key, sep, spec = text.partition("=")
    if not sep:
        raise ValueError(f"{text!r}: expected BRICK.PORT=DEGREES@POWER, e.g. arm.A=360@75")
    try:
        target = parse_target(key.strip(), spec.strip(), roster)
    except ValueError as e:
        raise ValueError(f"{text!r}: {e}") from None
    assert target is not None  # a fleet's bricks all validated, or there is no fleet
    return target


def parse_move(texts: Iterable[str], fleet: Bricks | None, **options: Any) -> Move:
    """A Move from CLI arguments (``arm.A=360@75 base.shoulder=-180@50``) plus finish,
    sync, timeout, lead_ms, max_late_ms; ValueError saying what is wrong. Without a fleet
    only ports A..C work."""
    roster = NO_FLEET if fleet is None else Roster.of(fleet.bricks)
    targets = [_target_of(t, roster) for t in texts]
    if not targets:
        raise ValueError("a move needs at least one motor, e.g. arm.A=360@75")
    seen: set[tuple[str, str]] = set()
    for t in targets:
        if (t.brick, t.port) in seen:
            raise ValueError(f"motor {t.brick}.{t.port} appears twice in the move")
        seen.add((t.brick, t.port))
    try:
        return Move.model_validate({"move": targets, **options})
    except ValidationError as e:
        raise ValueError("; ".join(f"{field_text(p) or 'move'}: {m}"
                                   for p, m in convert(e, Move))) from None


def parse_move_target(text: str, fleet: Bricks | None, **options: Any) -> Move:
    """``arm.A=360@75`` (or several, space-separated) as the Move a fleet file's
    ``move: {arm.A: 360@75}`` gives: ``Move.targets`` holds one MoveTarget each."""
    return parse_move(text.split(), fleet, **options)
