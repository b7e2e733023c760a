"""The sections of a fleet file, each a model that refuses unknown fields: Zenoh, a brick
(its sensors and rates), a relay, telemetry.

Each model checks itself alone; what one item says about another (a relay's bricks, a
duplicate name) is :mod:`.refs`'s. A model whose YAML form is not its fields (``{from:
arm/10, to: base/0}``, a sensor given by its kind) converts it before validation and
describes it in the JSON Schema (:meth:`Model.file_schema`).
"""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, ClassVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    GetJsonSchemaHandler,
    PrivateAttr,
    Tag,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import CoreSchema

from nxtfleet.bridge.contract.keys import BRICK_NAME
from nxtfleet.bridge.protocol.vocab import INBOXES, MOTOR_PORTS, RESPONSE_BOXES, SENSOR_PORTS
from nxtfleet.bridge.service.budget import SHARE

from .errors import Problem, Problems, describe, keys_of
from .fields import (
    SENSOR_KINDS,
    SENSOR_PORT,
    ZENOH_MODES,
    Endpoints,
    Entities,
    Link,
    MotorPort,
    Name,
    Names,
    Positive,
    Program,
    Rate,
    Record,
    Seconds,
    SensorPort,
    address,
    between,
    box_address,
    check_program,
    choice,
)


class Model(BaseModel):
    """Strict, frozen, no unknown fields; ``key:`` left empty (null) where the field is a
    section or a list means its default."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False,
                              validate_by_name=True, validate_by_alias=True)

    @classmethod
    def _containers(cls) -> set[str]:
        return {key for key, f in zip(keys_of(cls), cls.model_fields.values(), strict=True)
                if f.default_factory is not None}

    @model_validator(mode="before")
    @classmethod
    def _null_is_default(cls, data: Any) -> Any:
        if isinstance(data, dict):
            containers = cls._containers()
            data = {k: v for k, v in data.items() if not (v is None and k in containers)}
        return data

    @classmethod
    def __get_pydantic_json_schema__(cls, schema: CoreSchema,
                                     handler: GetJsonSchemaHandler) -> dict[str, Any]:
        out = handler(schema)
        cls.file_schema(handler.resolve_ref_schema(out))
        return out

    @classmethod
    def file_schema(cls, schema: dict[str, Any]) -> None:
        """Make the generated JSON Schema (changed in place) describe the YAML form."""
        properties = schema.get("properties", {})
        for key in cls._containers() & properties.keys():
            properties[key] = _nullable(properties[key])


def _nullable(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` or null, with its description and default outside."""
    notes = {k: schema[k] for k in ("description", "default") if k in schema}
    rest = {k: v for k, v in schema.items() if k not in notes}
    options = rest["anyOf"] if rest.keys() == {"anyOf"} else [rest]
    return {"anyOf": [*options, {"type": "null"}], **notes}


def in_fleet_dir(value: Any, info: ValidationInfo, what: str = "file") -> Path:
    """A path relative to the fleet file's directory (when loaded from one); ValueError for
    anything but a non-empty string or Path (``what``: "file", "directory")."""
    if not isinstance(value, str | Path) or not str(value):
        raise ValueError(f"expected a {what} path, got {describe(value)}")
    path = Path(value).expanduser()
    base = (info.context or {}).get("base_dir")
    return Path(base) / path if not path.is_absolute() and base is not None else path


class ZenohSettings(Model):
    """How the orchestrator's Zenoh session is set up."""

    mode: Annotated[str, choice("Zenoh mode", ZENOH_MODES)] = "peer"
    listen: Endpoints = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: Endpoints = Field(default_factory=list)
    config: Path | None = None

    @field_validator("config", mode="before")
    @classmethod
    def _config_file(cls, value: Any, info: ValidationInfo) -> Any:
        """A Zenoh JSON5 file, relative to the fleet file; it must exist."""
        if value is None or isinstance(value, Path):
            return value
        path = in_fleet_dir(value, info)
        if not path.is_file():
            raise ValueError(f"no such file: {path}")
        return path.absolute()


class SensorSpec(Model):
    """A sensor: its kind and the role it is known by (the kind by default)."""

    kind: Annotated[str, choice("sensor kind", SENSOR_KINDS)]
    role: Name

    @model_validator(mode="before")
    @classmethod
    def _short_form(cls, data: Any) -> Any:
        if isinstance(data, str):
            data = {"kind": data}
        if isinstance(data, dict) and "role" not in data and isinstance(data.get("kind"), str) \
                and BRICK_NAME.match(data["kind"]):
            data = {**data, "role": data["kind"]}
        return data

    @classmethod
    def file_schema(cls, schema: dict[str, Any]) -> None:
        full = {**schema, "required": ["kind"]}
        schema.clear()
        schema.update(anyOf=[{"type": "string", "enum": list(SENSOR_KINDS)}, full],
                      description=full.pop("description"))


class Rates(Model):
    """Telemetry rates in Hz (0 turns a stream off), and the most of the link's time the
    samples may take (``share``): on a slow link the rates are lowered to fit it
    (bridge/service/budget.py)."""

    motor: Rate = 10.0
    sensor: Rate = 10.0
    battery: Rate = 0.2
    link: Rate = 1.0
    drain: Rate = 20.0
    display: Rate = 0.0  # LCD reads per second (bridge/display.py), off by default
    share: Annotated[float, between(0.05, 1.0)] = SHARE


class ProgramFile(Model):
    """A program from a local file (relative to the fleet file): ``nxtfleet up`` uploads it
    where the brick lacks it or holds a different one, then starts it."""

    file: Path

    @field_validator("file", mode="before")
    @classmethod
    def _local_file(cls, value: Any, info: ValidationInfo) -> Any:
        """It must exist, and its name must be an NXT file name (15.3)."""
        path = in_fleet_dir(value, info)
        check_program(path.name)
        if not path.is_file():
            raise ValueError(f"no such file: {path}")
        return path.absolute()

    @property
    def name(self) -> str:
        return self.file.name


def _program_kind(value: Any) -> str:
    """``program: echo.rxe`` names a file on the brick; ``program: {file: …}`` a local one."""
    return "[file]" if isinstance(value, dict | ProgramFile) else "[name]"


class BrickSpec(Model):
    """One brick of the fleet."""

    name: Name
    link: Link
    motors: dict[MotorPort, Name] = Field(
        default_factory=dict, json_schema_extra={"propertyNames": {"enum": list(MOTOR_PORTS)}})
    sensors: dict[SensorPort, SensorSpec] = Field(
        default_factory=dict, json_schema_extra={"propertyNames": {"pattern":
                                                                   SENSOR_PORT.pattern}})
    rates: Rates = Field(default_factory=Rates)
    program: Annotated[Annotated[Program, Tag("[name]")] | Annotated[ProgramFile,
                                                                     Tag("[file]")],
                       Discriminator(_program_kind)] | None = None
    host: str | None = None

    @property
    def program_name(self) -> str | None:
        """The name of the program the brick runs (a ``program: {file: …}``'s own)."""
        return self.program.name if isinstance(self.program, ProgramFile) else self.program

    @model_validator(mode="after")
    def _unique_roles(self) -> BrickSpec:
        seen: dict[str, str] = {}
        problems: list[Problem] = []
        ports = [("motors", p, r) for p, r in self.motors.items()] \
            + [("sensors", p, s.role) for p, s in self.sensors.items()]
        for section, port, role in ports:
            if role in MOTOR_PORTS or role in SENSOR_PORTS:
                problems.append(((section, port), f"role {role!r} is a port name; "
                                                  "pick another"))
            elif role in seen:
                problems.append(((section, port), f"duplicate role {role!r} (already the role "
                                                  f"of port {seen[role]})"))
            else:
                seen[role] = port
        if problems:
            raise Problems(problems)
        return self

    def role_port(self, role: str) -> str:
        """The port ('A'..'C' or 'S1'..'S4') of a motor or sensor role."""
        for port, name in self.motors.items():
            if name == role:
                return port
        for port, sensor in self.sensors.items():
            if sensor.role == role:
                return port
        raise KeyError(f"brick {self.name!r} has no role {role!r}")

    def motor_port(self, motor: str) -> str:
        """A motor port from a port name (any of A, B, C) or a motor role."""
        if motor in MOTOR_PORTS:
            return motor
        for port, name in self.motors.items():
            if name == motor:
                return port
        if any(s.role == motor for s in self.sensors.values()):
            raise KeyError(f"{motor!r} is a sensor of brick {self.name!r}, not a motor")
        roles = f" or roles {', '.join(self.motors.values())}" if self.motors else ""
        raise KeyError(f"brick {self.name!r} has no motor {motor!r} "
                       f"(ports {', '.join(MOTOR_PORTS)}{roles})")


class Relay(Model):
    """Messages from a response box (10..19) of one brick to an inbox (0..9) of another."""

    from_brick: Name
    from_box: Annotated[int, between(10, 19)]
    to_brick: Name
    to_box: Annotated[int, between(0, 9)]
    # security users (besides the orchestrator) who may write to from_brick's inboxes,
    # and so reach to_brick through its program and this relay (the lab's ACL)
    writers: Names = Field(default_factory=list)

    ends: ClassVar[dict[str, tuple[range, str, str]]] = {
        "from": (RESPONSE_BOXES, "a response box", "arm/10"),
        "to": (INBOXES, "an inbox", "base/0")}

    @model_validator(mode="before")
    @classmethod
    def _yaml_form(cls, data: Any) -> Any:
        """``{from: arm/10, to: base/0, writers: [alice]}``."""
        if not isinstance(data, dict) or data.keys() & (set(cls.model_fields) - {"writers"}):
            return data
        out: dict[str, Any] = {k: v for k, v in data.items() if k == "writers"}
        problems: list[Problem] = []
        for key, value in data.items():
            if key == "writers":
                continue
            if key not in cls.ends:
                problems.append(((key,), f"unknown field {key!r} (expected from, to, "
                                         "writers)"))
                continue
            try:
                out[f"{key}_brick"], out[f"{key}_box"] = address(value, *cls.ends[key])
            except ValueError as e:
                problems.append(((key,), str(e)))
        problems += [((key,), "required field is missing") for key in cls.ends
                     if key not in data]
        if problems:
            raise Problems(problems)
        return out

    @classmethod
    def file_schema(cls, schema: dict[str, Any]) -> None:
        properties = schema["properties"]
        writers = properties.pop("writers")
        properties.clear()
        properties.update({key: box_address(boxes) for key, (boxes, *_) in cls.ends.items()},
                          writers=writers)
        schema["required"] = list(cls.ends)
        super().file_schema(schema)

    def __str__(self) -> str:
        return f"{self.from_brick}/{self.from_box} -> {self.to_brick}/{self.to_box}"


class Rotate(Model):
    """A new recording file once the current one reaches ``max_mib`` MiB or is
    ``max_seconds`` old; past ``keep`` files, the oldest is deleted."""

    max_mib: Positive | None = None
    max_seconds: Seconds | None = None
    keep: Annotated[int, between(1, 9999)] | None = None

    @model_validator(mode="after")
    def _a_limit(self) -> Rotate:
        if self.max_mib is None and self.max_seconds is None:
            raise ValueError("rotate needs max_mib, max_seconds or both")
        return self


class Filter(Model):
    """The entities recorded to the file (the live viewer gets all): those matching an
    ``include`` pattern (every one when none is given) and no ``exclude`` pattern."""

    include: list[Entities] = Field(default_factory=list)
    exclude: list[Entities] = Field(default_factory=list)


class Telemetry(Model):
    """Rerun: a recording file (relative to the fleet file; rotated, filtered), a live
    viewer."""

    record: Record | None = None
    rotate: Rotate | None = None
    filter: Filter = Field(default_factory=Filter)
    serve: bool = False
    spawn: bool = False
    bind: str = "127.0.0.1"
    grpc_port: Annotated[int, between(1, 65535)] = 9876  # the live recording (serve)
    web_port: Annotated[int, between(1, 65535)] = 9090  # its web viewer
    _base: Path | None = PrivateAttr(default=None)  # the fleet file's directory

    @model_validator(mode="after")
    def _fleet_dir(self, info: ValidationInfo) -> Telemetry:
        base = (info.context or {}).get("base_dir")
        self._base = None if base is None else Path(base).absolute()
        return self

    def record_path(self, fleet: str, when: datetime | None = None) -> Path | None:
        """The recording file for this run (absolute when loaded from a fleet file), or
        None for no file."""
        if self.record is None:
            return None
        when = when or datetime.now()
        path = Path(self.record.format(fleet=fleet, time=when.strftime("%Y%m%d-%H%M%S")))
        path = path.expanduser()
        return path if path.is_absolute() or self._base is None else self._base / path
