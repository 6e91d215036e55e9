"""Terminal output shared by the commands: messages, tables, progress, JSON.

Respects ``NO_COLOR`` (no colour at all), ``-q`` (no progress, warnings only) and
``-v``. Human output goes to stderr when ``--json`` is active so that stdout carries
only the JSON document.
"""

from __future__ import annotations

import contextlib
import os
import sys

from rich.console import Console as _RichConsole
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from tracelab.data.jsonsafe import dumps, json_safe  # noqa: F401  (re-exported for the commands)


class Console:
    def __init__(self, quiet: int = 0, verbose: int = 0, json_mode: bool = False):
        self.quiet = quiet
        self.verbose = verbose
        self.json_mode = json_mode
        no_color = bool(os.environ.get("NO_COLOR"))
        self.err = _RichConsole(stderr=True, no_color=no_color, highlight=False, soft_wrap=True)
        self.out = self.err if json_mode else _RichConsole(no_color=no_color, highlight=False, soft_wrap=True)

    # messages -----------------------------------------------------------------
    def info(self, msg: str) -> None:
        if self.quiet <= 0:
            self.out.print(msg, markup=False)

    def debug(self, msg: str) -> None:
        if self.verbose > 0:
            self.err.print(msg, markup=False, style="dim")

    def warn(self, msg: str) -> None:
        if self.quiet < 2:
            self.err.print(f"warning: {msg}", markup=False, style="yellow")

    def error(self, msg: str) -> None:
        first = str(msg).strip().splitlines()[0] if str(msg).strip() else "error"
        self.err.print(f"error: {first}", markup=False, style="bold red")

    # structured output ---------------------------------------------------------
    def json(self, obj) -> None:
        sys.stdout.write(dumps(obj) + "\n")
        sys.stdout.flush()

    def table(self, title: str | None, columns: list[str], rows: list[list]) -> None:
        if self.quiet > 0:
            return
        t = Table(title=escape(title) if title else None, title_justify="left")
        for c in columns:
            t.add_column(escape(str(c)), overflow="fold")
        for r in rows:
            t.add_row(*[escape(_fmt(v)) for v in r])
        self.out.print(t)

    @contextlib.contextmanager
    def progress(self, description: str, total: float | None = None):
        """Context manager yielding ``advance(n=1)``; draws nothing when quiet or not a TTY."""
        if self.quiet > 0 or not self.err.is_terminal:
            yield lambda n=1: None
            return
        with Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(), console=self.err, transient=True) as p:
            task = p.add_task(description, total=total)
            yield lambda n=1: p.advance(task, n)


def _fmt(v) -> str:
    if isinstance(v, float):
        if v != v:
            return "-"
        if abs(v) >= 1000 or v == int(v):
            return f"{v:,.0f}" if abs(v) >= 1000 else f"{v:g}"
        return f"{v:.3g}"
    return str(v)
