"""The C allocator: keep freed memory in the process instead of handing it back at once.

torch's CPU tensors come from the C library's ``malloc``. The depth stage allocates and frees
thousands of tensors of 0.1-100 MB per view (a band's warps, a chunk's ray features, the cost
volume's slices). glibc serves blocks above a threshold with a fresh ``mmap`` and returns them
at ``free``, and it trims the top of its heap whenever 128 KB or more lie free there, so each new
tensor's pages are faulted in from the kernel again: ~150,000 page faults per 640x512 view
(benchmarks/RESULTS.md, the entry "page faults, an allocation-free NCC search"), each a trip
through the kernel, slower still in a virtual machine. With a high ``mmap`` threshold and trim
threshold the freed blocks stay in the heap and the next tensor of that size reuses pages that
are already mapped (~10,000 faults per view).

The cost: the process keeps up to its peak use mapped until it exits (the peak itself does not
change), which a reconstruction reaches at every view anyway.

:func:`keep_freed_memory` runs before torch loads (``core.runtime.prepare_process``). It leaves the
allocator alone when the user tuned it (``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``,
``MALLOC_TOP_PAD_`` or ``GLIBC_TUNABLES``), and where the C library is not glibc (macOS, musl,
Windows).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

MMAP_THRESHOLD = 1 << 30
"""Blocks at least this large still get their own ``mmap`` (1 GiB: larger than any tensor of
the depth stage at 1600x1200)."""
TRIM_THRESHOLD = (1 << 31) - 1
"""Free memory at the top of the heap is handed back to the kernel only beyond this (2 GiB)."""

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
_USER_SETTINGS = (
    "MALLOC_MMAP_THRESHOLD_",
    "MALLOC_TRIM_THRESHOLD_",
    "MALLOC_TOP_PAD_",
    "GLIBC_TUNABLES",
)


def keep_freed_memory() -> bool:
    """Raise glibc's ``mmap`` and trim thresholds for this process (see the module docstring)
    unless the user set the allocator's own variables or the C library is not glibc. Returns
    whether raymvs's setting is in effect."""
    if not sys.platform.startswith("linux") or any(k in os.environ for k in _USER_SETTINGS):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        # gnu_get_libc_version: glibc only (musl has a mallopt that ignores these settings)
        mallopt, _ = libc.mallopt, libc.gnu_get_libc_version
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # the trim threshold first: setting either fixes both (glibc stops adapting them)
    return bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) and mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    )
