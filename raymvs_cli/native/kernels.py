"""Native CPU kernels for the depth stage's gather-bound loops (a speed trick for inference, not
another function).

Three steps of a view's depth spend most of their time reading pixels at computed positions:
the coarse stage's cost volume (every source's features at 96 planes' homographies), the NCC
refinement's search (every source's grey levels at every pixel's depth offsets, then window
sums) and the NCC of the ray stage's samples (a window per sample and source). In eager PyTorch
each is a chain of whole-tensor operations, one pass over memory per operation. The C loops in
``src/`` do the same arithmetic (no fused multiply-adds; sums added in the same order) a
few rows, planes or rays at a time, in the CPU's cache, on threads of their own that do not
spin: at 640x512 the cost volume ~5x faster, the NCC search ~3x, the ray samples' NCC ~4x, a
whole view ~1.5x (benchmarks/RESULTS.md, session 28). The numbers are the PyTorch code's to
float rounding.

The kernels are compiled once per machine with the C compiler found (``$CC``, ``cc``, ``gcc``
or ``clang``; about a second, logged) into ``~/.cache/raymvs/native`` (or ``$XDG_CACHE_HOME/raymvs/
native``), and loaded from there by every later run. Without a compiler, or if compiling fails,
the eager code runs (one warning, the same results to float rounding).

``RAYMVS_COMPILE`` chooses: ``auto`` (default: the native kernels where a compiler is found),
``0`` (never: the eager PyTorch code), ``1`` (always; a failure raises instead of falling back).
GPUs run the PyTorch code: their kernels are already large.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import torch

from ..core.geometry import relative_projection
from ..models.cost_volume import CostVolume

log = logging.getLogger(__name__)

MODES = ("auto", "0", "1")
"""Values of ``RAYMVS_COMPILE``."""

COMPILERS = ("cc", "gcc", "clang")
"""C compilers looked up on the PATH (after ``$CC``)."""

FLAGS = (
    "-O3",
    "-march=native",
    "-ffp-contract=off",  # no fused multiply-adds: the eager code's rounding
    "-fno-math-errno",  # sqrt and floor as instructions (they set no errno here anyway)
    "-fno-trapping-math",  # branch-free selects, so the row loops vectorise
    "-shared",
    "-fPIC",
    "-pthread",
)
"""How the kernels are compiled: for this machine's CPU (the cache is keyed on it)."""

SOURCES = ("cost_volume.c", "ncc_search.c", "ray_ncc.c")
"""The kernels' sources, in ``raymvs_cli/native/src/``."""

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
    """Where the compiled kernels are kept between runs (see the module docstring)."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "raymvs" / "native"


def library(device: torch.device | str = "cpu") -> ctypes.CDLL | None:
    """The compiled kernels for work on ``device``, or None where the eager code is to run:
    ``RAYMVS_COMPILE=0``, a GPU, no compiler, or a failed compilation (warned once; with
    ``RAYMVS_COMPILE=1`` the failure raises). Compiled at the first call on a machine, loaded
    from :func:`cache_dir` after."""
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


def _load() -> ctypes.CDLL:
    compiler = find_compiler()
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC, or install gcc or clang)")
    kernels = Path(__file__).with_name("src")
    sources = [kernels / name for name in SOURCES]
    key = hashlib.sha256()
    for part in (compiler, *FLAGS, platform.machine(), _cpu_flags()):
        key.update(part.encode() + b"\0")
    for src in sources + [kernels / name for name in HEADERS]:
        key.update(src.read_bytes())
    target = cache_dir() / f"raymvs_kernels_{key.hexdigest()[:20]}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        log.info("compiling the native kernels (once per machine) into %s", target.parent)
        # compiled beside the target and renamed into place: processes racing here each
        # write their own file, and none loads a half-written one
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
        os.close(fd)
        try:
            cmd = [compiler, *FLAGS, "-o", tmp, *map(str, sources), "-lm"]
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
            if done.returncode != 0:
                raise RuntimeError(f"{Path(compiler).name} failed: {done.stderr.strip()}")
            os.replace(tmp, target)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    lib = ctypes.CDLL(str(target))
    p, i, f = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
    lib.raymvs_cost_volume.argtypes = [p] * 6 + [i] * 8
    lib.raymvs_cost_volume.restype = i
    lib.raymvs_ncc_profile.argtypes = [p] * 11 + [i, p] + [i] * 5 + [f, i, i]
    lib.raymvs_ncc_profile.restype = i
    lib.raymvs_ray_ncc.argtypes = [p] * 8 + [i] * 11 + [f, i]
    lib.raymvs_ray_ncc.restype = i
    return lib


def _cpu_flags() -> str:
    """The CPU's feature flags (``-march=native`` builds for them), so that a cache folder
    shared by different machines holds one library per kind of CPU."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _ptr(t: torch.Tensor) -> ctypes.c_void_p:
    return ctypes.c_void_p(t.data_ptr())


def _check(rc: int, what: str) -> None:
    if rc == -2:
        raise MemoryError(f"native {what}: out of memory")
    if rc != 0:
        raise ValueError(f"native {what}: bad arguments (code {rc})")


def cost_volume(
    lib: ctypes.CDLL,
    ref: torch.Tensor,
    src: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    planes: torch.Tensor,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """The variance volume of one reference (``kernels/cost_volume.c``).

    Args: ref (C, h, w) and src (S, C, hs, ws) float32 features; A (S, 3, 3), b (S, 3): a
        reference pixel p at depth d lands at A p d + b in source s (homogeneous pixels);
        planes (D,) depths; out: optional contiguous (D, h, w, C) float32 tensor to write into.
    Returns: (C, D, h, w) float32, channels-last in memory (a view of ``out``).
    """
    C, h, w = ref.shape
    S, _, hs, ws = src.shape
    D = planes.shape[0]
    ref_hwc = ref.float().permute(1, 2, 0).contiguous()
    src_hwc = src.float().permute(0, 2, 3, 1).contiguous()
    A, b = A.float().contiguous(), b.float().contiguous()
    planes = planes.float().contiguous()
    if out is None:
        out = torch.empty(D, h, w, C)
    elif not (out.shape == (D, h, w, C) and out.is_contiguous() and out.dtype == torch.float32):
        raise ValueError(f"native cost volume: out must be a contiguous float32 {(D, h, w, C)}")
    rc = lib.raymvs_cost_volume(
        _ptr(ref_hwc), _ptr(src_hwc), _ptr(A), _ptr(b), _ptr(planes), _ptr(out),
        S, C, D, h, w, hs, ws, torch.get_num_threads(),
    )  # fmt: skip
    _check(rc, "cost volume")
    return out.permute(3, 0, 1, 2)


def ncc_profile(
    lib: ctypes.CDLL,
    scores: torch.Tensor,
    ref: torch.Tensor,
    src: torch.Tensor,
    rays: torch.Tensor,
    b: torch.Tensor,
    depth: torch.Tensor,
    span: torch.Tensor,
    valid: torch.Tensor,
    inv_count: torch.Tensor,
    mean_r: torch.Tensor,
    std_r: torch.Tensor,
    offsets: torch.Tensor,
    radius: int,
    top: int,
    min_var: float,
    band_rows: int,
) -> None:
    """The NCC search's scores (``kernels/ncc_search.c``) written into ``scores`` (n, H, W)
    float32 contiguous, at the pixels of the bands of ``band_rows`` rows that hold a ``valid``
    pixel, between the band's first and last such columns (the rest is left as it is).

    Args: ref (H, W), src (S, H, W) grey images; rays (S, 3, H, W), b (S, 3): a reference
        pixel at depth d lands at rays d + b in grid_sample's coordinates plus one
        (homogeneous); depth, span, inv_count, mean_r, std_r (H, W) as in
        ``photo_search.ncc_profile_dense``; valid (H, W) bool; offsets (n,) the t tried.
    """
    S, H, W = src.shape
    n = offsets.shape[0]
    if not (scores.is_contiguous() and scores.dtype == torch.float32):
        raise ValueError("native NCC search: scores must be float32 and contiguous")
    if scores.shape != (n, H, W):
        raise ValueError(f"native NCC search: scores {tuple(scores.shape)}, expected {(n, H, W)}")
    flat = [
        x.float().contiguous()
        for x in (ref, src, rays, b, depth, span, inv_count, mean_r, std_r, offsets)
    ]
    ref, src, rays, b, depth, span, inv_count, mean_r, std_r, offsets = flat
    valid8 = valid.to(torch.uint8).contiguous()
    rc = lib.raymvs_ncc_profile(
        _ptr(ref), _ptr(src), _ptr(rays), _ptr(b), _ptr(depth), _ptr(span), _ptr(valid8),
        _ptr(inv_count), _ptr(mean_r), _ptr(std_r), _ptr(offsets), n, _ptr(scores),
        S, H, W, radius, top, min_var, band_rows, torch.get_num_threads(),
    )  # fmt: skip
    _check(rc, "NCC search")


def ray_ncc(
    lib: ctypes.CDLL,
    src: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    pix: torch.Tensor,
    depths: torch.Tensor,
    ref: torch.Tensor,
    ref_std: torch.Tensor,
    corners: list[int],
    top: int,
    min_std: float,
) -> torch.Tensor:
    """The ray samples' NCC of one reference (``kernels/ray_ncc.c``).

    Args: src (S, H, W) grey sources; A (S, 3, 3), b (S, 3): a reference pixel p at depth d
        lands at A p d + b in source s (homogeneous, grid_sample's coordinates); pix (R, P, 2)
        each ray's window pixels; depths (K, R); ref (R, P) the reference windows' grey levels
        minus their mean, ref_std (R,) their standard deviation; corners: the 4 window pixels
        whose projections decide whether a source sees the window; top, min_std as in
        ``ray_ncc.ray_ncc``.
    Returns: (K, R) float32 scores.
    """
    S, H, W = src.shape
    R, P, _ = pix.shape
    K = depths.shape[0]
    flat = [x.float().contiguous() for x in (src, A, b, pix, depths, ref, ref_std)]
    out = torch.empty(K, R)
    rc = lib.raymvs_ray_ncc(
        *map(_ptr, flat), _ptr(out), S, H, W, K, R, P, *corners, top, min_std,
        torch.get_num_threads(),
    )  # fmt: skip
    _check(rc, "ray NCC")
    return out


class NativeCostVolume(CostVolume):
    """:class:`~.cost_volume.CostVolume` computed by the native kernel where it can be (the
    CPU, no gradients, the library at hand), by the PyTorch code otherwise: the same function
    (no parameters), swapped in for inference by ``inference.inference_layout``. Its volume is
    channels-last in memory, as the CPU's 3D U-Net takes it."""

    def forward(self, features, K, cam_from_world, hypotheses):
        lib = library(features.device)
        if lib is None or torch.is_grad_enabled() or features.shape[1] < 2:
            return super().forward(features, K, cam_from_world, hypotheses)
        B, V, C, h, w = features.shape
        S = V - 1
        D = hypotheses.shape[1]
        out = torch.empty(B, D, h, w, C)  # (B, C, D, h, w) channels-last
        for i in range(B):
            A, b = relative_projection(
                K[i, :1].expand(S, 3, 3),
                cam_from_world[i, :1].expand(S, 4, 4),
                K[i, 1:],
                cam_from_world[i, 1:],
            )
            cost_volume(lib, features[i, 0], features[i, 1:], A, b, hypotheses[i], out[i])
        return out.permute(0, 4, 1, 2, 3)
