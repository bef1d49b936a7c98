"""Output: Rich progress bars on a terminal, plain log lines otherwise, nothing with --quiet.

Off a terminal (a log file, a pipe, CI) nothing is wrapped: Rich would fold a line at 80 columns, cutting
a file name in two, so that `grep` on the log misses it. Tables are laid out at their own width there.
"""

from __future__ import annotations

import shlex
import sys
import time
from contextlib import contextmanager
from typing import Iterator, TypeVar

from rich.console import Console
from rich.measure import Measurement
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
        console.print("\n".join(map(printable, message.split("\n"))), markup=False, highlight=False,
                      soft_wrap=not console.is_terminal)


def _literal(value, keep_lines: bool = False):
    if not isinstance(value, str):
        return value
    return Text("\n".join(map(printable, value.split("\n"))) if keep_lines else printable(value))


class PlainTable(Table):
    """A Rich table whose strings are shown as they are: a path or name holding `[/x]` or `[bold]` is text,
    not markup (which would raise, or swallow the name). Style a cell by passing a `Text` with a style."""

    def __init__(self, *headers, title=None, **kwargs):
        # headers and titles are the program's own text, whose line breaks are meant; cells may hold users' names
        super().__init__(title=_literal(title, True), **kwargs)
        for header in headers:
            self.add_column(header)

    def add_column(self, header="", *args, **kwargs) -> None:
        super().add_column(_literal(header, True), *args, **kwargs)

    def add_row(self, *renderables, **kwargs) -> None:
        super().add_row(*map(_literal, renderables), **kwargs)


def print_table(table, whole: bool = False) -> None:
    """The table at the terminal's width (or the width asked for: COLUMNS, or a console made with one);
    off a terminal with no width asked for, or `whole` (cells that must stay whole, such as paths), at
    the table's own width, so that no cell is folded or cut (Rich caps a print's width at its console's,
    hence a console of that width)."""
    if _state["quiet"]:
        return
    asked = getattr(console, "_width", None) is not None
    if not whole and (console.is_terminal or asked):
        console.print(table)
        return
    natural = Measurement.get(console, console.options.update(width=1 << 16), table).maximum
    wide = Console(file=console.file, width=max(natural, console.width) if console.is_terminal else natural,
                   highlight=False, force_terminal=console.is_terminal, soft_wrap=True)
    wide.print(table)


# Stages that continue a killed run with --resume (predict: over folders, videos or several images).
RESUMABLE = {"cache-features": "", "train": "", "boxfill": "", "train-demo-model": "",
             "predict": " (folders, videos or several images)"}


def interrupted(args: list[str]) -> str:
    """The line for Ctrl-C: for a resumable stage, the command that continues it."""
    command = next((a for a in args if not a.startswith("-")), "")
    if command not in RESUMABLE:
        return "interrupted"
    again = list(args) if "--resume" in args else [*args, "--resume"]
    return f"interrupted; continue where it stopped{RESUMABLE[command]} with: moca3d {shlex.join(again)}"


class _RateColumn(ProgressColumn):
    def __init__(self, unit: str):
        super().__init__()
        self.unit = unit

    def render(self, task) -> Text:
        worked, elapsed = task.fields.get("worked", 0), task.elapsed or 0.0
        return Text(f"{worked / elapsed:.1f} {self.unit}/s" if worked and elapsed > 0 else f"- {self.unit}/s")


class _Bar:
    """One progress task; `advance(n, worked=None, **fields)` updates the count, the free-form postfix (e.g.
    loss) and, with `worked`, how many of the `n` items were work (the rest skipped: already done, no boxes):
    the rate counts the work only, so that a run skipping everything shows no rate rather than a huge one."""

    def __init__(self, progress, task, total, description, unit, log_every_s):
        self._progress, self._task = progress, task
        self.total, self.description, self.unit = total, description, unit
        self.done = self.worked = 0
        self._t0 = self._last = time.perf_counter()
        self._log_every_s = log_every_s
        self.postfix = ""

    def advance(self, n: int = 1, worked: int | None = None, **fields) -> None:
        self.done += n
        self.worked += n if worked is None else worked
        if fields:
            self.postfix = " ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in fields.items())
        if self._progress is not None:
            self._progress.update(self._task, advance=n, postfix=self.postfix, worked=self.worked)
        elif not _state["quiet"]:
            now = time.perf_counter()
            if now - self._last >= self._log_every_s or (self.total and self.done >= self.total):
                self._last = now
                rate = self.rate
                of = f"/{self.total}" if self.total else ""
                speed = f" {rate:.1f} {self.unit}/s" if self.worked else ""
                eta = f" eta {(self.total - self.done) / rate:.0f}s" if self.total and rate > 0 else ""
                print(f"{self.description}: {self.done}{of} {self.unit}{speed}{eta} {self.postfix}".rstrip(),
                      flush=True)

    @property
    def rate(self) -> float:
        """Items of work per second (0 before any)."""
        return self.worked / max(time.perf_counter() - self._t0, 1e-9)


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
        task = progress.add_task(description, total=total, postfix="", worked=0)
        yield _Bar(progress, task, total, description, unit, log_every_s)
