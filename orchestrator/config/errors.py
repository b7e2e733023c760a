"""What is wrong with a fleet file, and pydantic's errors said the way a user reads them.

A problem is a ``(path, message)``: the path into the document (keys and list indices),
the message for the user. A validator that finds problems below where pydantic reports it
raises :class:`Problems`, which carries their sub-paths; :func:`convert` turns a
``ValidationError`` into problems, rewording pydantic's messages (``expected an integer,
got 'x'``, ``unknown field 'moters', did you mean 'motors'?``). A file's problems, each
placed on its line, are one :class:`FleetFileError`.
"""

from __future__ import annotations

import difflib
import types
import typing
from collections.abc import Iterable
from typing import Annotated, Any, NamedTuple, Union

from pydantic import BaseModel, ValidationError

from nxtfleet.bridge.contract.keys import BRICK_NAME

Path_ = tuple[Any, ...]  # a path into the document: keys and list indices
Problem = tuple[Path_, str]


class FleetError(NamedTuple):
    """One problem: file, line (None when the file could not be read), field path, text."""

    file: str
    line: int | None
    field: str
    message: str

    def __str__(self) -> str:
        where = self.file if self.line is None else f"{self.file}:{self.line}"
        return f"{where}: {self.field}: {self.message}" if self.field else \
            f"{where}: {self.message}"


class FleetFileError(ValueError):
    """A fleet or choreography file with problems; ``str()`` is the message for the user."""

    def __init__(self, errors: Iterable[FleetError]) -> None:
        unique = list(dict.fromkeys(errors))  # in document order within a line
        self.errors = sorted(unique, key=lambda e: e.line or 0)
        super().__init__("\n".join(map(str, self.errors)))


class Problems(ValueError):
    """Problems at paths relative to where pydantic reports this error."""

    def __init__(self, items: list[Problem]) -> None:
        self.items = items
        super().__init__("; ".join(message for _, message in items))


def at(message: str, *path: Any) -> Problems:
    return Problems([(path, message)])


def field_text(path: Path_, data: Any = None) -> str:
    """``bricks[1].sensors.S1``: list indices in brackets (mapping keys that are numbers
    after a dot, when ``data`` shows it), names after dots, other keys quoted in brackets."""
    text = ""
    for el in path:
        in_list = not isinstance(data, dict)
        data = data[el] if _has(data, el) else None
        if isinstance(el, int) and not isinstance(el, bool) and in_list:
            text += f"[{el}]"
        elif isinstance(el, str | int) and BRICK_NAME.match(str(el)):
            text += f".{el}" if text else str(el)
        else:
            text += f"[{el!r}]"
    return text


def _has(data: Any, key: Any) -> bool:
    if isinstance(data, dict):
        return key in data
    return isinstance(data, list) and isinstance(key, int) and 0 <= key < len(data)


def describe(value: Any) -> str:
    """A value as the user wrote it in YAML."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list | tuple):
        return "a list"
    return repr(value)


# --- pydantic's errors -------------------------------------------------------------------

_TYPES = {"string_type": "a string", "int_type": "an integer", "int_from_float": "an integer",
          "float_type": "a number", "bool_type": "true or false", "dict_type": "a mapping",
          "model_type": "a mapping", "model_attributes_type": "a mapping",
          "list_type": "a list", "tuple_type": "a list"}
_BOUNDS = {"greater_than": "more than", "greater_than_equal": "at least",
           "less_than": "less than", "less_than_equal": "at most"}


def keys_of(model: type[BaseModel]) -> list[str]:
    """The keys a model's fields are written with."""
    return [f.validation_alias if isinstance(f.validation_alias, str) else f.alias or name
            for name, f in model.model_fields.items()]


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


def _fields_at(root: Any, loc: Path_) -> list[str]:
    """The field names the model at ``loc`` (below the type ``root``) accepts."""
    t: Any = root
    for el in loc:
        t = _unwrap(t)
        if isinstance(t, type) and issubclass(t, BaseModel):
            by_key = dict(zip(keys_of(t), t.model_fields.values(), strict=True))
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
    return keys_of(t) if isinstance(t, type) and issubclass(t, BaseModel) else []


def _message(err: Any, root: Any) -> str:
    kind, value, ctx = err["type"], err.get("input"), err.get("ctx") or {}
    if kind == "value_error":
        return str(ctx.get("error", err["msg"]))
    if kind == "missing":
        return "required field is missing"
    if kind == "extra_forbidden":
        loc = _plain_loc(err["loc"])
        key, known = loc[-1], _fields_at(root, loc[:-1])
        close = difflib.get_close_matches(str(key), known, 1)
        hint = f", did you mean {close[0]!r}?" if close else ""
        return f"unknown field {key!r}{hint} (expected {', '.join(known)})" if known else \
            f"unknown field {key!r}"
    if kind in _TYPES:
        return f"expected {_TYPES[kind]}, got {describe(value)}"
    if kind == "too_short":
        return "must not be empty"
    if kind == "finite_number":
        return f"expected a finite number, got {describe(value)}"
    if kind in _BOUNDS:
        bound = next(iter(ctx.values()), "?")
        return f"must be {_BOUNDS[kind]} {bound}, got {describe(value)}"
    text = err["msg"]
    return text[:1].lower() + text[1:]


def _plain_loc(loc: Iterable[Any]) -> Path_:
    """A location as the file has it: without ``[key]`` markers and the ``[tag]`` of a
    union's branch (a brick's ``program``: ``[name]`` or ``[file]``)."""
    return tuple(el for el in loc if not (isinstance(el, str) and el.startswith("[")))


def convert(exc: ValidationError, root: Any) -> list[Problem]:
    """The problems of validating a ``root`` (a type): ``[key]`` markers and union tags
    dropped, the sub-paths of :class:`Problems` appended."""
    out: list[Problem] = []
    for err in exc.errors():
        loc = _plain_loc(err["loc"])
        error = (err.get("ctx") or {}).get("error")
        if err["type"] == "value_error" and isinstance(error, Problems):
            out += [(loc + sub, message) for sub, message in error.items]
        else:
            out.append((loc, _message(err, root)))
    return out


def unknown_brick(name: str, known: Iterable[str]) -> str:
    known = list(known)
    close = difflib.get_close_matches(name, known, 1)
    hint = f", did you mean {close[0]!r}?" if close else ""
    return f"unknown brick {name!r}{hint} (declared: {', '.join(known)})"
