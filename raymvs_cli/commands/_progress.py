"""A rich progress display behind the library's ``progress(task, done, total)`` callback."""

from __future__ import annotations

from types import TracebackType

from rich.progress import TaskID

from ..core.console import make_progress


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
