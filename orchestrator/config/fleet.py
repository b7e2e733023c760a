"""The whole fleet file: its sections, its steps and what they say about each other."""

from __future__ import annotations

from typing import Any

from pydantic import Field, ValidationError, ValidationInfo, field_validator, model_validator

from .errors import Problem, Problems, convert, unknown_brick
from .fields import Name
from .models import BrickSpec, Model, Relay, Telemetry, ZenohSettings
from .refs import references, roster_of
from .security import Security
from .source import MAX_BRICKS
from .steps import Step, parse_steps


class FleetConfig(Model):
    """A validated fleet file."""

    name: Name
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    bricks: list[BrickSpec] = Field(min_length=1, max_length=MAX_BRICKS)
    relays: list[Relay] = Field(default_factory=list)
    telemetry: Telemetry = Field(default_factory=Telemetry)
    choreography: list[Step] = Field(default_factory=list)
    security: Security | None = None

    @field_validator("bricks", mode="before")
    @classmethod
    def _brick_count(cls, value: Any) -> Any:
        if isinstance(value, list) and not value:
            raise ValueError("a fleet needs at least one brick")
        if isinstance(value, list) and len(value) > MAX_BRICKS:  # built by Python, not YAML
            raise ValueError(f"{len(value)} bricks; a fleet has at most {MAX_BRICKS}")
        return value

    @model_validator(mode="wrap")
    @classmethod
    def _across_items(cls, data: Any, handler: Any, info: ValidationInfo) -> FleetConfig:
        """Every section by its model; the steps read against the declared bricks (their
        roles give a move's ports) and the references between items (refs.py), all
        reported at once."""
        if not isinstance(data, dict):
            return handler(data)
        roster = roster_of(data.get("bricks"), info.context)
        problems: list[Problem] = []
        if isinstance(data.get("choreography"), list):
            steps, step_problems = parse_steps(data["choreography"], roster)
            problems = [(("choreography", *path), message) for path, message in step_problems]
            data = {**data, "choreography": steps}
        problems += references(data, roster, info.context)
        try:
            fleet = handler(data)
        except ValidationError as e:
            raise Problems(convert(e, cls) + problems) from None
        if problems:
            raise Problems(problems)
        return fleet

    def brick(self, name: str) -> BrickSpec:
        """The brick called ``name``; KeyError naming the declared ones otherwise."""
        for brick in self.bricks:
            if brick.name == name:
                return brick
        raise KeyError(unknown_brick(name, (b.name for b in self.bricks)))

    @property
    def brick_names(self) -> list[str]:
        return [b.name for b in self.bricks]
