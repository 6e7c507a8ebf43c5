"""One run per folder: an advisory lock on a work / output folder.

``folder_lock(folder, what)`` holds an exclusive ``flock`` on ``folder/.raymvs.lock`` for the
duration of a run and writes the holder's pid, host, start time and command line into it. A
second run on the same folder fails at once with one line naming the holder. The kernel drops
the lock when its process ends in any way (SIGKILL included), so a lock file left by a killed
run is simply taken over, with a warning naming the run that left it.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..core.errors import RaymvsError

log = logging.getLogger(__name__)
LOCK_NAME = ".raymvs.lock"


def _holder(text: str) -> dict:
    try:
        data = json.loads(text)
        return data if isinstance(data, dict) else {}
    except ValueError:
        return {}


def _describe(holder: dict) -> str:
    parts = [f"pid {holder.get('pid', '?')}"]
    if holder.get("host"):
        parts.append(f"on {holder['host']}")
    if holder.get("started"):
        parts.append(f"since {holder['started']}")
    if holder.get("command"):
        parts.append(f"({holder['command']})")
    return " ".join(parts)


@contextmanager
def folder_lock(folder: str | os.PathLike, what: str = "work folder") -> Iterator[Path]:
    """Hold the lock of ``folder`` (created if missing) within the block.

    Raises RaymvsError when another process holds it.
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise RaymvsError(f"{folder}: cannot lock the {what} ({exc.strerror or exc})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(os.pread(fd, 4096, 0).decode("utf-8", "replace"))
            raise RaymvsError(
                f"{folder}: the {what} is in use by another raymvs run ({_describe(holder)}); "
                "wait for it to finish or use another folder"
            ) from None
        previous = _holder(os.pread(fd, 4096, 0).decode("utf-8", "replace"))
        if previous.get("pid") not in (None, os.getpid()):
            log.warning(
                "%s: taking over the lock left by a run that ended without releasing it (%s)",
                folder,
                _describe(previous),
            )
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "command": " ".join(sys.argv[:1] and [Path(sys.argv[0]).name, *sys.argv[1:]]),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        try:
            yield folder / LOCK_NAME
        finally:
            os.ftruncate(fd, 0)  # a clean end leaves an empty lock file: nothing to take over
    finally:
        os.close(fd)  # releases the flock
