"""The steps of a choreography (a fleet file's ``choreography``, or a choreography file).

A step is a mapping with one of ``move``, ``wait``, ``tone``, ``send``, ``wait_message``;
``tone``, ``send`` and ``wait_message`` hold their fields under that key. :func:`parse_steps`
reads a list of them against a :class:`Roster`: the bricks a step names must be declared,
and a move's roles are the bricks' roles.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar

from pydantic import Field, ValidationError, model_validator

from nxtfleet.bridge.contract.keys import BRICK_NAME
from nxtfleet.bridge.protocol.vocab import INBOXES, RESPONSE_BOXES

from .errors import Path_, Problem, Problems, at, convert, describe
from .fields import (
    Message,
    Name,
    Seconds,
    address,
    between,
    box_address,
)
from .models import Model
from .moves import Move, resolve
from .refs import Roster


class Wait(Model):
    """Do nothing for a while."""

    seconds: Annotated[Seconds, Field(validation_alias="wait")]


class _Nested(Model):
    """A step whose fields sit under its kind: ``- tone: {brick: arm, frequency: 440}``."""

    kind: ClassVar[str]

    @classmethod
    def bricks_named(cls, data: dict[Any, Any]) -> list[tuple[Path_, str]]:
        """Where the step's YAML fields name a brick, and which."""
        brick = data.get("brick")
        return [(("brick",), brick)] if isinstance(brick, str) and BRICK_NAME.match(brick) \
            else []

    @classmethod
    def file_schema(cls, schema: dict[str, Any]) -> None:
        super().file_schema(schema)
        fields = dict(schema)
        schema.clear()
        schema.update(type="object", properties={cls.kind: fields}, required=[cls.kind],
                      additionalProperties=False, description=fields.pop("description"))


class Tone(_Nested):
    """PLAYTONE on a brick."""

    kind = "tone"

    brick: Name
    frequency: Annotated[int, between(200, 14000, " Hz")]
    duration: Annotated[int, between(1, 65535, " ms")] = 200


class _Addressed(_Nested):
    """A step whose YAML names a box as ``BRICK/BOX`` under one key."""

    address_key: ClassVar[str]
    box_field: ClassVar[str]
    boxes: ClassVar[tuple[range, str, str]]

    @model_validator(mode="before")
    @classmethod
    def _yaml_form(cls, data: Any) -> Any:
        key = cls.address_key
        if not isinstance(data, dict) or "brick" in data:
            return data
        if key not in data:
            raise at("required field is missing", key)
        rest = {k: v for k, v in data.items() if k != key}
        try:
            brick, box = address(data[key], *cls.boxes)
        except ValueError as e:
            raise at(str(e), key) from None
        return {**rest, "brick": brick, cls.box_field: box}

    @classmethod
    def bricks_named(cls, data: dict[Any, Any]) -> list[tuple[Path_, str]]:
        if "brick" in data:
            return super().bricks_named(data)
        try:
            brick, _ = address(data.get(cls.address_key), *cls.boxes)
        except ValueError:
            return []  # the model says what is wrong with it
        return [((cls.address_key,), brick)]

    @classmethod
    def file_schema(cls, schema: dict[str, Any]) -> None:
        properties = schema["properties"]
        fields = {k: v for k, v in properties.items() if k not in ("brick", cls.box_field)}
        properties.clear()
        properties.update({cls.address_key: box_address(cls.boxes[0])}, **fields)
        schema["required"] = [cls.address_key, *(k for k in schema.get("required", [])
                                                 if k in fields)]
        super().file_schema(schema)


class Send(_Addressed):
    """MESSAGEWRITE: put a message into an inbox (0..9) of a brick."""

    kind = "send"
    address_key = "to"
    box_field = "inbox"
    boxes = (INBOXES, "an inbox", "base/0")

    brick: Name
    inbox: Annotated[int, between(0, 9)]
    message: Message


class WaitMessage(_Addressed):
    """Wait for a message drained from a response box (10..19) of a brick."""

    kind = "wait_message"
    address_key = "from"
    box_field = "box"
    boxes = (RESPONSE_BOXES, "a response box", "base/10")

    brick: Name
    box: Annotated[int, between(10, 19)]
    timeout: Seconds = 10.0
    equals: str | None = None


Step = Move | Wait | Tone | Send | WaitMessage
STEP_MODELS: dict[str, type[Model]] = {"move": Move, "wait": Wait, "tone": Tone,
                                       "send": Send, "wait_message": WaitMessage}
STEP_KINDS = tuple(STEP_MODELS)


def _bricks_of(step: Step) -> list[tuple[Path_, str]]:
    if isinstance(step, Move):
        return [(("move",), t.brick) for t in step.targets]
    return [] if isinstance(step, Wait) else [(("brick",), step.brick)]


def parse_step(raw: Any, roster: Roster) -> Step:
    """One step (its YAML data, or a Step); Problems at paths below it."""
    if isinstance(raw, Move | Wait | Tone | Send | WaitMessage):
        problems = [(path, problem) for path, brick in _bricks_of(raw)
                    if (problem := roster.unknown(brick))]
        if problems:
            raise Problems(problems)
        return raw
    kinds = ", ".join(STEP_KINDS)
    if not isinstance(raw, dict):
        raise at(f"expected a step (a mapping with one of {kinds}), got {describe(raw)}")
    present = [k for k in raw if k in STEP_MODELS]
    if not present:
        if not raw:
            raise at(f"empty step (expected one of {kinds})")
        raise at(f"unknown step kind {next(iter(raw))!r} (expected {kinds})")
    if len(present) > 1:
        raise at(f"a step has exactly one of {kinds}; this one also has {present[0]!r}",
                 present[1])
    kind = present[0]
    model = STEP_MODELS[kind]
    problems: list[Problem] = []
    value, prefix = raw, ()
    if issubclass(model, _Nested):
        problems = [((k,), f"unknown field {k!r} (expected {kind})") for k in raw if k != kind]
        value, prefix = raw[kind], (kind,)
        if isinstance(value, dict):
            problems += [((kind, *path), problem) for path, brick in model.bricks_named(value)
                         if (problem := roster.unknown(brick))]
    elif model is Move and isinstance(raw["move"], dict) and raw["move"]:
        value = {**raw, "move": resolve(raw["move"], roster)}  # the bricks' roles
    try:
        step = model.model_validate(value)
    except ValidationError as e:  # no problems to tell when only an unchecked role failed
        raise Problems(problems + [((*prefix, *path), message)
                                   for path, message in convert(e, model)]) from None
    if problems:
        raise Problems(problems)
    return step  # type: ignore[return-value]


def parse_steps(raw: list[Any], roster: Roster) -> tuple[list[Step], list[Problem]]:
    """The steps that parse, and the problems of the others (paths from the list)."""
    steps: list[Step] = []
    problems: list[Problem] = []
    for i, item in enumerate(raw):
        try:
            steps.append(parse_step(item, roster))
        except Problems as e:
            problems += [((i, *path), message) for path, message in e.items]
    return steps, problems
