"""Compiled CPU kernels for the depth stage's hot loops (a speed trick for inference, not another
function).

A loop body of many small tensor operations (the NCC search's per-depth step: a warp, three
window sums, a dozen elementwise operations) runs in eager PyTorch as one pass over memory per
operation. TorchInductor (``torch.compile``) fuses such a body into a few C++ loops whose values
stay in registers and cache: the NCC refinement of a 1600x1200 view runs ~1.35-1.4x faster, of
a 640x512 view ~1.5x (benchmarks/RESULTS.md, session 27). The numbers are the same to float
rounding.

The cost is a compilation: ~10-14 s per kernel and input shape (image width, number of sources)
the first time on a machine; afterwards the kernels load from the cache on disk
(``~/.cache/raymvs/torchinductor``, or ``$XDG_CACHE_HOME/raymvs/torchinductor``, or the user's
``TORCHINDUCTOR_CACHE_DIR``), ~3-5 s per process. It needs a C++ compiler (``g++``, ``c++`` or
``clang++`` on the PATH, or ``$CXX``); without one, or if compiling fails, the eager code runs
(one warning, the same results to float rounding).

``RAYMVS_COMPILE`` chooses: ``auto`` (default: compile on the CPU where a compiler is found and
the work is large enough to win the compilation back soon: the NCC search of images of at least
a megapixel, such as the default 1600x1200), ``0`` (never), ``1`` (compile at any size, e.g.
for a long run of small images; a failure raises instead of falling back). GPUs run the eager
code: their kernels are already large.
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import torch

log = logging.getLogger(__name__)

MODES = ("auto", "0", "1")
"""Values of ``RAYMVS_COMPILE``."""

COMPILERS = ("g++", "c++", "clang++")
"""C++ compilers TorchInductor can build CPU kernels with, looked up on the PATH."""

_failed: set[str] = set()
"""Kernels whose compilation failed in this process (they run eagerly from then on)."""


def compile_mode() -> str:
    """``RAYMVS_COMPILE`` (see the module docstring); an unknown value raises ``ValueError``."""
    mode = os.environ.get("RAYMVS_COMPILE", "auto").strip().lower() or "auto"
    if mode not in MODES:
        raise ValueError(f"RAYMVS_COMPILE must be one of {', '.join(MODES)}, got {mode!r}")
    return mode


def have_compiler() -> bool:
    """Whether a C++ compiler for TorchInductor's CPU kernels is on this machine."""
    cxx = os.environ.get("CXX")
    return any(shutil.which(c) for c in ((cxx,) if cxx else ()) + COMPILERS)


def cache_dir() -> Path:
    """Where compiled kernels are kept between runs (see the module docstring)."""
    if "TORCHINDUCTOR_CACHE_DIR" in os.environ:
        return Path(os.environ["TORCHINDUCTOR_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "raymvs" / "torchinductor"


def kernel(
    fn: Callable, device: torch.device, pays: bool = True, label: str | None = None
) -> Callable | None:
    """The compiled version of ``fn`` for work on ``device``, or None where the eager code is to
    run: ``RAYMVS_COMPILE=0``, a GPU, an earlier failure, or in ``auto`` mode no compiler or a
    caller that says the compilation would not pay for itself (``pays``: e.g. an image too
    small for its seconds of compilation to be won back within a view or two). Shapes are
    static: one compilation per input shape, cached on disk; the first call with each shape
    logs that it prepares the kernel ("for ``label``", default the function's name) and how
    long it took."""
    mode = compile_mode()
    if mode == "0" or device.type != "cpu" or _name(fn) in _failed:
        return None
    if mode == "auto" and not (pays and have_compiler()):
        return None
    return _announced(fn, _compiled(fn), label or fn.__name__)


def failed(fn: Callable, error: BaseException) -> None:
    """Record that compiling (or running) the compiled ``fn`` failed: with ``RAYMVS_COMPILE=1``
    re-raise, otherwise warn once and run ``fn`` eagerly from now on."""
    if compile_mode() == "1":
        raise error
    if _name(fn) not in _failed:
        _failed.add(_name(fn))
        first = str(error).strip().splitlines()[:1] or [type(error).__name__]
        log.warning(
            "compiled kernel %s unavailable (%s): running it eagerly (RAYMVS_COMPILE=0 skips "
            "the attempt)",
            _name(fn),
            first[0][:200],
        )


def _name(fn: Callable) -> str:
    return f"{fn.__module__}.{fn.__qualname__}"


@functools.cache
def _compiled(fn: Callable) -> Callable:
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(cache_dir()))
    return torch.compile(fn, dynamic=False)


_ready: set[tuple] = set()
"""(kernel, input shapes) already compiled or loaded in this process."""


def _announced(fn: Callable, compiled_fn: Callable, label: str) -> Callable:
    """``compiled_fn`` that says, at its first call with each set of input shapes, that it is
    being prepared (compiled, or loaded from the disk cache) and how long that took: seconds in
    which a progress bar would otherwise seem to hang."""

    def call(*args):
        key = (_name(fn),) + tuple(tuple(a.shape) for a in args if isinstance(a, torch.Tensor))
        if key in _ready:
            return compiled_fn(*args)
        log.info(
            "preparing the compiled kernel for %s (compiled once per machine and size, ~10 s; "
            "then loaded from %s)",
            label,
            os.environ.get("TORCHINDUCTOR_CACHE_DIR", cache_dir()),
        )
        start = time.perf_counter()
        out = compiled_fn(*args)
        _ready.add(key)
        log.info("compiled kernel for %s ready in %.1f s", label, time.perf_counter() - start)
        return out

    return call
