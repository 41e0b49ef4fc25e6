"""Progress of long work (datasets, training, evaluation, recording, replay, export): one reporter.

On a terminal (stderr) a rich progress bar with the latest status line. Into a pipe or a file (CI,
`2> train.log`) the status lines themselves, the first and the last always and in between at most
one per `every` of the total or per `period_s`, so a log stays short and readable. Silent under
`lvd -q` (`set_quiet`). A caller that passes its own `report` callable gets every line,
unthrottled, as before the bar (the tests; a caller that files the lines elsewhere).

It lives in `vehicle`, the lowest package, because every layer above has long work to report
(perception.train, bridge.sim, replay) and none may import a package above it.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from types import TracebackType
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # rich is imported when a reporter starts: `lvd ecu-sim` on a small bench never pays for it
    from rich.console import Console
    from rich.progress import Progress as RichProgress
    from rich.progress import TaskID

Report = Callable[[str], None]
EVERY = 0.05  # a plain line at least every 5 % of the total...
PERIOD_S = 5.0  # ... or every 5 s, whichever comes first

_quiet = False  # `lvd -q`: no progress output from any reporter


def set_quiet(quiet: bool) -> None:
    """Silence (or not) every reporter and `say` of this process (the CLI's -q/--quiet)."""
    global _quiet
    _quiet = quiet


def is_quiet() -> bool:
    return _quiet


def say(line: str) -> None:
    """One line of progress outside a count (a summary, a resumed run) on stderr, unless quiet."""
    if not _quiet:
        print(line, file=sys.stderr, flush=True)


class Progress:
    """`total` items (or seconds; None: unknown) of work called `what`, reported as they complete.

    Use as a context manager (the bar is drawn between enter and exit); `advance`/`update` count the
    work and may carry a status line; `say` prints a line that is not rate-limited."""

    def __init__(
        self,
        what: str,
        total: float | None = None,
        *,
        report: Report | None = None,
        console: Console | None = None,
        quiet: bool | None = None,
        every: float = EVERY,
        period_s: float = PERIOD_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.what = what
        self.total = total
        self.completed = 0.0
        self.every = every
        self.period_s = period_s
        self._report = report
        self._quiet = _quiet if quiet is None else quiet
        self._console = console
        self._clock = clock
        self._bar: RichProgress | None = None
        self._task: TaskID | None = None
        self._printed: tuple[float, float] | None = None  # (completed, clock) at the last plain line

    @property
    def mode(self) -> str:
        """ "quiet", "report" (the caller's callable), "bar" or "plain" (once entered)."""
        if self._quiet:
            return "quiet"
        if self._report is not None:
            return "report"
        return "bar" if self._bar is not None else "plain"

    def __enter__(self) -> Progress:
        if self._quiet or self._report is not None:
            return self
        console = self._output()
        if console.is_terminal:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(
                TextColumn(self.what, markup=False),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                TextColumn("{task.fields[status]}", markup=False),  # "[dataset 3/40] ..." is no markup
                console=console,
            )
            self._task = self._bar.add_task(self.what, total=self.total, status="")
            self._bar.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def advance(self, n: float = 1, line: str | None = None) -> None:
        """`n` more done; `line` (if any) is the status text."""
        self.update(self.completed + n, line)

    def update(self, completed: float, line: str | None = None, *, total: float | None = None) -> None:
        """`completed` done in all; `line` (if any) is the status text; `total` a total learnt late."""
        self.completed = completed
        if total is not None:
            self.total = total
        if self._quiet:
            return
        if self._report is not None:
            if line is not None:
                self._report(line)
        elif self._bar is not None and self._task is not None:
            if line is None:
                self._bar.update(self._task, completed=completed, total=self.total)
            else:
                self._bar.update(self._task, completed=completed, total=self.total, status=line)
        elif line is not None and self._due():
            self._write(line)

    def say(self, line: str) -> None:
        """A line outside the count (resumed, a summary), never rate-limited; above the bar on a terminal."""
        if self._quiet:
            return
        if self._report is not None:
            self._report(line)
        elif self._bar is not None:
            from rich.text import Text

            self._bar.console.print(Text(line))
        else:
            self._write(line)

    def _output(self) -> Console:
        if self._console is None:
            from rich.console import Console

            self._console = Console(file=sys.stderr)
        return self._console

    def _write(self, line: str) -> None:
        # plain text as it is: rich's print would wrap a long line at 80 columns in a pipe
        out = self._output().file
        out.write(line + "\n")
        out.flush()

    def _due(self) -> bool:
        """Whether a plain line is due: the first, the last, `every` of the total or `period_s` on."""
        now = self._clock()
        last = self._printed
        due = (
            last is None
            or (self.total is not None and self.completed >= self.total)
            or (self.total is not None and self.completed - last[0] >= self.every * self.total)
            or now - last[1] >= self.period_s
        )
        if due:
            self._printed = (self.completed, now)
        return due


__all__ = ["Progress", "Report", "is_quiet", "say", "set_quiet"]
