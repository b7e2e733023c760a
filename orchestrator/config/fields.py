"""The field types of a fleet file: names, ports, links, rates, boxes, paths.

Each type checks a value after pydantic has its type (a ``ValueError`` is the field's
message) and says what it means in the JSON Schema (``pattern``, ``enum``, ``minimum``),
so the schema an editor reads and the loader agree.
"""

from __future__ import annotations

import re
import string
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from pydantic import BeforeValidator, GetCoreSchemaHandler, GetJsonSchemaHandler, ValidationInfo
from pydantic_core import CoreSchema, core_schema

from nxtfleet.bridge.contract.keys import BOX, BRICK_NAME
from nxtfleet.bridge.contract.payloads import SYNC_MAX_LATE_MS, SYNC_MAX_LEAD_MS
from nxtfleet.bridge.link import SCHEMES, LinkURLError, check_url, parse_url
from nxtfleet.bridge.link.bt import ADDRESS as BT_ADDRESS
from nxtfleet.bridge.link.tcp import split_host_port
from nxtfleet.bridge.protocol import MESSAGE_TEXT, vocab
from nxtfleet.bridge.protocol.vocab import MOTOR_PORTS, SENSOR_PORTS
from nxtfleet.bridge.sim.options import with_absolute_programs
from nxtfleet.bridge.zconf import ENDPOINT

from .errors import describe

SENSOR_KINDS = tuple(vocab.SENSOR_KINDS)
FINISHES = ("brake", "coast", "ramp")
ZENOH_MODES = ("peer", "client")
MAX_RATE = 200.0  # Hz
MAX_DEGREES = 2**32 - 1  # the tacho limit is a uint32
RECORD_FIELDS = ("fleet", "time")
ENTITY_ROOTS = ("bricks", "fleet")  # the recording's entity paths (orchestrator/recorder.py)

PROGRAM = re.compile(r"^[A-Za-z0-9_\-]{1,15}\.[A-Za-z0-9]{1,3}$")
SENSOR_PORT = re.compile(r"^[sS]?[1-4]$")  # S1..S4 or 1..4 (a YAML key 1 is a number)


@dataclass(frozen=True, eq=False)  # hashed by identity: typing hashes Annotated metadata
class Check:
    """A check after the type's own validation, and what it adds to the JSON Schema."""

    check: Callable[..., Any]
    schema: Mapping[str, Any] = field(default_factory=dict)
    with_info: bool = False  # the check takes the ValidationInfo too (the fleet file's dir)

    def __get_pydantic_core_schema__(self, source: Any,
                                     handler: GetCoreSchemaHandler) -> CoreSchema:
        after = core_schema.with_info_after_validator_function if self.with_info else \
            core_schema.no_info_after_validator_function
        return after(self.check, handler(source))

    def __get_pydantic_json_schema__(self, schema: CoreSchema,
                                     handler: GetJsonSchemaHandler) -> dict[str, Any]:
        return {**handler(schema), **self.schema}


def choice(what: str, options: tuple[str, ...]) -> Check:
    def check(value: str) -> str:
        if value not in options:
            raise ValueError(f"unknown {what} {value!r} (expected {', '.join(options)})")
        return value
    return Check(check, {"enum": list(options)})


def between(low: float, high: float, unit: str = "") -> Check:
    def check(value: float) -> float:
        if not low <= value <= high:
            raise ValueError(f"must be between {low:g} and {high:g}{unit}, got {value:g}")
        return value
    return Check(check, {"minimum": low, "maximum": high})


def _positive(value: float) -> float:
    if not value > 0:
        raise ValueError(f"must be more than 0, got {value:g}")
    return value


def _check_name(value: str) -> str:
    if not BRICK_NAME.match(value):
        raise ValueError(f"{value!r} is not a name: use letters, digits, '_' and '-' only")
    return value


def _sensor_port(value: Any) -> Any:
    if isinstance(value, int) and not isinstance(value, bool):
        value = str(value)
    if isinstance(value, str):
        port = value.upper() if value.upper().startswith("S") else f"S{value}"
        if port not in SENSOR_PORTS:
            raise ValueError(f"unknown sensor port {value!r} (expected S1, S2, S3, S4 or 1..4)")
        return port
    return value


def _check_link(url: str, info: ValidationInfo) -> str:
    scheme = url.partition("?")[0].partition(":")[0]
    if not url:
        raise ValueError("empty link; expected e.g. sim:arm or usb:NAME")
    if scheme not in SCHEMES:
        raise ValueError(f"unknown link scheme {scheme!r} (expected {', '.join(SCHEMES)})")
    try:
        scheme, target, _ = parse_url(url)
        if scheme == "tcp":
            split_host_port(url, target)
        if scheme == "sim":  # ?program= paths are relative to the fleet file
            url = with_absolute_programs(url, (info.context or {}).get("base_dir"))
        check_url(url, backend_checks=scheme == "sim")  # the options every scheme declares
    except LinkURLError as e:
        message = str(e).removeprefix(f"link {url!r}: ").removeprefix(f"{url}: ")
        if scheme == "tcp" and message.startswith("expected HOST:PORT"):
            message = f"{target!r} is not HOST:PORT, e.g. tcp:127.0.0.1:2727"
        raise ValueError(message) from None
    if scheme == "bt" and not BT_ADDRESS.match(target):
        raise ValueError(f"{target!r} is not a Bluetooth address, e.g. bt:00:16:53:AA:BB:CC")
    return url


def check_program(value: str) -> str:
    if not PROGRAM.match(value):
        raise ValueError(f"{value!r} is not an NXT file name: up to 15 letters, digits, '_' "
                         "or '-', a dot and up to 3 more, e.g. echo.rxe")
    return value


def _check_endpoint(value: str) -> str:
    if not ENDPOINT.match(value):
        raise ValueError(f"{value!r} is not a Zenoh endpoint PROTOCOL/ADDRESS, "
                         "e.g. tcp/127.0.0.1:7447")
    return value


def _as_list(value: Any) -> Any:
    return [value] if isinstance(value, str) else value


def _check_record(value: str) -> str:
    """A path template with {fleet} and {time} only (no format spec, conversion or
    attribute), that stays inside the fleet file's directory unless it is absolute."""
    try:
        fields = [(f, spec, conv) for _, f, spec, conv in string.Formatter().parse(value)
                  if f is not None]
    except ValueError as e:
        raise ValueError(f"bad path template {value!r}: {e}") from None
    for name, spec, conversion in fields:
        if name not in RECORD_FIELDS:
            raise ValueError(f"unknown placeholder {{{name}}} in {value!r} "
                             "(expected {fleet}, {time})")
        if spec or conversion:
            shown = name + (f"!{conversion}" if conversion else "") + (f":{spec}" if spec else "")
            raise ValueError(f"placeholder {{{shown}}} in {value!r} has a format; write "
                             f"{{{name}}} as it is")
    if ".." in Path(value).parts:
        raise ValueError(f"{value!r} climbs out of the fleet file's directory with '..'; "
                         "give a path inside it, or an absolute path")
    return value


def _check_entities(value: str) -> str:
    """An entity path pattern of the recording (recording.py): parts under bricks/ or fleet/,
    or a wildcard part."""
    parts = value.strip("/").split("/")
    if not value.strip("/") or "" in parts:
        raise ValueError(f"{value!r} is not an entity path pattern: parts separated by one "
                         "'/', e.g. bricks/arm/** or bricks/*/power/*")
    if parts[0] not in ENTITY_ROOTS and not any(c in parts[0] for c in "*?["):
        raise ValueError(f"{value!r} matches no entity: paths start with "
                         f"{' or '.join(r + '/' for r in ENTITY_ROOTS)}, e.g. bricks/arm/**")
    return value


def _check_message(value: str) -> str:
    size = len(value.encode("utf-8"))
    if size > MESSAGE_TEXT:
        raise ValueError(f"message is {size} bytes in UTF-8; a mailbox message holds at "
                         f"most {MESSAGE_TEXT}")
    if "\x00" in value:
        raise ValueError("a message cannot contain a NUL character")
    return value


Name = Annotated[str, Check(_check_name, {"pattern": BRICK_NAME.pattern})]
Names = Annotated[list[Name], BeforeValidator(_as_list, json_schema_input_type=Name | list[Name])]
MotorPort = Annotated[str, choice("motor port", MOTOR_PORTS)]
SensorPort = Annotated[str, BeforeValidator(_sensor_port)]
Rate = Annotated[float, between(0, MAX_RATE, " Hz")]
Seconds = Annotated[float, Check(_positive, {"exclusiveMinimum": 0})]
Positive = Seconds  # any number above 0
Entities = Annotated[str, Check(_check_entities, {
    "description": "an entity path pattern: '*' within a part, '**' any parts"})]
LeadMs = Annotated[float, between(0, SYNC_MAX_LEAD_MS, " ms")]
MaxLateMs = Annotated[float, between(0, SYNC_MAX_LATE_MS, " ms")]
Link = Annotated[str, Check(_check_link, {
    "pattern": f"^({'|'.join(SCHEMES)})([:?]|$)",
    "description": "sim[:NAME], usb[:ID], serial:PATH, bt:ADDRESS or tcp:HOST:PORT; "
                   "options after '?'"}, with_info=True)]
Program = Annotated[str, Check(check_program, {"pattern": PROGRAM.pattern})]
Endpoint = Annotated[str, Check(_check_endpoint, {"pattern": ENDPOINT.pattern})]
Endpoints = Annotated[list[Endpoint],
                      BeforeValidator(_as_list, json_schema_input_type=Endpoint | list[Endpoint])]
Record = Annotated[str, Check(_check_record, {
    "description": "a path relative to the fleet file (no '..') or absolute; "
                   "{fleet} and {time} are filled in"})]
Message = Annotated[str, Check(_check_message, {"maxLength": MESSAGE_TEXT})]


def box_address(boxes: range) -> dict[str, Any]:
    """``BRICK/BOX`` in the JSON Schema."""
    return {"type": "string", "pattern": f"^[A-Za-z0-9_-]+/({'|'.join(map(str, boxes))})$",
            "description": f"BRICK/BOX with BOX in {boxes.start}..{boxes.stop - 1}"}


def address(value: Any, boxes: range, what: str, example: str) -> tuple[str, int]:
    """(brick, box) of ``BRICK/BOX`` with BOX in ``boxes``."""
    if not isinstance(value, str):
        raise ValueError(f"expected BRICK/BOX, e.g. {example}, got {describe(value)}")
    m = BOX.match(value)
    if not m:
        raise ValueError(f"bad box address {value!r}: expected BRICK/BOX, e.g. {example}")
    box = int(m.group(2))
    if box not in boxes:
        raise ValueError(f"box {box} is not {what} ({boxes.start}..{boxes.stop - 1})")
    return m.group(1), box
