"""Output: Rich progress bars on a terminal, plain log lines otherwise, nothing with --quiet."""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Iterator, TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

from .text import printable

T = TypeVar("T")

console = Console(stderr=False, highlight=False)
_state = {"quiet": False}


def set_quiet(quiet: bool) -> None:
    _state["quiet"] = quiet


def log(message: str) -> None:
    if not _state["quiet"]:
        # names in it come from users' files: their control characters escaped, the message's own lines kept
        console.print("\n".join(map(printable, message.split("\n"))), markup=False, highlight=False)


def _literal(value):
    return Text(printable(value)) if isinstance(value, str) else value


class PlainTable(Table):
    """A Rich table whose strings are shown as they are: a path or name holding `[/x]` or `[bold]` is text,
    not markup (which would raise, or swallow the name). Style a cell by passing a `Text` with a style."""

    def __init__(self, *headers, title=None, **kwargs):
        super().__init__(*map(_literal, headers), title=_literal(title), **kwargs)

    def add_column(self, header="", *args, **kwargs) -> None:
        super().add_column(_literal(header), *args, **kwargs)

    def add_row(self, *renderables, **kwargs) -> None:
        super().add_row(*map(_literal, renderables), **kwargs)


def print_table(table) -> None:
    if not _state["quiet"]:
        console.print(table)


class _RateColumn(ProgressColumn):
    def __init__(self, unit: str):
        super().__init__()
        self.unit = unit

    def render(self, task) -> Text:
        speed = task.finished_speed or task.speed
        return Text(f"{speed:.1f} {self.unit}/s" if speed else f"- {self.unit}/s")


class _Bar:
    """One progress task; `advance(n, **fields)` updates count and the free-form postfix (e.g. loss)."""

    def __init__(self, progress, task, total, description, unit, log_every_s):
        self._progress, self._task = progress, task
        self.total, self.description, self.unit = total, description, unit
        self.done = 0
        self._t0 = self._last = time.perf_counter()
        self._log_every_s = log_every_s
        self.postfix = ""

    def advance(self, n: int = 1, **fields) -> None:
        self.done += n
        if fields:
            self.postfix = " ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in fields.items())
        if self._progress is not None:
            self._progress.update(self._task, advance=n, postfix=self.postfix)
        elif not _state["quiet"]:
            now = time.perf_counter()
            if now - self._last >= self._log_every_s or (self.total and self.done >= self.total):
                self._last = now
                rate = self.done / max(now - self._t0, 1e-9)
                of = f"/{self.total}" if self.total else ""
                eta = f" eta {(self.total - self.done) / rate:.0f}s" if self.total and rate > 0 else ""
                print(f"{self.description}: {self.done}{of} {self.unit} {rate:.1f} {self.unit}/s{eta} "
                      f"{self.postfix}".rstrip(), flush=True)

    @property
    def rate(self) -> float:
        return self.done / max(time.perf_counter() - self._t0, 1e-9)


@contextmanager
def progress_bar(total: int | None, description: str, unit: str = "items", log_every_s: float = 10.0) -> Iterator[_Bar]:
    """A progress bar (items, rate, ETA) on a TTY; periodic plain lines otherwise; silent with --quiet."""
    if _state["quiet"] or not sys.stdout.isatty():
        yield _Bar(None, None, total, description, unit, log_every_s)
        return
    # descriptions name users' files: shown as text, not markup
    columns = [TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(), _RateColumn(unit),
               TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[postfix]}", markup=False)]
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task(description, total=total, postfix="")
        yield _Bar(progress, task, total, description, unit, log_every_s)
