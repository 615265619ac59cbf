"""Progress of long commands: a rich bar on a terminal, plain lines otherwise.

``madg generate``, ``madg train`` and ``madg run`` go through this module, so a run whose
output goes to a file or a pipe (``madg run > log``) still says what it is doing: one
line per stage, job or epoch, instead of nothing until the end.

    for job in progress(jobs, "study"):        # an iterable: one step per item
        ...
    with Progress("generate", total=10) as p:  # or explicit updates
        p.update(3, description="solving")
        p.log("epoch 1/10 ...")                # a line printed above the bar

On a terminal the bar redraws in place and :meth:`Progress.log` prints above it. Off a
terminal, a line ``description: done/total (elapsed)`` is printed when the description
changes, at each tenth of the total (or at every step) and at the end, and
:meth:`Progress.log` lines are printed as they come.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator, Sized
from typing import IO, Any, TypeVar

T = TypeVar("T")

__all__ = ["Progress", "is_terminal", "progress"]


def is_terminal(file: IO[str] | None = None) -> bool:
    """Whether ``file`` (default stdout) is an interactive terminal, as rich decides it
    (so FORCE_COLOR / TTY_COMPATIBLE and friends are honoured)."""
    from rich.console import Console

    return bool(Console(file=file if file is not None else sys.stdout).is_terminal)


class Progress:
    """The progress of one task: ``completed`` out of ``total`` units.

    Args:
        description: what is being done (shown before the count).
        total: number of units (None: unknown until an :meth:`update` gives it).
        info: extra text after the count (the bar) or after the line.
        file: where to write (default: stdout at construction).
        terminal: draw a rich bar (True) or print plain lines (False); default: whether
            ``file`` is a terminal.
        enabled: False shows nothing (``log`` lines are still printed).
        every_step: off a terminal, print a line at every update that moves the count
            (one per job, say), not only at each tenth.
    """

    def __init__(self, description: str, total: int | None = None, *, info: str = "",
                 file: IO[str] | None = None, terminal: bool | None = None,
                 enabled: bool = True, completed: int = 0, every_step: bool = False) -> None:
        self.file = file if file is not None else sys.stdout
        self.enabled = enabled
        self.terminal = is_terminal(self.file) if terminal is None else terminal
        self.description, self.total, self.completed, self.info = (description, total,
                                                                   completed, info)
        self.every_step = every_step
        self._t0 = time.perf_counter()
        # Off a terminal: the (description, tenth or step) of the last line printed.
        self._printed = (description, self._mark())
        self._bar: Any = None
        self._task: Any = None

    def __enter__(self) -> Progress:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Begin showing (a context manager does this)."""
        if not (self.enabled and self.terminal) or self._bar is not None:
            return
        from rich.console import Console
        from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
        from rich.progress import Progress as RichProgress

        self._bar = RichProgress(
            TextColumn("[bold]{task.description}"), BarColumn(),
            TextColumn("{task.completed}/{task.total}"), TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(), transient=False,
            console=Console(file=self.file, highlight=False),
        )
        self._bar.start()
        self._task = self._bar.add_task(self.description, total=self.total,
                                        completed=self.completed, info=self.info)

    def stop(self) -> None:
        """Stop showing (the final state stays on screen)."""
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def update(self, completed: int | None = None, *, advance: int = 0,
               total: int | None = None, description: str | None = None,
               info: str | None = None) -> None:
        """Set the count (``completed``) or move it on (``advance``), and optionally the
        total, the description and the extra text."""
        if completed is not None:
            self.completed = completed
        self.completed += advance
        if total is not None:
            self.total = total
        if description is not None:
            self.description = description
        if info is not None:
            self.info = info
        if not self.enabled:
            return
        if self.terminal:
            if self._bar is None:
                self.start()
            self._bar.update(self._task, completed=self.completed, total=self.total,
                             description=self.description, info=self.info)
            return
        if self._printed != (self.description, self._mark()):
            self._printed = (self.description, self._mark())
            self._line(self.line())

    def _mark(self) -> int:
        if self.every_step:
            return self.completed
        return 10 * self.completed // self.total if self.total else 0

    def line(self) -> str:
        """The plain line for the current state."""
        count = f"{self.completed}/{self.total}" if self.total is not None else str(
            self.completed)
        info = f" {self.info}" if self.info else ""
        return (f"{self.description}: {count}{info} "
                f"({time.perf_counter() - self._t0:.1f} s)")

    def log(self, line: str) -> None:
        """Print ``line`` (above the bar on a terminal)."""
        if self._bar is not None:
            self._bar.console.print(line, markup=False, highlight=False)
        else:
            self._line(line)

    def _line(self, line: str) -> None:
        print(line, file=self.file, flush=True)


def progress(items: Iterable[T] | int, description: str, *, total: int | None = None,
             file: IO[str] | None = None, terminal: bool | None = None,
             enabled: bool = True, every_step: bool = False) -> Iterator[T]:
    """Iterate over ``items`` (or ``range(items)`` for an int) showing the progress:
    a rich bar on a terminal, else a plain line at each tenth and at the end (at every
    item with ``every_step``).

    ``total`` defaults to ``len(items)`` where it has one."""
    seq: Iterable[Any] = range(items) if isinstance(items, int) else items
    if total is None and isinstance(seq, Sized):
        total = len(seq)
    with Progress(description, total, file=file, terminal=terminal, enabled=enabled,
                  every_step=every_step) as p:
        for item in seq:
            yield item
            p.update(advance=1)
