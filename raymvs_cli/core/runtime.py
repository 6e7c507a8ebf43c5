"""Process settings that must be made before torch loads, in one explicit call.

:func:`prepare_process` sets how idle OpenMP threads wait (:func:`raymvs_cli.core.threads.
short_spin`) and how the C allocator keeps freed memory (:func:`raymvs_cli.core.memory.
keep_freed_memory`). The command line (``raymvs``) and the Python API's ``reconstruct`` call it
first; a program that imports raymvs's modules itself calls it before importing torch. Importing
``raymvs_cli`` changes nothing in the process.
"""

from __future__ import annotations

from .memory import keep_freed_memory
from .threads import short_spin

_done: dict[str, bool] = {}


def prepare_process() -> dict[str, bool]:
    """Apply both settings once per process (later calls return the first result): whether the
    short spin and the allocator thresholds are in effect (the user's own settings, a non-glibc
    C library or an already loaded torch leave them off)."""
    if not _done:
        _done["short_spin"] = short_spin()
        _done["keep_freed_memory"] = keep_freed_memory()
    return dict(_done)
