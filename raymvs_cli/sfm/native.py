"""SfM's native stages in a child process, so that a native abort ends a run with one line.

COLMAP's native code can end the process it runs in: an exception thrown on one of its worker
threads (SQLite's "database or disk is full" while the extractor writes the database) calls
``std::terminate``, and glog's failure handler prints a native stack trace before the abort
(exit status 134). So the native stages of :data:`~raymvs_cli.sfm.child.STAGES` (feature
extraction, matching, guided matching, mapping, undistortion) run in a child process
(:mod:`raymvs_cli.sfm.child`, started with ``sys.executable``; one per SfM run,
:class:`NativeStages`), and :meth:`NativeStages.run` turns how a stage ended into its value or
one line:

- success: the stage's value; its progress events and log records reach ``progress`` and this
  process's loggers as they come;
- a Python exception in the child: a RaymvsError as it was raised, an OSError as an OSError,
  anything else as a RaymvsError naming the stage and the exception;
- a full disk (ENOSPC, EDQUOT, SQLite's "database or disk is full"), whether raised or aborted:
  ``DATABASE: no space left on the device while SfM wrote its database: free some space and
  rerun the command to resume`` (its model, the undistorted photos for mapping, undistortion);
- any other native abort: COLMAP's own ``what():`` line (or the signal that ended the child);
- a child ended by a stop signal (SIGINT, SIGTERM, SIGHUP: a Ctrl-C reaches the whole process
  group): :class:`~raymvs_cli.core.signals.Interrupted`, as if this process had got it.

A stop signal to this process raises there (:mod:`raymvs_cli.core.signals`) while it waits for
the child, which is then stopped (SIGTERM, SIGKILL after ``STOP_GRACE_S``) before the exception
goes on: the command ends with its usual line and status. A child whose parent is gone (even
killed) ends too: its stdin closes. The stages' markers are written in the parent once a stage
succeeded (``features.done``, ``matches.done``), so a rerun resumes. The child's stderr is
logged at debug level when a stage fails.

What isolation costs: one interpreter start per SfM run (numpy and pycolmap imported, no torch;
it overlaps the parent's reading of the photos), and a few milliseconds per stage for the
requests and events. Each stage logs at debug level its time and the part of it spent in the
stage itself. The environment variable ``RAYMVS_SFM_ISOLATION=0`` runs the stages in this
process instead (the same functions, arguments and log file: for measuring what isolation
costs, or for tests that patch the stages).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import selectors
import signal
import subprocess
import sys
import time
from contextlib import ExitStack
from dataclasses import asdict, is_dataclass
from pathlib import Path

from ..core.errors import RaymvsError
from ..core.progress import ProgressFn, no_progress
from ..core.signals import Interrupted
from .child import STAGES, STOP_SIGNALS, run_request

log = logging.getLogger(__name__)

ISOLATION_ENV = "RAYMVS_SFM_ISOLATION"
STOP_GRACE_S = 5.0
"""A child asked to stop (SIGTERM) that is still running after this long is killed."""
STDERR_KEPT = 65536
"""Bytes of the child's stderr kept (its end: the abort's lines)."""

_FULL_DISK = ("database or disk is full", "no space left on device", "disk quota exceeded")
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])  # the folder holding raymvs_cli


def isolated() -> bool:
    """Whether native stages run in a child process (unless ``RAYMVS_SFM_ISOLATION=0``)."""
    return os.environ.get(ISOLATION_ENV, "1").strip() != "0"


class NativeStages:
    """The native stages of one SfM run, in one child process (started on entering the block,
    so that its imports overlap the parent's work; ended on leaving it), or in this process
    when isolation is off. COLMAP's log goes to ``log_dir/colmap.log.*`` either way::

        with NativeStages(sfm_dir) as native:
            native.run("extract", progress, database=..., ...)
    """

    def __init__(self, log_dir: str | os.PathLike):
        self.log_dir = Path(log_dir)
        self.isolated = isolated()
        self._proc: subprocess.Popen | None = None
        self._log = ExitStack()  # COLMAP's log in this process, from the first stage on
        self._logging = False
        self._busy = False

    def __enter__(self) -> NativeStages:
        if self.isolated:
            self._start()
        return self

    def __exit__(self, *exc) -> None:
        if self._proc is not None:
            self._close()
        self._log.close()

    def run(self, stage: str, progress: ProgressFn = no_progress, **kwargs):
        """Run native ``stage`` of :data:`~raymvs_cli.sfm.child.STAGES` with ``kwargs`` (paths,
        JSON-able values, ``config`` an SfMConfig).

        Returns:
            the stage's value (paths as strings).
        Raises:
            RaymvsError, OSError, Interrupted: see the module docstring.
        """
        payload = json.dumps({"stage": stage, "kwargs": kwargs}, default=_jsonable)
        t0 = time.perf_counter()
        if self.isolated:
            value, seconds = self._run_child(stage, payload, progress)
        else:
            if not self._logging:
                from .colmap import colmap_log

                self._log.enter_context(colmap_log(self.log_dir / "colmap.log."))
                self._logging = True
            value, seconds = _run_here(stage, json.loads(payload), progress)
        log.debug(
            "SfM %s: %.3f s (%.3f s in the stage)",
            STAGES[stage][2],
            time.perf_counter() - t0,
            seconds,
        )
        return value

    # ---- the child process
    def _start(self) -> None:
        read_fd, write_fd = os.pipe()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [_PACKAGE_ROOT, env.get("PYTHONPATH")]))
        level = logging.getLogger("raymvs_cli").getEffectiveLevel()
        argv = [sys.executable, "-m", "raymvs_cli.sfm.child", str(write_fd), str(self.log_dir)]
        try:
            self._proc = subprocess.Popen(
                [*argv, str(level)],
                stdin=subprocess.PIPE,
                stderr=subprocess.PIPE,
                pass_fds=(write_fd,),
                env=env,
            )
        except BaseException:
            os.close(read_fd)
            raise
        finally:
            os.close(write_fd)
        self._events_fd = read_fd
        self._selector = selectors.DefaultSelector()
        self._selector.register(read_fd, selectors.EVENT_READ, "events")
        self._selector.register(self._proc.stderr, selectors.EVENT_READ, "stderr")
        self._pending = b""
        self._stderr = b""

    def _run_child(self, stage: str, payload: str, progress: ProgressFn):
        proc = self._proc
        self._busy = True
        try:
            proc.stdin.write(payload.encode("utf-8") + b"\n")
            proc.stdin.flush()
        except BrokenPipeError:  # the child has ended: its stderr says why
            pass
        outcome = self._pump(progress)
        self._busy = False
        if outcome is not None and "result" in outcome:
            return outcome["result"], outcome.get("seconds", 0.0)
        kwargs = json.loads(payload)["kwargs"]
        if outcome is not None:
            raise _raised(stage, kwargs, outcome["error"])
        proc.wait()
        text = self._stderr.decode("utf-8", "replace")
        if text.strip():
            log.debug("SfM %s: the child's stderr:\n%s", STAGES[stage][2], text.rstrip())
        code = proc.returncode
        if code < 0 and -code in STOP_SIGNALS:
            raise Interrupted(-code)
        raise _ended(stage, kwargs, code, text, self.log_dir)

    def _pump(self, progress: ProgressFn) -> dict | None:
        """Handle the child's events (and keep the end of its stderr) until the stage's result
        or error; None when the child ended first."""
        while self._selector.get_map():
            for key, _ in self._selector.select():
                data = os.read(key.fd, 65536)
                if not data:
                    self._selector.unregister(key.fileobj)
                elif key.data == "stderr":
                    self._stderr = (self._stderr + data)[-STDERR_KEPT:]
                else:
                    self._pending += data
                    *lines, self._pending = self._pending.split(b"\n")
                    for line in lines:
                        event = json.loads(line)
                        if "progress" in event:
                            progress(*event["progress"])
                        elif "log" in event:
                            name, level, message = event["log"]
                            logging.getLogger(name).log(level, "%s", message)
                        elif "result" in event or "error" in event:
                            return event
        return None

    def _close(self) -> None:
        """End the child: stdin closed when it is idle; SIGTERM when a stage is running (this
        process is stopping), SIGKILL after ``STOP_GRACE_S``."""
        proc = self._proc
        self._proc = None
        try:
            proc.stdin.close()
        except OSError:
            pass
        try:
            if self._busy and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            proc.wait(STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        finally:
            self._selector.close()
            proc.stderr.close()
            os.close(self._events_fd)


def run_stage(stage: str, log_dir: str | os.PathLike, progress: ProgressFn = no_progress, **kwargs):
    """One native stage in a child process of its own (:meth:`NativeStages.run`)."""
    with NativeStages(log_dir) as native:
        return native.run(stage, progress, **kwargs)


def _jsonable(value):
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if is_dataclass(value) and not isinstance(value, type):
        return asdict(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    raise TypeError(f"{type(value).__name__} cannot go to the SfM child process")


def _run_here(stage: str, request: dict, progress: ProgressFn):
    try:
        value, seconds = run_request(request, progress)
    except (RaymvsError, OSError):
        raise
    except Exception as exc:  # a full disk reads as one line here too
        if _is_full_disk(str(exc)):
            raise _full_disk(stage, request["kwargs"]) from exc
        raise
    return json.loads(json.dumps(value, default=_jsonable)), seconds


def _is_full_disk(text: str) -> bool:
    text = text.lower()
    return any(marker in text for marker in _FULL_DISK)


def _full_disk(stage: str, kwargs: dict) -> RaymvsError:
    _, _, _, writes, where = STAGES[stage]
    return RaymvsError(
        f"{kwargs.get(where, '')}: no space left on the device while SfM wrote {writes}: free "
        "some space and rerun the command to resume"
    )


def _raised(stage: str, kwargs: dict, error: dict) -> Exception:
    """The exception of an ``error`` event."""
    kind, message = error.get("type"), error.get("message", "")
    if kind == "RaymvsError":
        return RaymvsError(message)
    if error.get("errno") in (errno.ENOSPC, errno.EDQUOT) or _is_full_disk(message):
        return _full_disk(stage, kwargs)
    if "errno" in error:
        return OSError(error["errno"], error["strerror"], error["filename"])
    return RaymvsError(f"SfM {STAGES[stage][2]} failed: {kind}: {message}")


def _ended(stage: str, kwargs: dict, code: int, stderr: str, log_dir: Path) -> RaymvsError:
    """The error of a child that ended without an ``error`` event (a native abort, a signal)."""
    if _is_full_disk(stderr):
        return _full_disk(stage, kwargs)
    what = STAGES[stage][2]
    where = f"COLMAP log: {log_dir}"
    found = re.findall(r"what\(\):\s*(.+)", stderr)
    if found:
        return RaymvsError(f"SfM {what} aborted: {found[-1].strip()} ({where})")
    if code < 0:
        name = signal.Signals(-code).name
        hint = " (out of memory?)" if -code == signal.SIGKILL else ""
        return RaymvsError(
            f"SfM {what} was ended by {name}{hint}; finished work is kept: rerun the command "
            "to resume"
        )
    lines = [line.strip() for line in stderr.splitlines() if line.strip()]
    detail = f": {lines[-1]}" if lines else ""
    return RaymvsError(f"SfM {what} failed (exit status {code}{detail}; {where})")
