"""Terminal output: rich tables and progress on a terminal, plain lines when piped."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from rich.console import Console
from rich.markup import escape
from rich.table import Table

console = Console(stderr=False)


def interactive() -> bool:
    return sys.stdout.isatty()


def table(title: str, columns: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
    if interactive():
        t = Table(title=title)
        for c in columns:
            t.add_column(c)
        for r in rows:
            t.add_row(*(escape(str(v)) for v in r))
        console.print(t)
        return
    cells = [list(columns), *[[str(v) for v in r] for r in rows]]
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    print(title)
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)).rstrip())
    sys.stdout.flush()


def say(text: str) -> None:
    if interactive():
        console.print(text, markup=False, highlight=False)
    else:
        print(text, flush=True)
