"""Console helpers shared by the CLI commands: one rich console, progress bars, logging setup.

Library code never prints; it logs with ``logging.getLogger(__name__)`` and accepts an optional
``progress`` callback. The CLI owns the handlers and the progress display.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from types import TracebackType
from typing import TypeVar

from rich.console import Console
from rich.logging import RichHandler
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

console = Console(stderr=True)
"""Progress, log lines and errors: stderr."""
out = Console()
"""Results a command prints (its summary table): stdout."""
T = TypeVar("T")
_quiet = False


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    """Route library logging to the rich console (warnings only when ``quiet``)."""
    global _quiet
    _quiet = quiet
    level = logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO)
    handler = RichHandler(console=console, show_path=False, show_time=False, markup=False)
    handler.setLevel(level)  # a run's log file may take DEBUG records from raymvs_cli loggers
    logging.basicConfig(level=level, handlers=[handler], format="%(message)s", force=True)


def make_progress() -> Progress:
    """A rich progress bar with count, elapsed and remaining time."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=_quiet,
        transient=False,
    )


def track(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Iterate with a progress bar (silent with --quiet)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with make_progress() as progress:
        task = progress.add_task(description, total=total)
        for item in items:
            yield item
            progress.advance(task)


@contextmanager
def status(message: str) -> Iterator[None]:
    """A spinner for work without a known length."""
    if _quiet:
        yield
        return
    with console.status(message):
        yield


class RichProgress:
    """Context manager: one progress bar per task label (spinner-like while total is None)."""

    def __init__(self) -> None:
        self._progress = make_progress()
        self._tasks: dict[str, TaskID] = {}

    def __enter__(self) -> RichProgress:
        self._progress.__enter__()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._progress.__exit__(exc_type, exc, tb)

    def __call__(self, task: str, done: int, total: int | None) -> None:
        if task not in self._tasks:
            self._tasks[task] = self._progress.add_task(task, total=total)
        self._progress.update(self._tasks[task], completed=done, total=total)
