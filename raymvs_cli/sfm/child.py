"""The child process of SfM's native stages: ``python -m raymvs_cli.sfm.child FD LOG_DIR LEVEL``.

:class:`raymvs_cli.sfm.native.NativeStages` starts one for an SfM run and sends it the stages of
:data:`STAGES` one by one. Protocol:

- stdin: one JSON line per stage, ``{"stage", "kwargs"}``; its end (the parent done, or gone,
  even killed) ends the child, at once when a stage is running;
- file descriptor ``FD``: JSON lines, ``{"ready": true}`` once the modules are imported; then
  per stage ``{"progress": [task, done, total]}`` and ``{"log": [logger, level, message]}`` as
  they come, and ``{"result": value, "seconds": s}`` or ``{"error": {"type", "message", ...}}``;
- stderr: whatever native code prints (a native abort: ``what():`` and glog's stack trace),
  which the parent reads; stdout: the parent's.

A native abort ends the child without an event (SIGABRT); a stop signal ends it at once (the
default action: the parent reports the stop). The child imports no torch: ``config`` arrives as
the fields of an :class:`~raymvs_cli.config.SfMConfig`, read as attributes of a namespace.
COLMAP's log goes to ``LOG_DIR/colmap.log.<time>.<pid>`` (python records at ``LEVEL`` and
above go to the parent's loggers).
"""

from __future__ import annotations

import importlib
import inspect
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
import traceback
from contextlib import ExitStack
from pathlib import Path
from types import SimpleNamespace

from ..core.progress import ProgressFn

STAGES = {
    # stage: (module of raymvs_cli.sfm, function, what it is, what it writes, where it writes)
    "extract": ("matching", "extract_features", "feature extraction", "its database", "database"),
    "match": ("matching", "match_images", "matching", "its database", "database"),
    "guided": ("guided_matching", "rematch_guided", "guided matching", "its database", "database"),
    "unregistered": (
        "guided_matching",
        "rematch_unregistered",
        "guided matching",
        "its database",
        "database",
    ),
    "map": ("mapping", "map_images", "mapping", "its model", "out_dir"),
    "undistort": ("undistort", "undistort", "undistortion", "the undistorted photos", "out_dir"),
}
"""The native stages; each function takes JSON-able keyword arguments (paths as strings;
``config`` as a namespace; ``progress`` when it has that parameter) and returns a JSON-able
value (paths become strings)."""

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def stage_function(stage: str):
    module, function = STAGES[stage][:2]
    return getattr(importlib.import_module(f"raymvs_cli.sfm.{module}"), function)


def run_request(request: dict, progress: ProgressFn) -> tuple:
    """Run one request's stage in this process.

    Returns:
        (the stage's value, the seconds the stage took).
    """
    fn = stage_function(request["stage"])
    kwargs = dict(request["kwargs"])
    if "config" in kwargs:
        kwargs["config"] = SimpleNamespace(**kwargs["config"])
    if "progress" in inspect.signature(fn).parameters:
        kwargs["progress"] = progress
    t0 = time.perf_counter()
    value = fn(**kwargs)
    return value, time.perf_counter() - t0


def describe_error(exc: BaseException) -> dict:
    """An exception as the JSON of an ``error`` event."""
    error = {"type": type(exc).__name__, "message": str(exc)}
    if isinstance(exc, OSError):
        error |= {"errno": exc.errno, "strerror": exc.strerror, "filename": exc.filename}
    return error


class _Events:
    """The event pipe to the parent (thread-safe: COLMAP's callbacks may come from its
    threads)."""

    def __init__(self, fd: int):
        self._file = os.fdopen(fd, "w", encoding="utf-8")
        self._lock = threading.Lock()

    def send(self, **event) -> None:
        line = json.dumps(event, default=str) + "\n"
        with self._lock:
            self._file.write(line)
            self._file.flush()


class _Forward(logging.Handler):
    """Python log records of the child, sent to the parent's loggers."""

    def __init__(self, events: _Events):
        super().__init__()
        self.events = events

    def emit(self, record: logging.LogRecord) -> None:
        self.events.send(log=[record.name, record.levelno, record.getMessage()])


def _read_requests(requests: queue.Queue, busy: threading.Event) -> None:
    """Queue stdin's lines; at its end, None, or (a stage running: the parent is gone or
    stopping) end the process."""
    try:
        for line in sys.stdin.buffer:
            requests.put(line)
    except OSError:
        pass
    if busy.is_set():
        os._exit(1)
    requests.put(None)


def main(argv: list[str] | None = None) -> None:
    fd, log_dir, level = sys.argv[1:4] if argv is None else argv
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_DFL)
    events = _Events(int(fd))
    for stage in STAGES:
        stage_function(stage)
    for s in STOP_SIGNALS:  # importing pycolmap installed glog's SIGTERM handler
        signal.signal(s, signal.SIG_DFL)
    from .colmap import colmap_log

    logger = logging.getLogger("raymvs_cli")
    logger.setLevel(int(level))
    logger.addHandler(_Forward(events))
    logger.propagate = False
    requests: queue.Queue = queue.Queue()
    busy = threading.Event()
    reader = threading.Thread(target=_read_requests, args=(requests, busy), daemon=True)
    reader.start()
    events.send(ready=True)

    def progress(task, done, total) -> None:
        events.send(progress=[task, done, total])

    with ExitStack() as stack:
        logging_to_file = False
        while (line := requests.get()) is not None:
            if not logging_to_file:  # the first stage: the parent's folder exists now
                stack.enter_context(colmap_log(Path(log_dir) / "colmap.log."))
                logging_to_file = True
            busy.set()
            try:
                value, seconds = run_request(json.loads(line), progress)
                event = {"result": value, "seconds": seconds}
            except Exception as exc:  # noqa: BLE001 - the parent raises it
                traceback.print_exc()
                event = {"error": describe_error(exc)}
            busy.clear()  # before the parent hears of it (and may close stdin)
            events.send(**event)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # no teardown of pycolmap's globals: the stages' files are closed


if __name__ == "__main__":
    main()
