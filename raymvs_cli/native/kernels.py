"""Typed wrappers of the native CPU kernels (``src/*.c``): each checks its tensors' shapes,
element types, layout and device before a pointer is passed (``ValueError``, one line), then
calls the C function through :mod:`.abi`.

Three steps of a view's depth spend most of their time reading pixels at computed positions:
the coarse stage's cost volume (every source's features at 96 planes' homographies), the NCC
refinement's search (every source's grey levels at every pixel's depth offsets, then window
sums) and the NCC of the ray stage's samples (a window per sample and source). In eager PyTorch
each is a chain of whole-tensor operations, one pass over memory per operation. The C loops do
the same arithmetic (no fused multiply-adds; sums added in the same order) a few rows, planes or
rays at a time, in the CPU's cache, on threads of their own that do not spin: at 640x512 the
cost volume ~5x faster, the NCC search ~3x, the ray samples' NCC ~4x, a whole view ~1.5x
(benchmarks/RESULTS.md, 2026-12-23 (fa5ef3a)). The numbers are the PyTorch code's to float
rounding.

How the library is built and loaded, and ``RAYMVS_COMPILE``: :mod:`.build`.
"""

from __future__ import annotations

import ctypes

import torch

from . import abi
from .build import compile_mode, library

__all__ = ["compile_mode", "cost_volume", "library", "ncc_profile", "ray_ncc"]

_F32 = torch.float32


def _expect(
    what: str,
    name: str,
    t: object,
    shape: tuple[int, ...],
    dtype: torch.dtype = _F32,
    contiguous: bool = True,
) -> None:
    """Raise ``ValueError`` in one line unless ``t`` is a CPU tensor of ``dtype`` and ``shape``
    (and contiguous, where ``contiguous``)."""
    kind = f"{'a contiguous' if contiguous else 'a'} {str(dtype)[6:]} CPU tensor of shape {shape}"
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"native {what}: {name} must be {kind}, got {type(t).__name__}")
    if (
        t.device.type != "cpu"
        or t.dtype != dtype
        or tuple(t.shape) != shape
        or (contiguous and not t.is_contiguous())
    ):
        layout = "" if t.is_contiguous() else " non-contiguous"
        got = f"{str(t.dtype)[6:]}{layout} {tuple(t.shape)} on {t.device}"
        raise ValueError(f"native {what}: {name} must be {kind}, got {got}")


def _expect_dims(what: str, name: str, t: object, dims: int) -> tuple[int, ...]:
    """The shape of ``t``, a tensor of ``dims`` dimensions (else ``ValueError``)."""
    if not isinstance(t, torch.Tensor) or t.dim() != dims:
        got = f"{t.dim()} dimensions" if isinstance(t, torch.Tensor) else type(t).__name__
        raise ValueError(f"native {what}: {name} must be a tensor of {dims} dimensions, got {got}")
    return tuple(t.shape)


def _expect_int(what: str, name: str, value: object, low: int, high: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and low <= value <= high):
        raise ValueError(f"native {what}: {name} must be an int in [{low}, {high}], got {value!r}")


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
    """The variance volume of one reference (``src/cost_volume.c``).

    Args: ref (C, h, w) and src (S, C, hs, ws) float32 features, of any strides (they are
        copied channels-last, the kernel's layout); A (S, 3, 3), b (S, 3) contiguous float32:
        a reference pixel p at depth d lands at A p d + b in source s (homogeneous pixels);
        planes (D,) contiguous float32 depths; out: optional contiguous (D, h, w, C) float32
        tensor to write into. All on the CPU.
    Returns: (C, D, h, w) float32, channels-last in memory (a view of ``out``).
    """
    what = "cost volume"
    C, h, w = _expect_dims(what, "ref", ref, 3)
    S = _expect_dims(what, "src", src, 4)[0]
    hs, ws = src.shape[2:]
    D = _expect_dims(what, "planes", planes, 1)[0]
    _expect_int(what, "channels", C, 1, abi.MAX_CHANNELS)
    _expect(what, "ref", ref, (C, h, w), contiguous=False)
    _expect(what, "src", src, (S, C, hs, ws), contiguous=False)
    _expect(what, "A", A, (S, 3, 3))
    _expect(what, "b", b, (S, 3))
    _expect(what, "planes", planes, (D,))
    if out is None:
        out = torch.empty(D, h, w, C)
    else:
        _expect(what, "out", out, (D, h, w, C))
    rc = abi.call(
        lib, abi.COST_VOLUME, what,
        ref=ref.permute(1, 2, 0).contiguous(), src=src.permute(0, 2, 3, 1).contiguous(),
        A=A, b=b, planes=planes, out=out,
        S=S, C=C, D=D, h=h, w=w, hs=hs, ws=ws, threads=torch.get_num_threads(),
    )  # fmt: skip
    _check(rc, what)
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
    """The NCC search's scores (``src/ncc_search.c``) written into ``scores`` (n, H, W)
    float32 contiguous, at the pixels of the bands of ``band_rows`` rows that hold a ``valid``
    pixel, between the band's first and last such columns (the rest is left as it is).

    Args: ref (H, W), src (S, H, W) grey images; rays (S, 3, H, W), b (S, 3): a reference
        pixel at depth d lands at rays d + b in grid_sample's coordinates plus one
        (homogeneous); depth, span, inv_count, mean_r, std_r (H, W) as in
        ``photo_search.ncc_profile_dense``; offsets (n,) the t tried: all contiguous float32.
        valid (H, W) bool, of any strides (it is copied as bytes). All on the CPU.
    """
    what = "NCC search"
    S, H, W = _expect_dims(what, "src", src, 3)
    n = _expect_dims(what, "offsets", offsets, 1)[0]
    _expect_int(what, "sources", S, 1, abi.MAX_SOURCES)
    _expect_int(what, "radius", radius, 1, max(H, W))
    _expect_int(what, "top", top, 1, 2**31 - 1)  # top >= S: the mean of all
    _expect_int(what, "band_rows", band_rows, 1, 2**31 - 1)
    _expect(what, "scores", scores, (n, H, W))
    _expect(what, "src", src, (S, H, W))
    _expect(what, "rays", rays, (S, 3, H, W))
    _expect(what, "b", b, (S, 3))
    _expect(what, "offsets", offsets, (n,))
    image = {"ref": ref, "depth": depth, "span": span}
    image.update(inv_count=inv_count, mean_r=mean_r, std_r=std_r)
    for name, t in image.items():
        _expect(what, name, t, (H, W))
    _expect(what, "valid", valid, (H, W), torch.bool, contiguous=False)
    rc = abi.call(
        lib, abi.NCC_PROFILE, what,
        src=src, rays=rays, b=b, valid=valid.to(torch.uint8).contiguous(), offsets=offsets,
        n=n, scores=scores, S=S, H=H, W=W, radius=radius, top=top, min_var=min_var,
        band_rows=band_rows, threads=torch.get_num_threads(), **image,
    )  # fmt: skip
    _check(rc, what)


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
    """The ray samples' NCC of one reference (``src/ray_ncc.c``).

    Args: src (S, H, W) grey sources; A (S, 3, 3), b (S, 3): a reference pixel p at depth d
        lands at A p d + b in source s (homogeneous, grid_sample's coordinates); pix (R, P, 2)
        each ray's window pixels; depths (K, R); ref (R, P) the reference windows' grey levels
        minus their mean, ref_std (R,) their standard deviation: all contiguous float32 on the
        CPU. corners: the 4 window pixels (indices into P) whose projections decide whether a
        source sees the window; top, min_std as in ``ray_ncc.ray_ncc``.
    Returns: (K, R) float32 scores.
    """
    what = "ray NCC"
    S, H, W = _expect_dims(what, "src", src, 3)
    R, P, _ = _expect_dims(what, "pix", pix, 3)
    K = _expect_dims(what, "depths", depths, 2)[0]
    _expect_int(what, "sources", S, 1, abi.MAX_SOURCES)
    _expect_int(what, "window pixels", P, 1, abi.MAX_WINDOW)
    _expect_int(what, "top", top, 1, 2**31 - 1)  # top >= S: the mean of all
    if not (isinstance(corners, (list, tuple)) and len(corners) == 4):
        raise ValueError(f"native {what}: corners must be 4 window pixels, got {corners!r}")
    for corner in corners:
        _expect_int(what, "corners", corner, 0, P - 1)
    _expect(what, "src", src, (S, H, W))
    _expect(what, "A", A, (S, 3, 3))
    _expect(what, "b", b, (S, 3))
    _expect(what, "pix", pix, (R, P, 2))
    _expect(what, "depths", depths, (K, R))
    _expect(what, "ref", ref, (R, P))
    _expect(what, "ref_std", ref_std, (R,))
    out = torch.empty(K, R)
    c0, c1, c2, c3 = corners
    rc = abi.call(
        lib, abi.RAY_NCC, what,
        src=src, A=A, b=b, pix=pix, depths=depths, ref=ref, ref_std=ref_std, out=out,
        S=S, H=H, W=W, K=K, R=R, P=P, c0=c0, c1=c1, c2=c2, c3=c3, top=top, min_std=min_std,
        threads=torch.get_num_threads(),
    )  # fmt: skip
    _check(rc, what)
    return out
