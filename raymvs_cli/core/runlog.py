"""The run's own log file, ``WORK/raymvs.log``: everything raymvs logs during a run, at DEBUG.

A failed run leaves this file to attach to a bug report: it starts with who made the run (the
command line, raymvs's version, the weights' digest, the device, the thread count and the
versions of the libraries that compute) and ends with the error that stopped it. The terminal
shows INFO and up as before; the file gets DEBUG too. Appended to, run after run.
"""

from __future__ import annotations

import logging
import platform
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Any

LOG_NAME = "raymvs.log"
LIBRARIES = ("torch", "pycolmap", "open3d", "numpy", "opencv-python-headless")


def library_versions() -> dict[str, str]:
    """Installed versions of the libraries the results depend on (not imported to find out)."""
    versions = {"python": platform.python_version()}
    for name in LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def run_identity() -> dict[str, Any]:
    """raymvs's version, the platform, the CPU thread count torch uses and library versions."""
    from .. import __version__

    identity: dict[str, Any] = {
        "raymvs": __version__,
        "platform": platform.platform(),
        "versions": library_versions(),
    }
    if "torch" in sys.modules:
        identity["torch_threads"] = sys.modules["torch"].get_num_threads()
    return identity


@contextmanager
def run_log(work_dir: Path, identity: dict[str, Any]) -> Iterator[Path]:
    """Log the block's records of the ``raymvs_cli`` loggers, DEBUG and up, to
    ``work_dir / raymvs.log``, headed by ``identity``; an exception leaving the block is
    written there too (then raised on)."""
    path = Path(work_dir) / LOG_NAME
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setLevel(logging.DEBUG)
    handler.setFormatter(
        logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%Y-%m-%d %H:%M:%S")
    )
    logger = logging.getLogger("raymvs_cli")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    own = logging.getLogger(__name__)
    try:
        for key, value in identity.items():
            own.debug("%s: %s", key, value)
        yield path
    except BaseException as exc:
        record = own.makeRecord(
            own.name,
            logging.ERROR,
            __file__,
            0,
            "run stopped: %s: %s",
            (type(exc).__name__, exc),
            None,
        )
        handler.handle(record)  # the file only: the terminal shows the error once, itself
        raise
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
        handler.close()
