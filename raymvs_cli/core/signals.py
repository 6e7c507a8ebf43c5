"""Clean stops: SIGINT, SIGTERM and SIGHUP end a command the way Ctrl-C does.

Job schedulers (``timeout``, ``docker stop``, Slurm, systemd) stop a job with SIGTERM, a closed
terminal sends SIGHUP. While :func:`handle_stop_signals` is active, each of them raises
:class:`Interrupted` in the main thread, so the command unwinds like Ctrl-C: atomic writers drop
their temporary files, the work folder stays resumable, the CLI prints one line and exits with
128 + the signal number.

Two details make this hold everywhere:

- Importing pycolmap installs glog's failure-signal handler, which takes SIGTERM over (and
  prints a native stack trace); :func:`reclaim` puts ours back and is called right after that
  import (a no-op when no command is running, so library users keep their own handlers).
- Python runs signal handlers between bytecodes only: during a long C++ call (a pycolmap
  matching or mapping step) the exception waits for the call to return. A watcher thread wakes
  on the signal (``signal.set_wakeup_fd``) and, if the command has not ended ``grace`` seconds
  later, prints the same line and ends the process with the same status. Every file raymvs
  writes is written atomically and every stage checks its inputs on resume, so ending there
  leaves nothing a rerun would read half-written.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
MESSAGE = "interrupted ({name}): finished work is kept; rerun the command to resume"


class Interrupted(KeyboardInterrupt):
    """A stop signal arrived (a KeyboardInterrupt, so code that cleans up on Ctrl-C runs)."""

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)

    @property
    def exit_code(self) -> int:
        """128 + the signal number, as a shell reports a process ended by that signal."""
        return 128 + self.signum


def stop_message(signum: int) -> str:
    return MESSAGE.format(name=signal.Signals(signum).name)


def _raise(signum: int, frame) -> None:
    raise Interrupted(signum)


_active: dict = {}


def reclaim() -> None:
    """Put raymvs's handlers back (after a library such as pycolmap replaced them)."""
    if _active and threading.current_thread() is threading.main_thread():
        for s in STOP_SIGNALS:
            signal.signal(s, _raise)


def _watch(read_fd: int, finished: threading.Event, grace: float) -> None:
    while not finished.is_set():
        try:
            data = os.read(read_fd, 64)
        except OSError:
            return
        stops = [b for b in data if b in {int(s) for s in STOP_SIGNALS}]
        if not stops or finished.wait(grace):
            continue
        sys.stderr.write(stop_message(stops[0]) + "\n")
        sys.stderr.flush()
        os._exit(128 + stops[0])


@contextmanager
def handle_stop_signals(grace: float = 5.0) -> Iterator[None]:
    """Within the block, the stop signals raise :class:`Interrupted` (see the module docstring).
    Main thread only; previous handlers are restored on exit."""
    if threading.current_thread() is not threading.main_thread() or _active:
        yield
        return
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    finished = threading.Event()
    old_wakeup = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    watcher = threading.Thread(
        target=_watch, args=(read_fd, finished, grace), name="raymvs-stop-signals", daemon=True
    )
    _active["on"] = True
    try:
        for s in STOP_SIGNALS:
            signal.signal(s, _raise)
        watcher.start()
        yield
    finally:
        finished.set()
        _active.clear()
        signal.set_wakeup_fd(old_wakeup)
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        os.close(write_fd)  # the watcher's read returns 0 bytes and it ends
        watcher.join(timeout=1.0)
        os.close(read_fd)
