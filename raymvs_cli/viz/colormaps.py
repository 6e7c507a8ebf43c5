"""False-colour pictures of depth maps and errors (pure numpy; PNG writers at the end).

- :func:`colorize_depth`: ``turbo`` colour map, near = dark blue, far = dark red, invalid = black.
- :func:`colorize_error`: green (0) -> yellow -> red (``>= max_err``), non-finite = black; works
  on any shape, so it also colours point clouds by their distance errors (DTU-style figures).

The colour maps are 256-entry lookup tables taken from matplotlib once (lazily).
"""

from __future__ import annotations

import os
from functools import cache

import numpy as np


@cache
def _lut(name: str) -> np.ndarray:
    """(256, 3) uint8 lookup table of a matplotlib colour map."""
    from matplotlib import colormaps

    rgba = colormaps[name](np.linspace(0.0, 1.0, 256))
    return np.round(rgba[:, :3] * 255).astype(np.uint8)


def _apply_lut(t: np.ndarray, ok: np.ndarray, name: str) -> np.ndarray:
    idx = np.zeros(t.shape, dtype=np.int64)
    idx[ok] = np.clip(np.round(t[ok] * 255), 0, 255).astype(np.int64)
    out = _lut(name)[idx]
    out[~ok] = 0
    return out


def depth_valid(depth: np.ndarray) -> np.ndarray:
    """Pixels with a depth: finite and > 0."""
    d = np.asarray(depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > 0)


def colorize_depth(
    depth: np.ndarray,
    valid: np.ndarray | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
) -> np.ndarray:
    """(H, W) depth -> uint8 (H, W, 3) RGB.

    Args:
        depth: depth map (any shape).
        valid: bool mask of the same shape (default: finite and > 0); invalid pixels are black.
        vmin, vmax: depth mapped to the ends of the colour map (default: the 2nd and 98th
            percentiles of the valid depths, so a few outliers do not flatten the picture).
    """
    d = np.asarray(depth, dtype=np.float64)
    ok = depth_valid(d) if valid is None else (np.asarray(valid, dtype=bool) & np.isfinite(d))
    if not np.any(ok):
        return np.zeros(d.shape + (3,), dtype=np.uint8)
    lo = float(np.percentile(d[ok], 2)) if vmin is None else float(vmin)
    hi = float(np.percentile(d[ok], 98)) if vmax is None else float(vmax)
    if hi <= lo:
        hi = lo + max(abs(lo) * 1e-6, 1e-12)
    return _apply_lut((d - lo) / (hi - lo), ok, "turbo")


def colorize_error(err: np.ndarray, max_err: float) -> np.ndarray:
    """Errors (any shape) -> uint8 RGB (shape + (3,)): 0 green, ``max_err`` and above red.

    Non-finite errors (no ground truth / no prediction) are black.
    """
    if not max_err > 0:
        raise ValueError(f"colorize_error: max_err must be positive, got {max_err}")
    e = np.abs(np.asarray(err, dtype=np.float64))
    return _apply_lut(e / float(max_err), np.isfinite(e), "RdYlGn_r")


def depth_error_map(
    pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None
) -> np.ndarray:
    """(H, W) float64 ``|pred - gt|`` at valid GT pixels, ``nan`` elsewhere."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"depth_error_map: pred {pred.shape} != gt {gt.shape}")
    ok = depth_valid(gt)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    err = np.full(gt.shape, np.nan)
    err[ok] = np.abs(pred[ok] - gt[ok])
    err[ok & ~np.isfinite(pred)] = np.inf  # a missing prediction is the worst error
    return err


def write_depth_png(
    path: str | os.PathLike,
    depth: np.ndarray,
    valid: np.ndarray | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
) -> None:
    """Write :func:`colorize_depth` of ``depth`` as a PNG (atomically)."""
    from ..io.images import write_image

    write_image(path, colorize_depth(depth, valid, vmin, vmax))


def write_error_png(
    path: str | os.PathLike,
    pred: np.ndarray,
    gt: np.ndarray,
    max_err: float,
    valid: np.ndarray | None = None,
) -> None:
    """Write the depth-error map ``|pred - gt|`` (:func:`colorize_error`, black = no GT) as PNG."""
    from ..io.images import write_image

    err = depth_error_map(pred, gt, valid)
    err[np.isinf(err)] = max_err  # missing prediction: full red
    write_image(path, colorize_error(err, max_err))
