"""Building and loading the native kernels: the C compiler, the cache key, the compilation and
a load that trusts only this user's files.

The kernels are compiled at run time, once per machine, with the C compiler found (``$CC``,
``cc``, ``gcc`` or ``clang``) into :func:`cache_dir`, and loaded from there by every later run
through ``ctypes``. Without a compiler, or if compiling or loading fails, the PyTorch code runs
(one warning; the same results to float rounding).

Why at run time, and not at install time (a setuptools extension) or with
``torch.utils.cpp_extension``. Measured on the 2-core AMD EPYC VM (AVX2), gcc 12.2, torch 2.13
CPU, rounds alternated between the candidates:

- First-run cost. ``cc -O3 -march=native`` of the three sources: 1.7 / 2.2 / 2.0 s, once per
  machine and CPU (:func:`library` in an empty cache, beside other jobs: 2.6-3.3 s). The same
  sources with a CPython module's entry point (what a setuptools extension compiles): 2.9 / 2.8
  / 2.1 s, at install time instead. ``torch.utils.cpp_extension`` (a pybind11 binding that
  includes ``torch/extension.h``, plus the C objects): 44 / 51 / 27 s, and it needs a C++
  compiler, ``ninja`` and Python's headers where this needs ``cc`` alone.
- Every later process: :func:`library` with the library cached, 13-30 ms (5 rounds beside
  other jobs; ``cc --version`` ~6 ms of it, hashing the sources ~3-6 ms);
  ``cpp_extension.load`` of an extension already built, 0.29-0.38 s (it runs ``ninja`` to
  check the build, then imports it).
- The boundary, per call of ``raymvs_ray_ncc`` on an empty problem (the crossing alone; median
  of 5 rounds of 20,000 calls): ctypes 2.9 us with each tensor's ``data_ptr()`` taken per call
  (2.2 us with the pointers at hand), a CPython extension (METH_FASTCALL) 1.0 us, pybind11
  with tensor arguments 0.7 us. The checked wrappers of :mod:`.kernels` cost 58-78 us a call on
  tiny inputs beside other jobs, the same as wrappers without the checks (57-77 us, alternated).
  The 12-view tabletop example at 320 px makes 5 calls a view (a cost volume, an NCC search,
  three ray NCCs): a compiled binding would save ~10 us a view, out of more than a second.

So a compiled boundary saves nothing that shows, ``cpp_extension`` costs 30-50 s on a first run
and needs more tools, and an install-time build has two faults: ``-march=native`` at install
time builds for the machine that installs (a shared environment, or a wheel built on one CPU
and run on another, would then execute instructions the CPU may lack, where this cache is keyed
on the CPU that runs), and ``pip install .`` must still work without a compiler, so the
run-time fallback stays, with a second build path beside it. The run-time build keeps one build
path, builds for the CPU that runs (the flags below, the arithmetic unchanged) and costs ~2 s
once per machine.

A cached library is loaded only if its folder and the file are owned by this user and writable
by nobody else (a folder of this user's that others may write in is made private first, and
its libraries are rebuilt, as anything in it may have been replaced). A library of another
user's, a writable one, a link or one that fails to load is rebuilt into a fresh file (once:
if that does not load either, the PyTorch code runs). Where the cache folder is not this
user's, the library is compiled into a private temporary folder for the process.

``RAYMVS_COMPILE`` chooses: ``auto`` (default: the native kernels where a compiler is found),
``0`` (never: the PyTorch code), ``1`` (always; a failure raises instead of falling back).
GPUs run the PyTorch code: their kernels are already large.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import stat
import subprocess
import tempfile
import threading
from pathlib import Path

import torch

from . import abi

log = logging.getLogger(__name__)

MODES = ("auto", "0", "1")
"""Values of ``RAYMVS_COMPILE``."""

COMPILERS = ("cc", "gcc", "clang")
"""C compilers looked up on the PATH (after ``$CC``)."""

FLAGS = (
    "-O3",
    "-march=native",
    "-ffp-contract=off",  # no fused multiply-adds: the PyTorch code's rounding
    "-fno-math-errno",  # sqrt and floor as instructions (they set no errno here anyway)
    "-fno-trapping-math",  # branch-free selects, so the row loops vectorise
    "-shared",
    "-fPIC",
    "-pthread",
)
"""How the kernels are compiled: for this machine's CPU (the cache is keyed on it)."""

SRC = Path(__file__).with_name("src")
"""The kernels' sources."""

SOURCES = ("cost_volume.c", "ncc_search.c", "ray_ncc.c")
"""The files compiled, in :data:`SRC`."""

HEADERS = ("grid_sample.h", "parallel.h")
"""What they include from there (part of the cache key)."""

_lock = threading.Lock()
_state: dict[str, object] = {}
"""This process's library (``"lib"``), or the reason it is unavailable (``"failed"``)."""


def compile_mode() -> str:
    """``RAYMVS_COMPILE`` (see the module docstring); an unknown value raises ``ValueError``."""
    mode = os.environ.get("RAYMVS_COMPILE", "auto").strip().lower() or "auto"
    if mode not in MODES:
        raise ValueError(f"RAYMVS_COMPILE must be one of {', '.join(MODES)}, got {mode!r}")
    return mode


def find_compiler() -> str | None:
    """The C compiler to build the kernels with (``$CC`` first), or None."""
    cc = os.environ.get("CC")
    for name in ((cc,) if cc else ()) + COMPILERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def cache_dir() -> Path:
    """Where the compiled kernels are kept between runs: ``$XDG_CACHE_HOME/raymvs/native``,
    ``~/.cache/raymvs/native`` without it."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "raymvs" / "native"


def library(device: torch.device | str = "cpu") -> ctypes.CDLL | None:
    """The compiled kernels for work on ``device``, or None where the PyTorch code is to run:
    ``RAYMVS_COMPILE=0``, a GPU, no compiler, or a failed compilation or load (warned once;
    with ``RAYMVS_COMPILE=1`` the failure raises). Compiled at the first call on a machine,
    loaded from :func:`cache_dir` after."""
    mode = compile_mode()
    if mode == "0" or torch.device(device).type != "cpu":
        return None
    with _lock:
        if "lib" in _state:
            return _state["lib"]  # type: ignore[return-value]
        if "failed" in _state and mode != "1":
            return None
        try:
            lib = _load()
        except Exception as error:
            if mode == "1":
                raise
            _state["failed"] = error
            first = str(error).strip().splitlines()[:1] or [type(error).__name__]
            log.warning(
                "native kernels unavailable (%s): running the PyTorch code, which is slower "
                "(RAYMVS_COMPILE=0 skips the attempt)",
                first[0][:200],
            )
            return None
        _state["lib"] = lib
        return lib


def compiler_version(compiler: str) -> str:
    """The first line of ``compiler --version`` (in the cache key: an upgraded compiler builds
    anew); a compiler that cannot tell raises ``RuntimeError``."""
    name = Path(compiler).name
    try:
        done = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError) as error:
        raise RuntimeError(f"{name} --version failed: {error}") from error
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        said = done.stderr.strip().splitlines() or ["no output"]
        raise RuntimeError(f"{name} --version failed: {said[0]}")
    return lines[0].strip()


def cpu_features() -> str:
    """The CPU's architecture and feature flags (``-march=native`` builds for them), so that a
    cache folder shared by different machines holds one library per kind of CPU: on Linux the
    flags of ``/proc/cpuinfo``, on macOS ``machdep.cpu.features`` and ``leaf7_features``
    (Intel) or the ``hw.optional`` keys set (Apple silicon); elsewhere, or where these are
    not to be read, the machine and the CPU's brand string."""
    machine = platform.machine()
    system = platform.system()
    if system == "Linux":
        flags = _cpuinfo("flags", "Features")
        if flags:
            return f"{machine} {flags}"
    elif system == "Darwin":
        flags = _sysctl("-n", "machdep.cpu.features", "machdep.cpu.leaf7_features")
        if not flags:
            listed = _sysctl("hw.optional").splitlines()
            flags = " ".join(
                sorted(k for k, _, v in (x.partition(":") for x in listed) if v.strip() == "1")
            )
        if flags:
            return f"{machine} {flags}"
    return f"{machine} {_brand()}"


def library_path(compiler: str) -> Path:
    """Where the library built by ``compiler`` for this CPU is cached: its name is the hash
    of the compiler (path and version), the flags, the CPU's features and the sources."""
    key = hashlib.sha256()
    parts = (compiler, compiler_version(compiler), *FLAGS, cpu_features())
    for part in parts:
        key.update(part.encode() + b"\0")
    for name in SOURCES + HEADERS:
        key.update((SRC / name).read_bytes() + b"\0")
    return cache_dir() / f"raymvs_kernels_{key.hexdigest()[:20]}.so"


def _load() -> ctypes.CDLL:
    compiler = find_compiler()
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC, or install gcc or clang)")
    target = library_path(compiler)
    folder = _private_folder(target.parent)
    if folder is None:  # another user's folder: this process's own copy, in a folder of its own
        log.warning(
            "the cache folder %s is not this user's: compiling the native kernels for this "
            "process only (set XDG_CACHE_HOME to a folder of your own)",
            target.parent,
        )
        private = Path(tempfile.mkdtemp(prefix="raymvs-native-"))
        try:
            _compile(compiler, private / target.name)
            return _open(private / target.name)
        finally:  # a loaded library stays mapped without its file
            shutil.rmtree(private, ignore_errors=True)
    fresh = folder == "made private" or not _trusted(target)
    if fresh:
        if os.path.lexists(target):
            log.info("not loading %s (another user's, writable by others, or a link)", target)
        _compile(compiler, target)
    try:
        return _open(target)
    except (OSError, AttributeError) as error:
        if fresh:
            raise
        log.info("the cached native kernels do not load (%s): compiling them again", error)
    _compile(compiler, target)
    return _open(target)


def _open(path: Path) -> ctypes.CDLL:
    """The library at ``path`` with its functions' signatures (:func:`.abi.bind`)."""
    lib = ctypes.CDLL(str(path))
    abi.bind(lib)
    return lib


def _compile(compiler: str, target: Path) -> None:
    """Compile the kernels into ``target``: into a new file beside it, renamed into place, so
    that processes racing here each write their own file and none loads a half-written one."""
    log.info("compiling the native kernels (once per machine) into %s", target.parent)
    fd, tmp = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        cmd = [compiler, *FLAGS, "-o", tmp, *(str(SRC / name) for name in SOURCES), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        if done.returncode != 0:
            raise RuntimeError(f"{Path(compiler).name} failed: {done.stderr.strip()}")
        os.chmod(tmp, 0o755)  # the linker's mode follows the umask, which may let others write
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _uid() -> int | None:
    """This process's user id (None where the OS has none: no ownership to check)."""
    return os.getuid() if hasattr(os, "getuid") else None


def _owned(st: os.stat_result) -> bool:
    uid = _uid()
    return uid is None or st.st_uid == uid


def _private_folder(folder: Path) -> str | None:
    """Create ``folder`` (mode 0700) where it is missing. ``"private"``: this user's and
    writable by nobody else; ``"made private"``: this user's, and was writable by its group or
    by all (now it is not; what it holds is not to be trusted); None: another user's."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = os.stat(folder)
    if not _owned(st):
        return None
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        os.chmod(folder, stat.S_IMODE(st.st_mode) & ~(stat.S_IWGRP | stat.S_IWOTH))
        log.info("%s was writable by others: made private, its kernels are rebuilt", folder)
        return "made private"
    return "private"


def _trusted(path: Path) -> bool:
    """Whether ``path`` is a file (not a link) of this user's that nobody else may write."""
    try:
        st = os.lstat(path)
    except OSError:
        return False
    return (
        stat.S_ISREG(st.st_mode) and _owned(st) and not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)
    )


def _cpuinfo(*keys: str) -> str:
    """The value of the first line of ``/proc/cpuinfo`` that starts with one of ``keys``."""
    try:
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            if line.startswith(keys):
                return line.partition(":")[2].strip()
    except OSError:
        pass
    return ""


def _sysctl(*args: str) -> str:
    """``sysctl``'s output, or "" where it fails."""
    try:
        done = subprocess.run(["sysctl", *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return ""
    return done.stdout.strip() if done.returncode == 0 else ""


def _brand() -> str:
    """The CPU's brand string where one is to be had, and ``platform.processor()``."""
    system = platform.system()
    if system == "Linux":
        brand = _cpuinfo("model name", "Hardware", "CPU part")
    elif system == "Darwin":
        brand = _sysctl("-n", "machdep.cpu.brand_string")
    elif system == "Windows":
        brand = os.environ.get("PROCESSOR_IDENTIFIER", "")
    else:
        brand = _sysctl("-n", "hw.model")
    return f"{brand} {platform.processor()}".strip()
