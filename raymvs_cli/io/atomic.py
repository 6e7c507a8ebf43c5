"""Atomic file writes: write to a temporary file beside the target, then ``os.replace`` it.

A reader (or a resumed run) never sees a half-written file: either the old content or the new
one is on disk. The temporary file keeps the real suffix (``.{name}.tmp-XXXX{suffix}``) so
writers that choose the format by extension (cv2, open3d, torch) behave as for the real path.
"""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ..core.errors import RaymvsError

# mkstemp creates files with mode 0600; give the final file the usual umask-based mode instead.
_UMASK = os.umask(0)
os.umask(_UMASK)
_FILE_MODE = 0o666 & ~_UMASK


@contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it onto ``path`` when the block succeeds.

    Parent directories are created. If the block raises, the temporary file is removed and the
    exception propagates; ``path`` is left untouched.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{path.name}.tmp-", suffix=path.suffix, dir=path.parent
        )
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise  # the CLI's "disk full, rerun to resume" message
        raise RaymvsError(f"{path}: cannot write ({exc.strerror or exc})") from exc
    os.close(fd)
    tmp = Path(tmp_name)
    os.chmod(tmp, _FILE_MODE)
    try:
        yield tmp
        if not tmp.exists():
            raise RaymvsError(f"{path}: the writer produced no file")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_write(path) as tmp:
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        except OSError as exc:
            if exc.filename is None:  # name the file (a full disk says nothing else)
                raise OSError(exc.errno, exc.strerror, str(path)) from None
            raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8, ``\\n`` line endings) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_save_torch(path: str | os.PathLike, obj: Any) -> None:
    """``torch.save(obj)`` to ``path`` atomically (torch is imported only here)."""
    import torch

    with atomic_write(path) as tmp:
        torch.save(obj, tmp)
