"""Terminal output: rich tables and progress on a terminal, plain lines when piped."""

from __future__ import annotations

import sys
import textwrap
from collections.abc import Sequence

from rich.console import Console
from rich.markup import escape
from rich.table import Table

console = Console(stderr=False)
CELL_WIDTH = 60  # piped: a longer cell wraps onto the next lines of its column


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
    wrapped = [[textwrap.wrap(v, CELL_WIDTH, break_on_hyphens=False) or [""] for v in row]
               for row in cells]
    widths = [max(len(line) for row in wrapped for line in row[i])
              for i in range(len(columns))]
    print(title)
    for row in wrapped:  # a long cell (twelve bricks' names) goes on over more lines
        for n in range(max(len(c) for c in row)):
            print("  ".join((c[n] if n < len(c) else "").ljust(w)
                            for c, w in zip(row, widths, strict=True)).rstrip())
    sys.stdout.flush()


def say(text: str) -> None:
    if interactive():
        console.print(text, markup=False, highlight=False)
    else:
        print(text, flush=True)
