"""The C functions of ``src/*.c`` as ctypes calls them: every parameter by name, C type and, for
a pointer, the element type of the tensor it points into, in the order of the C prototypes.

Each signature is written here once: :func:`bind` gives it to the loaded library, :func:`call`
passes the arguments by name, so that no call depends on counting positions. The wrappers of
:mod:`.kernels` check the tensors' shapes before they call; :func:`call` checks once more, for
every pointer, that it comes from a contiguous CPU tensor of the declared element type, and for
every ``int`` that it fits in 32 bits (ctypes would wrap a larger one around silently).
"""

from __future__ import annotations

import ctypes
from typing import NamedTuple

import torch


class Param(NamedTuple):
    """One parameter of a C function."""

    name: str
    ctype: type
    """``c_void_p`` for a pointer, ``c_int`` or ``c_float`` for a scalar."""
    dtype: torch.dtype | None = None
    """A pointer's element type (``const float *``: float32); None for a scalar."""


class Function(NamedTuple):
    """A C function of the library: its symbol and parameters (all return ``int``: 0 on
    success, -1 on bad arguments, -2 when memory runs out)."""

    symbol: str
    params: tuple[Param, ...]


def _f32(name: str) -> Param:
    return Param(name, ctypes.c_void_p, torch.float32)


def _u8(name: str) -> Param:
    return Param(name, ctypes.c_void_p, torch.uint8)


def _int(name: str) -> Param:
    return Param(name, ctypes.c_int)


def _float(name: str) -> Param:
    return Param(name, ctypes.c_float)


COST_VOLUME = Function(
    "raymvs_cost_volume",
    (
        _f32("ref"),  # (h, w, C)
        _f32("src"),  # (S, hs, ws, C)
        _f32("A"),  # (S, 3, 3)
        _f32("b"),  # (S, 3)
        _f32("planes"),  # (D,)
        _f32("out"),  # (D, h, w, C), written
        _int("S"),
        _int("C"),
        _int("D"),
        _int("h"),
        _int("w"),
        _int("hs"),
        _int("ws"),
        _int("threads"),
    ),
)
"""``src/cost_volume.c``."""

NCC_PROFILE = Function(
    "raymvs_ncc_profile",
    (
        _f32("ref"),  # (H, W)
        _f32("src"),  # (S, H, W)
        _f32("rays"),  # (S, 3, H, W)
        _f32("b"),  # (S, 3)
        _f32("depth"),  # (H, W)
        _f32("span"),  # (H, W)
        _u8("valid"),  # (H, W)
        _f32("inv_count"),  # (H, W)
        _f32("mean_r"),  # (H, W)
        _f32("std_r"),  # (H, W)
        _f32("offsets"),  # (n,)
        _int("n"),
        _f32("scores"),  # (n, H, W), written
        _int("S"),
        _int("H"),
        _int("W"),
        _int("radius"),
        _int("top"),
        _float("min_var"),
        _int("band_rows"),
        _int("threads"),
    ),
)
"""``src/ncc_search.c``."""

RAY_NCC = Function(
    "raymvs_ray_ncc",
    (
        _f32("src"),  # (S, H, W)
        _f32("A"),  # (S, 3, 3)
        _f32("b"),  # (S, 3)
        _f32("pix"),  # (R, P, 2)
        _f32("depths"),  # (K, R)
        _f32("ref"),  # (R, P)
        _f32("ref_std"),  # (R,)
        _f32("out"),  # (K, R), written
        _int("S"),
        _int("H"),
        _int("W"),
        _int("K"),
        _int("R"),
        _int("P"),
        _int("c0"),
        _int("c1"),
        _int("c2"),
        _int("c3"),
        _int("top"),
        _float("min_std"),
        _int("threads"),
    ),
)
"""``src/ray_ncc.c``."""

FUNCTIONS = (COST_VOLUME, NCC_PROFILE, RAY_NCC)
"""Every function the library exports; :func:`bind` requires all of them."""

MAX_CHANNELS = 256
"""Feature channels the cost volume takes at most (``MAX_CHANNELS`` in cost_volume.c)."""

MAX_SOURCES = 64
"""Sources the NCC kernels take at most (ncc_search.c, ``MAX_SOURCES`` in ray_ncc.c)."""

MAX_WINDOW = 1024
"""Pixels of a ray's window at most (``MAX_WINDOW`` in ray_ncc.c)."""


def bind(lib: ctypes.CDLL) -> None:
    """Give every function of :data:`FUNCTIONS` its parameter and return types; a missing
    symbol raises ``AttributeError`` (a library of other sources: not to be used)."""
    for fn in FUNCTIONS:
        c_fn = getattr(lib, fn.symbol)
        c_fn.argtypes = [p.ctype for p in fn.params]
        c_fn.restype = ctypes.c_int


def call(lib: ctypes.CDLL, fn: Function, what: str, **args: object) -> int:
    """``fn`` called with ``args`` by parameter name; returns its code. A pointer takes a
    contiguous CPU tensor of its element type, an ``int`` a Python int of 32 bits, a ``float`` a
    Python number: anything else raises ``ValueError`` before any pointer is made. A missing or
    unknown name raises ``TypeError``."""
    if args.keys() != {p.name for p in fn.params}:
        names = [p.name for p in fn.params]
        raise TypeError(f"{fn.symbol} takes {', '.join(names)}; got {', '.join(args)}")
    values = []
    for p in fn.params:
        value = args[p.name]
        if p.dtype is not None:
            if not (
                isinstance(value, torch.Tensor)
                and value.dtype == p.dtype
                and value.device.type == "cpu"
                and value.is_contiguous()
            ):
                raise ValueError(
                    f"native {what}: {p.name} must be a contiguous {str(p.dtype)[6:]} CPU tensor"
                )
            value = value.data_ptr()
        elif p.ctype is ctypes.c_int and not (
            isinstance(value, int) and not isinstance(value, bool) and -(2**31) <= value < 2**31
        ):
            raise ValueError(f"native {what}: {p.name} must be a 32-bit int, got {value!r}")
        elif p.ctype is ctypes.c_float and (
            isinstance(value, bool) or not isinstance(value, (int, float))
        ):
            raise ValueError(f"native {what}: {p.name} must be a float, got {value!r}")
        values.append(value)
    return getattr(lib, fn.symbol)(*values)
