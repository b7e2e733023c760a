"""The fleet file (``fleet.yaml``) and choreography files: load, validate, explain.

``load_fleet(path)`` gives a frozen :class:`FleetConfig`; ``load_choreography(path,
fleet)`` the steps of a choreography file checked against the fleet's bricks;
``parse_move_target("arm.A=360@75", fleet)`` / ``parse_move([...], fleet)`` read the
CLI's move arguments into the same models. Every problem is reported as
``FILE:LINE: FIELD: message``, all of them at once, sorted by line, in one
:class:`FleetFileError` (a ``ValueError``).

How: document.py reads the YAML within limits (size, depth, alias expansion, bricks)
into plain data and the line of every mapping key and sequence item. The data is
validated with pydantic models (``extra="forbid"``, strict types); each error's
``loc`` is mapped to the longest recorded prefix. Checks that look across items
(duplicates, declared bricks, motor roles) raise :class:`_Errors`, a ``ValueError``
carrying sub-paths, so their messages land on the exact key too.
"""

from __future__ import annotations

import difflib
import re
import string
import types
import typing
from collections.abc import Iterable, Mapping
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, ClassVar, Union

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from nxtfleet.bridge.contract.keys import BOX as _BOX
from nxtfleet.bridge.contract.keys import BRICK_NAME
from nxtfleet.bridge.link import SCHEMES, LinkURLError, check_url, parse_url
from nxtfleet.bridge.link.bt import ADDRESS as BT_ADDRESS
from nxtfleet.bridge.link.tcp import split_host_port
from nxtfleet.bridge.protocol import MESSAGE_TEXT, vocab
from nxtfleet.bridge.protocol.vocab import INBOXES, MOTOR_PORTS, RESPONSE_BOXES, SENSOR_PORTS
from nxtfleet.bridge.sim.options import with_absolute_programs
from nxtfleet.bridge.zconf import ENDPOINT as _ENDPOINT

from .document import MAX_BRICKS, Document, FleetError, FleetFileError, Path_, field_text

SENSOR_KINDS = tuple(vocab.SENSOR_KINDS)
FINISHES = ("brake", "coast", "ramp")
ZENOH_MODES = ("peer", "client")
MAX_RATE = 200.0  # Hz
STEP_KINDS = ("move", "wait", "tone", "send", "wait_message")
RECORD_FIELDS = ("fleet", "time")

_PROGRAM = re.compile(r"^[A-Za-z0-9_\-]{1,15}\.[A-Za-z0-9]{1,3}$")
_TARGET = re.compile(r"^([A-Za-z0-9_-]+)\.([A-Za-z0-9_-]+)$")
_SPEC = re.compile(r"^([+-]?\d+)\s*@\s*(\d+)$")
MOVE_FORM = "DEGREES@POWER, e.g. 360@75"
MAX_DEGREES = 2**32 - 1  # the tacho limit is a uint32


# --- errors ---------------------------------------------------------------------------


class _Errors(ValueError):
    """Problems at paths relative to where pydantic reports this error."""

    def __init__(self, items: list[tuple[Path_, str]]) -> None:
        self.items = items
        super().__init__("; ".join(message for _, message in items))


def _at(message: str, *path: Any) -> _Errors:
    return _Errors([(path, message)])


def _describe(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list | tuple):
        return "a list"
    return repr(value)


_TYPES = {"string_type": "a string", "int_type": "an integer", "int_from_float": "an integer",
          "float_type": "a number", "bool_type": "true or false", "dict_type": "a mapping",
          "model_type": "a mapping", "model_attributes_type": "a mapping",
          "list_type": "a list", "tuple_type": "a list"}


def _unwrap(t: Any) -> Any:
    while True:
        origin = typing.get_origin(t)
        if origin is Annotated:
            t = typing.get_args(t)[0]
        elif origin in (Union, types.UnionType):
            args = [a for a in typing.get_args(t) if a is not type(None)]
            if len(args) != 1:
                return t
            t = args[0]
        else:
            return t


def _keys_of(model: type[BaseModel]) -> list[str]:
    return [f.validation_alias if isinstance(f.validation_alias, str) else f.alias or name
            for name, f in model.model_fields.items()]


def _fields_at(root: Any, loc: Path_) -> list[str]:
    """The field names the model at ``loc`` (below the type ``root``) accepts."""
    t: Any = root
    for el in loc:
        t = _unwrap(t)
        if isinstance(t, type) and issubclass(t, BaseModel):
            by_key = dict(zip(_keys_of(t), t.model_fields.values(), strict=True))
            if el not in by_key:
                return []
            t = by_key[el].annotation
        elif typing.get_origin(t) in (list, tuple) and isinstance(el, int):
            t = typing.get_args(t)[0]
        elif typing.get_origin(t) is dict and el != "[key]":
            t = typing.get_args(t)[1]
        else:
            return []
    t = _unwrap(t)
    return _keys_of(t) if isinstance(t, type) and issubclass(t, BaseModel) else []


def _message(err: Any, root: Any) -> str:
    kind, value, ctx = err["type"], err.get("input"), err.get("ctx") or {}
    if kind == "value_error":
        return str(ctx.get("error", err["msg"]))
    if kind == "missing":
        return "required field is missing"
    if kind == "extra_forbidden":
        key, known = err["loc"][-1], _fields_at(root, tuple(err["loc"][:-1]))
        close = difflib.get_close_matches(str(key), known, 1)
        hint = f", did you mean {close[0]!r}?" if close else ""
        return f"unknown field {key!r}{hint} (expected {', '.join(known)})" if known else \
            f"unknown field {key!r}"
    if kind in _TYPES:
        return f"expected {_TYPES[kind]}, got {_describe(value)}"
    if kind == "too_short":
        return "must not be empty"
    if kind == "finite_number":
        return f"expected a finite number, got {_describe(value)}"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        words = {"greater_than": "more than", "greater_than_equal": "at least",
                 "less_than": "less than", "less_than_equal": "at most"}[kind]
        bound = next(iter(ctx.values()), "?")
        return f"must be {words} {bound}, got {_describe(value)}"
    text = err["msg"]
    return text[:1].lower() + text[1:]


def _convert(exc: ValidationError, root: Any) -> list[tuple[Path_, str]]:
    """(path, message) of every error of validating a ``root``; ``[key]`` markers dropped,
    sub-paths of _Errors appended."""
    out: list[tuple[Path_, str]] = []
    for err in exc.errors():
        loc = tuple(el for el in err["loc"] if el != "[key]")
        error = (err.get("ctx") or {}).get("error")
        if err["type"] == "value_error" and isinstance(error, _Errors):
            out += [(loc + sub, message) for sub, message in error.items]
        else:
            out.append((loc, _message(err, root)))
    return out


# --- field types ------------------------------------------------------------------------


def _check_name(value: str) -> str:
    if not BRICK_NAME.match(value):
        raise ValueError(f"{value!r} is not a name: use letters, digits, '_' and '-' only")
    return value


def _choice(what: str, options: tuple[str, ...]) -> AfterValidator:
    def check(value: str) -> str:
        if value not in options:
            raise ValueError(f"unknown {what} {value!r} (expected {', '.join(options)})")
        return value
    return AfterValidator(check)


def _between(low: float, high: float, unit: str = "") -> AfterValidator:
    def check(value: float) -> float:
        if not low <= value <= high:
            raise ValueError(f"must be between {low:g} and {high:g}{unit}, got {value:g}")
        return value
    return AfterValidator(check)


def _positive(value: float) -> float:
    if not value > 0:
        raise ValueError(f"must be more than 0, got {value:g}")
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
            check_url(url)
    except LinkURLError as e:
        message = str(e).removeprefix(f"link {url!r}: ").removeprefix(f"{url}: ")
        if scheme == "tcp" and message.startswith("expected HOST:PORT"):
            message = f"{target!r} is not HOST:PORT, e.g. tcp:127.0.0.1:2727"
        raise ValueError(message) from None
    if scheme == "bt" and not BT_ADDRESS.match(target):
        raise ValueError(f"{target!r} is not a Bluetooth address, e.g. bt:00:16:53:AA:BB:CC")
    return url


def _check_program(value: str) -> str:
    if not _PROGRAM.match(value):
        raise ValueError(f"{value!r} is not an NXT file name: up to 15 letters, digits, '_' "
                         "or '-', a dot and up to 3 more, e.g. echo.rxe")
    return value


def _check_endpoint(value: str) -> str:
    if not _ENDPOINT.match(value):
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


def _check_message(value: str) -> str:
    size = len(value.encode("utf-8"))
    if size > MESSAGE_TEXT:
        raise ValueError(f"message is {size} bytes in UTF-8; a mailbox message holds at "
                         f"most {MESSAGE_TEXT}")
    if "\x00" in value:
        raise ValueError("a message cannot contain a NUL character")
    return value


Name = Annotated[str, AfterValidator(_check_name)]
MotorPort = Annotated[str, _choice("motor port", MOTOR_PORTS)]
SensorPort = Annotated[str, BeforeValidator(_sensor_port)]
Rate = Annotated[float, _between(0, MAX_RATE, " Hz")]
Seconds = Annotated[float, AfterValidator(_positive)]
Endpoints = Annotated[list[Annotated[str, AfterValidator(_check_endpoint)]],
                      BeforeValidator(_as_list)]


def _address(value: Any, boxes: range, what: str, example: str) -> tuple[str, int]:
    """(brick, box) of ``BRICK/BOX`` with BOX in ``boxes``."""
    if not isinstance(value, str):
        raise ValueError(f"expected BRICK/BOX, e.g. {example}, got {_describe(value)}")
    m = _BOX.match(value)
    if not m:
        raise ValueError(f"bad box address {value!r}: expected BRICK/BOX, e.g. {example}")
    box = int(m.group(2))
    if box not in boxes:
        raise ValueError(f"box {box} is not {what} ({boxes.start}..{boxes.stop - 1})")
    return m.group(1), box


def _unknown_brick(name: str, known: Iterable[str]) -> str:
    known = list(known)
    close = difflib.get_close_matches(name, known, 1)
    hint = f", did you mean {close[0]!r}?" if close else ""
    return f"unknown brick {name!r}{hint} (declared: {', '.join(known)})"


_NO_FLEET = object()


def _fleet_bricks(info: ValidationInfo) -> Any:
    """The declared bricks from the validation context: a name -> BrickSpec mapping, a
    list of names (the bricks did not validate: check names, not roles), None (nothing
    known: skip the checks) or _NO_FLEET (validated without a fleet)."""
    ctx = info.context
    return ctx.get("bricks", _NO_FLEET) if isinstance(ctx, dict) else _NO_FLEET


def _check_declared(name: str, info: ValidationInfo) -> str:
    bricks = _fleet_bricks(info)
    if isinstance(bricks, Mapping | list) and name not in bricks:
        raise ValueError(_unknown_brick(name, bricks))
    return name


# --- models -----------------------------------------------------------------------------


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False,
                              validate_by_name=True, validate_by_alias=True)

    @model_validator(mode="before")
    @classmethod
    def _null_is_default(cls, data: Any) -> Any:
        """``relays:`` or ``rates:`` left empty (null) means the default."""
        if isinstance(data, dict):
            keys = _keys_of(cls)
            containers = {key for key, f in zip(keys, cls.model_fields.values(), strict=True)
                          if f.default_factory is not None}
            data = {k: v for k, v in data.items() if not (v is None and k in containers)}
        return data


class ZenohSettings(_Model):
    """How the orchestrator's Zenoh session is set up."""

    mode: Annotated[str, _choice("Zenoh mode", ZENOH_MODES)] = "peer"
    listen: Endpoints = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: Endpoints = Field(default_factory=list)
    config: Path | None = None

    @field_validator("config", mode="before")
    @classmethod
    def _config_file(cls, value: Any, info: ValidationInfo) -> Any:
        if value is None or isinstance(value, Path):
            return value
        if not isinstance(value, str) or not value:
            raise ValueError(f"expected a file path, got {_describe(value)}")
        path = Path(value).expanduser()
        base = (info.context or {}).get("base_dir")
        if not path.is_absolute() and base is not None:
            path = Path(base) / path
        if not path.is_file():
            raise ValueError(f"no such file: {path}")
        return path.absolute()


class SensorSpec(_Model):
    """A sensor: its kind and the role it is known by (the kind by default)."""

    kind: Annotated[str, _choice("sensor kind", SENSOR_KINDS)]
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


class Rates(_Model):
    """Telemetry rates in Hz (0 turns a stream off)."""

    motor: Rate = 10.0
    sensor: Rate = 10.0
    battery: Rate = 0.2
    link: Rate = 1.0
    drain: Rate = 20.0
    display: Rate = 0.0  # LCD reads per second (bridge/service/display.py), off by default


class BrickSpec(_Model):
    """One brick of the fleet."""

    name: Name
    link: Annotated[str, AfterValidator(_check_link)]
    motors: dict[MotorPort, Name] = Field(default_factory=dict)
    sensors: dict[SensorPort, SensorSpec] = Field(default_factory=dict)
    rates: Rates = Field(default_factory=Rates)
    program: Annotated[str, AfterValidator(_check_program)] | None = None
    host: str | None = None

    @model_validator(mode="after")
    def _unique_roles(self) -> BrickSpec:
        seen: dict[str, str] = {}
        problems: list[tuple[Path_, str]] = []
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
            raise _Errors(problems)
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


class Relay(_Model):
    """Messages from a response box (10..19) of one brick to an inbox (0..9) of another."""

    from_brick: Name
    from_box: Annotated[int, _between(10, 19)]
    to_brick: Name
    to_box: Annotated[int, _between(0, 9)]
    # security users (besides the orchestrator) who may write to from_brick's inboxes,
    # and so reach to_brick through its program and this relay (lab.py's ACL)
    writers: Annotated[list[Name], BeforeValidator(_as_list)] = Field(default_factory=list)

    @model_validator(mode="before")
    @classmethod
    def _yaml_form(cls, data: Any) -> Any:
        """``{from: arm/10, to: base/0, writers: [alice]}``."""
        if not isinstance(data, dict) or data.keys() & (set(cls.model_fields) - {"writers"}):
            return data
        out: dict[str, Any] = {k: v for k, v in data.items() if k == "writers"}
        problems: list[tuple[Path_, str]] = []
        ends = {"from": (RESPONSE_BOXES, "a response box", "arm/10"),
                "to": (INBOXES, "an inbox", "base/0")}
        for key, value in data.items():
            if key == "writers":
                continue
            if key not in ends:
                problems.append(((key,), f"unknown field {key!r} (expected from, to, "
                                         "writers)"))
                continue
            try:
                out[f"{key}_brick"], out[f"{key}_box"] = _address(value, *ends[key])
            except ValueError as e:
                problems.append(((key,), str(e)))
        problems += [((key,), "required field is missing") for key in ends if key not in data]
        if problems:
            raise _Errors(problems)
        return out

    def __str__(self) -> str:
        return f"{self.from_brick}/{self.from_box} -> {self.to_brick}/{self.to_box}"


class Telemetry(_Model):
    """Rerun: a recording file (relative to the fleet file), a live viewer."""

    record: Annotated[str, AfterValidator(_check_record)] | None = None
    serve: bool = False
    spawn: bool = False
    bind: str = "127.0.0.1"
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


_USER = re.compile(r"^[A-Za-z0-9_-]+$")
# names of nxtfleet's own principals and lab files (and bridge-<anything>, and the fleet's
# name); compared without case, as a case-insensitive file system would
RESERVED_USERS = ("orchestrator", "router", "ca")
RESERVED_TEXT = ("router, orchestrator, ca, bridge-<brick> and the fleet's name are "
                 "nxtfleet's own principals and lab files")


def _reserved(user: str, fleet: str | None = None) -> bool:
    name = user.lower()
    return name in RESERVED_USERS or name.startswith("bridge-") or \
        (fleet is not None and name == fleet.lower())


def _reserved_message(user: str) -> str:
    return f"user name {user!r} is reserved: {RESERVED_TEXT}; pick another"


def _check_user(value: str, info: ValidationInfo) -> str:
    if not _USER.match(value):
        raise ValueError(f"{value!r} is not a user name: use letters, digits, '_' and '-' only")
    if _reserved(value, (info.context or {}).get("fleet")):
        raise ValueError(_reserved_message(value))
    return value


class SecurityUser(_Model):
    """A person: commands (and watches) some bricks, or only observes the whole fleet.
    ``destructive``: may send DELETE USER FLASH, BOOT and BLUETOOTH FACTORY RESET to its
    bricks (the bridge must also run with --allow-destructive)."""

    bricks: Annotated[list[Name], BeforeValidator(_as_list)] = Field(default_factory=list)
    observe: bool = False
    destructive: bool = False

    @model_validator(mode="after")
    def _one_role(self) -> SecurityUser:
        if self.bricks and self.observe:
            raise _at("a user either commands bricks or observes, not both: drop bricks "
                      "or observe", "observe")
        if self.destructive and not self.bricks:
            raise _at("destructive commands go to a user's own bricks: give it bricks",
                      "destructive")
        if not self.bricks and not self.observe:
            raise ValueError("a user needs bricks (e.g. {bricks: [arm]}) or observe: true")
        return self


def _lab_dir(value: Any, info: ValidationInfo) -> Any:
    """Relative to the fleet file (when loaded from one); need not exist yet."""
    if not isinstance(value, str | Path) or not str(value):
        raise ValueError(f"expected a directory path, got {_describe(value)}")
    path = Path(value).expanduser()
    base = (info.context or {}).get("base_dir")
    if not path.is_absolute() and base is not None:
        path = (Path(base) / path).absolute()
    return path


class Security(_Model):
    """TLS (mutual), user/password per principal and an ACL generated from the fleet;
    ``nxtfleet lab init`` writes the certificates and Zenoh config files into ``dir``."""

    dir: Annotated[Path, Field(validate_default=True)] = Path("lab")
    tls: bool = True
    mutual: bool = True
    users: dict[Annotated[str, AfterValidator(_check_user)], SecurityUser] = \
        Field(default_factory=dict)

    @field_validator("dir", mode="before")
    @classmethod
    def _dir(cls, value: Any, info: ValidationInfo) -> Any:
        return _lab_dir(value, info)

    @model_validator(mode="after")
    def _mutual_needs_tls(self) -> Security:
        if self.mutual and not self.tls and "mutual" in self.model_fields_set:
            raise _at("mutual (client certificates) needs tls: true", "mutual")
        return self

    @property
    def mtls(self) -> bool:
        """Clients present certificates: TLS on and mutual."""
        return self.tls and self.mutual


# --- choreography steps -------------------------------------------------------------------


class MoveTarget(_Model):
    """One motor of a move: run ``degrees`` (sign = direction) at ``power`` 1..100."""

    brick: Name
    port: MotorPort
    degrees: int
    power: Annotated[int, _between(1, 100)]

    @field_validator("degrees")
    @classmethod
    def _nonzero(cls, value: int) -> int:
        if value == 0 or abs(value) > MAX_DEGREES:
            raise ValueError(f"degrees must be non-zero and within ±{MAX_DEGREES}")
        return value

    def __str__(self) -> str:
        return f"{self.brick}.{self.port}={self.degrees}@{self.power}"


def _parse_spec(spec: Any) -> tuple[int, int]:
    if not isinstance(spec, str) or not _SPEC.match(spec.strip()):
        raise ValueError(f"bad move {_describe(spec)}: expected {MOVE_FORM}")
    m = _SPEC.match(spec.strip())
    assert m is not None
    degrees, power = int(m.group(1)), int(m.group(2))
    if degrees == 0:
        raise ValueError(f"bad move {spec!r}: degrees must not be 0 (the sign gives the "
                         "direction)")
    if abs(degrees) > MAX_DEGREES:
        raise ValueError(f"bad move {spec!r}: at most {MAX_DEGREES} degrees")
    if not 1 <= power <= 100:
        raise ValueError(f"bad move {spec!r}: power must be between 1 and 100, got {power}")
    return degrees, power


def _parse_target(key: Any, spec: Any, bricks: Any) -> MoveTarget | None:
    """``arm.A`` / ``arm.shoulder`` and ``360@75``; ValueError with all that is wrong.
    None when the target names a role and the bricks did not validate (not checked)."""
    problems = []
    m = _TARGET.match(key) if isinstance(key, str) else None
    port: str | None = None
    brick = ""
    if m is None:
        problems.append(f"bad move target {key!r}: expected BRICK.PORT or BRICK.ROLE, "
                        "e.g. arm.A")
    else:
        brick, motor = m.groups()
        if isinstance(bricks, Mapping):
            if brick not in bricks:
                problems.append(_unknown_brick(brick, bricks))
            else:
                try:
                    port = bricks[brick].motor_port(motor)
                except KeyError as e:
                    problems.append(e.args[0])
        elif isinstance(bricks, list) and brick not in bricks:
            problems.append(_unknown_brick(brick, bricks))
        elif motor in MOTOR_PORTS:
            port = motor
        elif bricks is _NO_FLEET:
            problems.append(f"motor {motor!r}: a role needs the fleet file; use a port "
                            "A, B or C")
    try:
        degrees, power = _parse_spec(spec)
    except ValueError as e:
        problems.append(str(e))
    if problems:
        raise ValueError("; ".join(problems))
    if port is None:
        return None
    return MoveTarget(brick=brick, port=port, degrees=degrees, power=power)


class Move(_Model):
    """A synchronized move of motors on one or more bricks."""

    targets: list[MoveTarget] = Field(validation_alias="move")
    finish: Annotated[str, _choice("finish", FINISHES)] = "brake"
    sync: bool = False
    timeout: Seconds = 10.0

    @field_validator("targets", mode="before")
    @classmethod
    def _targets(cls, value: Any, info: ValidationInfo) -> Any:
        if not isinstance(value, dict | list):
            raise ValueError("expected a mapping of BRICK.PORT: DEGREES@POWER, "
                             f"e.g. {{arm.A: 360@75}}, got {_describe(value)}")
        if not value:
            raise ValueError("a move needs at least one motor, e.g. {arm.A: 360@75}")
        if isinstance(value, list):  # MoveTarget objects (or their fields) from Python
            return value
        bricks = _fleet_bricks(info)
        targets: list[MoveTarget] = []
        problems: list[tuple[Path_, str]] = []
        seen: dict[tuple[str, str], Any] = {}
        for key, spec in value.items():
            try:
                target = _parse_target(key, spec, bricks)
            except ValueError as e:
                problems.append(((key,), str(e)))
                continue
            if target is None:
                continue
            motor = (target.brick, target.port)
            if motor in seen:
                problems.append(((key,), f"{key!r} is the same motor as {seen[motor]!r} "
                                         f"({target.brick}.{target.port})"))
                continue
            seen[motor] = key
            targets.append(target)
        if problems:
            raise _Errors(problems)
        return targets

    @model_validator(mode="after")
    def _sync_pair(self) -> Move:
        if self.sync:
            per_brick: dict[str, int] = {}
            for t in self.targets:
                per_brick[t.brick] = per_brick.get(t.brick, 0) + 1
            if 2 not in per_brick.values() or max(per_brick.values()) > 2:
                raise _at("sync needs exactly two motors of one brick in the move "
                          "(and at most two of any brick)", "sync")
        return self


class Wait(_Model):
    """Do nothing for a while."""

    seconds: Annotated[float, Field(validation_alias="wait"), AfterValidator(_positive)]


class Tone(_Model):
    """PLAYTONE on a brick."""

    brick: Name
    frequency: Annotated[int, _between(200, 14000, " Hz")]
    duration: Annotated[int, _between(1, 65535, " ms")] = 200

    @field_validator("brick")
    @classmethod
    def _declared(cls, value: str, info: ValidationInfo) -> str:
        return _check_declared(value, info)


class _Addressed(_Model):
    """A step whose YAML names a box as ``BRICK/BOX`` under one key."""

    address_key: ClassVar[str]
    box_field: ClassVar[str]
    boxes: ClassVar[tuple[range, str, str]]

    @model_validator(mode="before")
    @classmethod
    def _yaml_form(cls, data: Any, info: ValidationInfo) -> Any:
        key = cls.address_key
        if not isinstance(data, dict) or "brick" in data:
            return data
        if key not in data:
            raise _at("required field is missing", key)
        rest = {k: v for k, v in data.items() if k != key}
        try:
            brick, box = _address(data[key], *cls.boxes)
            _check_declared(brick, info)
        except ValueError as e:
            raise _at(str(e), key) from None
        return {**rest, "brick": brick, cls.box_field: box}


class Send(_Addressed):
    """MESSAGEWRITE: put a message into an inbox (0..9) of a brick."""

    address_key = "to"
    box_field = "inbox"
    boxes = (INBOXES, "an inbox", "base/0")

    brick: Name
    inbox: Annotated[int, _between(0, 9)]
    message: Annotated[str, AfterValidator(_check_message)]


class WaitMessage(_Addressed):
    """Wait for a message drained from a response box (10..19) of a brick."""

    address_key = "from"
    box_field = "box"
    boxes = (RESPONSE_BOXES, "a response box", "base/10")

    brick: Name
    box: Annotated[int, _between(10, 19)]
    timeout: Seconds = 10.0
    equals: str | None = None


Step = Move | Wait | Tone | Send | WaitMessage
_STEP_MODELS: dict[str, type[_Model]] = {"move": Move, "wait": Wait, "tone": Tone,
                                          "send": Send, "wait_message": WaitMessage}
_NESTED = ("tone", "send", "wait_message")  # the step's fields sit under its kind


def _parse_step(raw: Any, context: dict[str, Any]) -> Step:
    if isinstance(raw, Move | Wait | Tone | Send | WaitMessage):
        return raw
    kinds = ", ".join(STEP_KINDS)
    if not isinstance(raw, dict):
        raise _at(f"expected a step (a mapping with one of {kinds}), got {_describe(raw)}")
    present = [k for k in raw if k in _STEP_MODELS]
    if not present:
        if not raw:
            raise _at(f"empty step (expected one of {kinds})")
        raise _at(f"unknown step kind {next(iter(raw))!r} (expected {kinds})")
    if len(present) > 1:
        raise _at(f"a step has exactly one of {kinds}; this one also has {present[0]!r}",
                  present[1])
    kind = present[0]
    model = _STEP_MODELS[kind]
    problems: list[tuple[Path_, str]] = []
    value, prefix = raw, ()
    if kind in _NESTED:
        problems = [((k,), f"unknown field {k!r} (expected {kind})") for k in raw if k != kind]
        value, prefix = raw[kind], (kind,)
    try:
        step = model.model_validate(value, context=context)
    except ValidationError as e:
        problems += [((*prefix, *path), message) for path, message in _convert(e, model)]
    if problems:
        raise _Errors(problems)
    return step  # type: ignore[return-value]


def _parse_steps(raw: list[Any], bricks: Any) -> tuple[list[Step], list[tuple[Path_, str]]]:
    steps: list[Step] = []
    problems: list[tuple[Path_, str]] = []
    for i, item in enumerate(raw):
        try:
            steps.append(_parse_step(item, {"bricks": bricks}))
        except _Errors as e:
            problems += [((i, *path), message) for path, message in e.items]
    return steps, problems


# --- the fleet ------------------------------------------------------------------------------


def _declared(info: ValidationInfo) -> list[str] | None:
    """The brick names of a fleet whose bricks did not all validate (or None)."""
    return info.context.get("declared") if isinstance(info.context, dict) else None


class FleetConfig(_Model):
    """A validated fleet file."""

    name: Name
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    bricks: list[BrickSpec] = Field(min_length=1)
    relays: list[Relay] = Field(default_factory=list)
    telemetry: Telemetry = Field(default_factory=Telemetry)
    choreography: list[Step] = Field(default_factory=list)
    security: Security | None = None

    @field_validator("name")
    @classmethod
    def _fleet_name(cls, value: str, info: ValidationInfo) -> str:
        if isinstance(info.context, dict):  # no user may take it (_check_user)
            info.context["fleet"] = value
        return value

    @field_validator("bricks", mode="wrap")
    @classmethod
    def _unique_bricks(cls, value: Any, handler: Any, info: ValidationInfo) -> Any:
        """Duplicate names, reported even when some brick is wrong; when one is, the
        names are left in the context for the relay and step checks."""
        if isinstance(value, list) and not value:
            raise _at("a fleet needs at least one brick")
        if isinstance(value, list) and len(value) > MAX_BRICKS:  # built by Python, not YAML
            raise _at(f"{len(value)} bricks; a fleet has at most {MAX_BRICKS}")
        names = [b.name if isinstance(b, BrickSpec) else b.get("name")
                 if isinstance(b, dict) else None for b in value] \
            if isinstance(value, list) else []
        first: dict[str, int] = {}
        problems: list[tuple[Path_, str]] = []
        for i, name in enumerate(names):
            if not isinstance(name, str):
                continue
            if name in first:
                problems.append(((i, "name"), f"duplicate brick name {name!r} "
                                              f"(bricks[{first[name]}] has it)"))
            else:
                first[name] = i
        try:
            bricks = handler(value)
        except ValidationError as e:
            if isinstance(info.context, dict):
                info.context["declared"] = list(first)
            raise _Errors(_convert(e, list[BrickSpec]) + problems) from None
        if problems:
            raise _Errors(problems)
        return bricks

    @field_validator("relays")
    @classmethod
    def _check_relays(cls, relays: list[Relay], info: ValidationInfo) -> list[Relay]:
        bricks = info.data.get("bricks")
        names = [b.name for b in bricks] if bricks is not None else _declared(info)
        first: dict[tuple[str, int, str, int], int] = {}
        problems: list[tuple[Path_, str]] = []
        for i, relay in enumerate(relays):
            if names is not None:
                problems += [((i, end), _unknown_brick(brick, names))
                             for end, brick in (("from", relay.from_brick),
                                                ("to", relay.to_brick))
                             if brick not in names]
            route = (relay.from_brick, relay.from_box, relay.to_brick, relay.to_box)
            if route in first:
                problems.append(((i,), f"duplicate relay {relay} (relays[{first[route]}] "
                                       "has it)"))
            else:
                first[route] = i
        if problems:
            raise _Errors(problems)
        return relays

    @field_validator("choreography", mode="before")
    @classmethod
    def _steps(cls, value: Any, info: ValidationInfo) -> Any:
        if not isinstance(value, list):
            return value
        bricks = info.data.get("bricks")
        steps, problems = _parse_steps(value, _declared(info) if bricks is None
                                       else {b.name: b for b in bricks})
        if problems:
            raise _Errors(problems)
        return steps

    @field_validator("security")
    @classmethod
    def _check_security(cls, security: Security | None,
                        info: ValidationInfo) -> Security | None:
        bricks = info.data.get("bricks")
        names = [b.name for b in bricks] if bricks is not None else _declared(info)
        zenoh = info.data.get("zenoh")
        problems: list[tuple[Path_, str]] = []
        if security is not None and zenoh is not None and zenoh.config is not None:
            problems.append(((), "security generates the Zenoh config files (nxtfleet lab "
                                 "init); drop zenoh.config or the security section"))
        if security is not None and names is not None:
            problems += [(("users", user, "bricks", i), _unknown_brick(brick, names))
                         for user, spec in security.users.items()
                         for i, brick in enumerate(spec.bricks) if brick not in names]
        if problems:
            raise _Errors(problems)
        return security

    @model_validator(mode="after")
    def _check_writers(self) -> FleetConfig:
        problems = [(("relays", i, "writers", j), problem)
                    for i, relay in enumerate(self.relays)
                    for j, user in enumerate(relay.writers)
                    if (problem := self._writer_problem(user, relay))]
        if problems:
            raise _Errors(problems)
        return self

    def _writer_problem(self, user: str, relay: Relay) -> str | None:
        """Why ``user`` cannot be a writer of ``relay`` (None when it can)."""
        if self.security is None:
            return "writers are users of the lab's ACL: the fleet has no security section"
        if user not in self.security.users:
            known = ", ".join(self.security.users) or "none"
            return f"unknown user {user!r} (security.users: {known})"
        if relay.from_brick not in self.security.users[user].bricks:
            return (f"{user!r} does not command {relay.from_brick!r}, so it writes nothing "
                    f"there (security.users.{user}.bricks)")
        return None

    def brick(self, name: str) -> BrickSpec:
        """The brick called ``name``; KeyError naming the declared ones otherwise."""
        for brick in self.bricks:
            if brick.name == name:
                return brick
        raise KeyError(_unknown_brick(name, (b.name for b in self.bricks)))

    @property
    def brick_names(self) -> list[str]:
        return [b.name for b in self.bricks]


# --- public API -------------------------------------------------------------------------------


def load_fleet(path: str | Path) -> FleetConfig:
    """Read and validate a fleet file; FleetFileError listing every problem."""
    doc = Document.read(path)
    if doc.data is None and not doc.errors:
        raise doc.fail([((), "the file is empty; a fleet needs at least a name and bricks")])
    try:
        fleet = FleetConfig.model_validate(doc.data,
                                           context={"base_dir": Path(path).parent})
    except ValidationError as e:
        raise doc.fail(_convert(e, FleetConfig)) from None
    if doc.errors:
        raise doc.fail([])
    return fleet


def load_choreography(path: str | Path, fleet: FleetConfig) -> list[Step]:
    """The steps of a choreography file (a list of steps or ``{steps: [...]}``)."""
    doc = Document.read(path)
    data, prefix = doc.data, ()
    if data is None and not doc.errors:
        raise doc.fail([((), "the file is empty; expected a list of steps")])
    problems: list[tuple[Path_, str]] = []
    if isinstance(data, dict):
        problems = [((k,), f"unknown field {k!r} (expected steps)") for k in data if k != "steps"]
        if "steps" not in data:
            raise doc.fail([*problems, (("steps",), "required field is missing")])
        data, prefix = data["steps"], ("steps",)
    if not isinstance(data, list):
        raise doc.fail([*problems, (prefix, f"expected a list of steps, got {_describe(data)}")])
    steps, step_problems = _parse_steps(data, {b.name: b for b in fleet.bricks})
    problems += [((*prefix, *p), m) for p, m in step_problems]
    if problems or doc.errors:
        raise doc.fail(problems)
    return steps


def _target_of(text: str, bricks: Any) -> MoveTarget:
    key, sep, spec = text.partition("=")
    if not sep:
        raise ValueError(f"{text!r}: expected BRICK.PORT=DEGREES@POWER, e.g. arm.A=360@75")
    try:
        target = _parse_target(key.strip(), spec.strip(), bricks)
    except ValueError as e:
        raise ValueError(f"{text!r}: {e}") from None
    assert target is not None
    return target


def parse_move(texts: Iterable[str], fleet: FleetConfig | None, **options: Any) -> Move:
    """A Move from CLI arguments (``arm.A=360@75 base.shoulder=-180@50``) plus finish,
    sync, timeout; ValueError saying what is wrong. Without a fleet only ports A..C work."""
    bricks = {b.name: b for b in fleet.bricks} if fleet is not None else _NO_FLEET
    targets = [_target_of(t, bricks) for t in texts]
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
                                   for p, m in _convert(e, Move))) from None


def parse_move_target(text: str, fleet: FleetConfig | None, **options: Any) -> Move:
    """``arm.A=360@75`` (or several, space-separated) as the Move a fleet file's
    ``move: {arm.A: 360@75}`` gives: ``Move.targets`` holds one MoveTarget each."""
    return parse_move(text.split(), fleet, **options)


__all__ = [
    "BrickSpec",
    "FleetConfig",
    "FleetError",
    "FleetFileError",
    "Move",
    "MoveTarget",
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
