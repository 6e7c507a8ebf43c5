"""The progress callback the library reports to (the CLI draws it; tests may record it).

A stage calls ``progress(task, done, total)`` whenever it advances: ``task`` is a short label
("SfM: registering images"), ``done`` the units finished so far and ``total`` the expected count
(``None`` when unknown). A call with ``done == total`` finishes the task.
"""

from __future__ import annotations

from collections.abc import Callable

ProgressFn = Callable[[str, int, "int | None"], None]


def no_progress(task: str, done: int, total: int | None) -> None:
    """The default callback: report nothing."""
