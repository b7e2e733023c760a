"""A YAML file as plain data plus the line of every key and item, read within limits.

``Document.read(path)`` gives the data of a fleet or choreography file and, for any path
into it (keys and list indices), the line it is on; every problem is a
:class:`FleetError` (``FILE:LINE: FIELD: message``) collected in a :class:`FleetFileError`.

A fleet file is small; a hostile or broken one must not take the host down. Before
anything is built, one pass over the parser's events (libyaml's when installed: fast)
enforces the limits below and stops at the first one crossed, so a "billion laughs"
alias bomb, thousands of nested ``[`` or a fleet of 20,000 bricks is one line, at once:

- ``MAX_BYTES``: the file's size (read no further than that);
- ``MAX_DEPTH``: nesting of mappings and sequences;
- ``MAX_VALUES``: values after alias expansion (each alias counts as all it stands for);
- ``MAX_BRICKS``: items of the top-level ``bricks`` list.

A NUL or another control character is a YAML reader error, reported with its line.

The lines come from PyYAML's nodes, not from ruamel.yaml's line-tracking maps: ruamel.yaml
reads YAML 1.2 (``serve: yes`` would become a string, ``010`` ten, a behaviour change),
stops at the first duplicate key where this reports them all, and takes collections as
keys, so the walk over the nodes would stay, at twice the time per file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from .errors import FleetError, FleetFileError, Path_, Problem, field_text

MAX_BYTES = 256 * 1024
MAX_DEPTH = 32
MAX_VALUES = 100_000
MAX_BRICKS = 256
_EventLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's parser if present


# --- limits ---------------------------------------------------------------------------------


class _Frame:
    """A mapping or sequence being parsed: values so far, what the next node is."""

    __slots__ = ("anchor", "bricks", "items", "key", "mapping", "next_is_key", "values")

    def __init__(self, anchor: str | None, mapping: bool, bricks: bool) -> None:
        self.anchor, self.mapping, self.bricks = anchor, mapping, bricks
        self.values, self.items, self.next_is_key = 1, 0, True
        self.key: object = None


def check_limits(file: str, text: str) -> None:
    """FleetFileError for the first limit ``text`` crosses. YAML syntax errors are left to
    the composer, which reports them with its own (stable) messages."""
    sizes: dict[str, int] = {}  # anchor -> values it expands to
    stack: list[_Frame] = []
    total = 0

    def fail(event: yaml.Event, message: str) -> None:
        raise FleetFileError([FleetError(file, event.start_mark.line + 1, "", message)])

    def node(event: yaml.Event, values: int) -> None:
        """A complete node of ``values`` values: counted in its parent."""
        nonlocal total
        if not stack:
            return
        parent = stack[-1]
        parent.values += values
        if parent.mapping:
            if parent.next_is_key and isinstance(event, yaml.ScalarEvent):
                parent.key = event.value
            parent.next_is_key = not parent.next_is_key
        else:
            parent.items += 1
            if parent.bricks and parent.items > MAX_BRICKS:
                fail(event, f"more than {MAX_BRICKS} bricks (a fleet has at most "
                            f"{MAX_BRICKS}; split it into several fleets)")

    try:
        for event in yaml.parse(text, Loader=_EventLoader):
            if isinstance(event, yaml.CollectionStartEvent):
                if len(stack) >= MAX_DEPTH:
                    fail(event, f"nested more than {MAX_DEPTH} levels deep")
                top = stack[0] if len(stack) == 1 else None
                bricks = top is not None and top.mapping and not top.next_is_key \
                    and top.key == "bricks"
                stack.append(_Frame(event.anchor, isinstance(event, yaml.MappingStartEvent),
                                    bricks and isinstance(event, yaml.SequenceStartEvent)))
            elif isinstance(event, yaml.CollectionEndEvent):
                frame = stack.pop()
                if frame.anchor is not None:
                    sizes[frame.anchor] = frame.values
                node(event, frame.values)
            elif isinstance(event, yaml.ScalarEvent | yaml.AliasEvent):
                values = 1 if isinstance(event, yaml.ScalarEvent) else \
                    sizes.get(event.anchor, 1)
                if isinstance(event, yaml.ScalarEvent) and event.anchor is not None:
                    sizes[event.anchor] = 1
                total += values
                if total > MAX_VALUES:
                    fail(event, f"more than {MAX_VALUES} values once aliases are expanded "
                                "(an alias stands for all it refers to; a fleet file needs "
                                "few)")
                node(event, values)
    except yaml.MarkedYAMLError as e:
        # libyaml >= 0.2.5 stops a deep flow collection in its scanner, before the parser
        # emits the events counted above (PyYAML 6.0.5 wheels bundle it)
        if "nesting depth" in (e.problem or ""):
            mark = e.problem_mark or e.context_mark
            raise FleetFileError([FleetError(file, mark.line + 1 if mark else 1, "",
                                             f"nested more than {MAX_DEPTH} levels deep")]) \
                from None
    except yaml.YAMLError:
        return


def read_text(path: str | Path) -> str:
    """The file's text, at most MAX_BYTES of it; FleetFileError otherwise."""
    file = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_BYTES + 1)
    except OSError as e:
        raise FleetFileError([FleetError(file, None, "", f"cannot read: {e.strerror}")]) \
            from None
    if len(raw) > MAX_BYTES:
        raise FleetFileError([FleetError(file, raw.count(b"\n", 0, MAX_BYTES) + 1, "",
                                         f"the file is larger than {MAX_BYTES // 1024} KiB, "
                                         "the most a fleet file may be")])
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FleetFileError([FleetError(file, raw.count(b"\n", 0, e.start) + 1, "",
                                         "not a UTF-8 text file")]) from None


# --- YAML with line numbers -------------------------------------------------------------


class Document:
    """A YAML document as plain data plus the line of every key and item."""

    def __init__(self, file: str, data: Any, lines: dict[Path_, int],
                 errors: list[FleetError]) -> None:
        self.file, self.data, self.lines, self.errors = file, data, lines, errors

    @classmethod
    def read(cls, path: str | Path) -> Document:
        return cls.parse(str(path), read_text(path))

    @classmethod
    def parse(cls, file: str, text: str) -> Document:
        check_limits(file, text)
        lines: dict[Path_, int] = {(): 1}
        errors: list[FleetError] = []
        loader = None
        try:
            loader = yaml.SafeLoader(text)  # its reader refuses NUL and control characters
            node = loader.get_single_node()
            data = None if node is None else cls._build(loader, node, (), lines, errors, file,
                                                        set())
        except yaml.MarkedYAMLError as e:
            mark = e.problem_mark or e.context_mark
            message = e.problem or "invalid YAML"
            if e.context and e.context_mark and e.context_mark.line != mark.line:
                message += f" ({e.context} at line {e.context_mark.line + 1})"
            elif e.context:
                message = f"{e.context}: {message}"
            raise FleetFileError([FleetError(file, mark.line + 1, "",
                                             f"invalid YAML: {message}")]) from None
        except yaml.YAMLError as e:
            position = getattr(e, "position", 0) or 0
            line = text.count("\n", 0, position) + 1
            reason = str(e).splitlines()[0]  # e.g. unacceptable character #x0000: …
            raise FleetFileError([FleetError(file, line, "", f"invalid YAML: {reason}")]) \
                from None
        finally:
            if loader is not None:
                loader.dispose()
        return cls(file, data, lines, errors)

    @classmethod
    def _build(cls, loader: yaml.SafeLoader, node: yaml.Node, path: Path_,
               lines: dict[Path_, int], errors: list[FleetError], file: str,
               stack: set[int]) -> Any:
        if id(node) in stack:
            errors.append(FleetError(file, node.start_mark.line + 1, field_text(path),
                                     "an alias refers to itself"))
            return None
        if isinstance(node, yaml.MappingNode):
            loader.flatten_mapping(node)  # merge keys (<<)
            out: dict[Any, Any] = {}
            first: dict[Any, int] = {}
            stack.add(id(node))
            for key_node, value_node in node.value:
                line = key_node.start_mark.line + 1
                key = loader.construct_object(key_node, deep=True)
                if isinstance(key, list | dict | set):
                    errors.append(FleetError(file, line, field_text(path),
                                             "a key must be a plain value, not a collection"))
                    continue
                if key in first:
                    errors.append(FleetError(file, line, field_text((*path, key)),
                                             f"duplicate key {key!r} (first at line "
                                             f"{first[key]})"))
                    continue
                first[key] = line
                lines[(*path, key)] = line
                out[key] = cls._build(loader, value_node, (*path, key), lines, errors, file,
                                      stack)
            stack.discard(id(node))
            return out
        if isinstance(node, yaml.SequenceNode):
            items = []
            stack.add(id(node))
            for i, item in enumerate(node.value):
                lines[(*path, i)] = item.start_mark.line + 1
                items.append(cls._build(loader, item, (*path, i), lines, errors, file, stack))
            stack.discard(id(node))
            return items
        return loader.construct_object(node, deep=True)

    def line(self, path: Path_) -> int:
        for n in range(len(path), -1, -1):
            if path[:n] in self.lines:
                return self.lines[path[:n]]
        return 1

    def error(self, path: Path_, message: str) -> FleetError:
        return FleetError(self.file, self.line(path), field_text(path, self.data), message)

    def fail(self, problems: list[Problem]) -> FleetFileError:
        return FleetFileError([*self.errors, *(self.error(p, m) for p, m in problems)])
