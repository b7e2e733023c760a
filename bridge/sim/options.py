"""A ``sim:`` link's options as a fleet file gives them (light: no simulator code)."""

from __future__ import annotations

from pathlib import Path
from urllib.parse import parse_qsl, urlencode


def with_absolute_programs(url: str, base: Path | None) -> str:
    """``url`` with the paths of its ``program`` option made absolute from ``base`` (a fleet
    file's directory), so that a bridge started elsewhere finds them."""
    head, _, query = url.partition("?")
    if base is None or "program=" not in query:
        return url
    pairs = [(k, ",".join(str((base / Path(p.strip()).expanduser()).absolute())
                          if p.strip() else p for p in v.split(",")) if k == "program" else v)
             for k, v in parse_qsl(query)]
    return f"{head}?{urlencode(pairs, safe='/,:')}"
