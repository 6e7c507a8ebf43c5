"""Depth-map error metrics (pure functions over numpy arrays or torch tensors).

Used by the training loop (per batch), by ``raymvs evaluate depth`` (per view) and by the
benchmarks. All metrics are computed over the *valid GT pixels*: ``gt > 0``, ``gt`` finite and,
when given, ``valid`` true. A non-finite prediction at a valid pixel counts as an infinite error
(it misses every threshold and makes the mean error ``inf``), so a broken network cannot hide.

Keys of the returned dict (python floats):

- ``mae``: mean absolute error ``|pred - gt|`` in scene units.
- ``median_ae``: median absolute error (numpy semantics: mean of the two middle values).
- ``pct_lt_{t:g}``: percentage (0-100) of valid pixels with error strictly below ``t`` scene
  units, for each ``t`` of ``abs_thresholds`` (e.g. ``pct_lt_1``, ``pct_lt_2``, ``pct_lt_4``).
- ``pct_lt_1int``, ``pct_lt_2int``: the same below 1 and 2 depth intervals, when ``interval`` is
  given (RayMVSNet reports them for the coarse 48-plane interval).
- ``n_valid``: number of valid pixels.

With no valid pixel every metric except ``n_valid`` (0) is ``nan``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from rich.table import Table


def _is_torch(x: Any) -> bool:
    return type(x).__module__.split(".")[0] == "torch"


def _to_numpy(x: Any) -> np.ndarray:
    if _is_torch(x):
        return x.detach().float().cpu().numpy()
    return np.asarray(x)


def _broadcast_interval(interval: Any, ndim: int) -> np.ndarray:
    """A scalar or per-sample intervals (leading dims) as an array broadcastable to pred."""
    arr = np.asarray(_to_numpy(interval), dtype=np.float64)
    if arr.ndim > ndim:
        raise ValueError(f"depth_metrics: interval has {arr.ndim} dims, depth maps only {ndim}")
    return arr.reshape(arr.shape + (1,) * (ndim - arr.ndim))


def _valid_errors(pred: Any, gt: Any, valid: Any | None) -> tuple[np.ndarray, np.ndarray]:
    """Absolute errors at valid GT pixels and the boolean mask (both numpy, mask full size)."""
    if _is_torch(pred) or _is_torch(gt):
        import torch

        pred_t = torch.as_tensor(pred)
        gt_t = torch.as_tensor(gt, device=pred_t.device)
        if pred_t.shape != gt_t.shape:
            raise ValueError(f"depth_metrics: pred {tuple(pred_t.shape)} != gt {tuple(gt_t.shape)}")
        mask = torch.isfinite(gt_t) & (gt_t > 0)
        if valid is not None:
            v = torch.as_tensor(valid, device=pred_t.device).bool()
            mask = mask & v.expand_as(mask)
        err = (pred_t.detach().double() - gt_t.detach().double()).abs()[mask]
        err = err.cpu().numpy()
        err[np.isnan(err)] = np.inf
        return err, mask.cpu().numpy()
    pred_a = np.asarray(pred, dtype=np.float64)
    gt_a = np.asarray(gt, dtype=np.float64)
    if pred_a.shape != gt_a.shape:
        raise ValueError(f"depth_metrics: pred {pred_a.shape} != gt {gt_a.shape}")
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(gt_a) & (gt_a > 0)
    if valid is not None:
        mask &= np.broadcast_to(np.asarray(valid, dtype=bool), mask.shape)
    err = np.abs(pred_a[mask] - gt_a[mask])
    err[np.isnan(err)] = np.inf
    return err, mask


def depth_metrics(
    pred: Any,
    gt: Any,
    valid: Any | None = None,
    interval: float | Any | None = None,
    abs_thresholds: Sequence[float] = (1.0, 2.0, 4.0),
) -> dict[str, float]:
    """Error statistics of a predicted depth map against ground truth.

    Args:
        pred: predicted depth, (..., H, W) numpy array or torch tensor (any leading batch dims).
        gt: GT depth of the same shape; ``0``, negative or non-finite = no ground truth.
        valid: optional boolean mask broadcastable to ``gt`` (e.g. an evaluation mask).
        interval: depth interval in scene units for the ``pct_lt_1int`` / ``pct_lt_2int`` keys:
            a scalar, or one value per sample with the shape of the leading dims (e.g. ``(B,)``).
        abs_thresholds: absolute error thresholds in scene units for ``pct_lt_{t:g}``.
    Returns:
        ``{"mae", "median_ae", "pct_lt_{t:g}"..., ["pct_lt_1int", "pct_lt_2int"], "n_valid"}``
        as python floats (percentages in 0-100); see the module docstring.
    """
    err, mask = _valid_errors(pred, gt, valid)
    n = int(err.size)
    out: dict[str, float] = {}
    nan = float("nan")
    out["mae"] = float(err.mean()) if n else nan
    out["median_ae"] = float(np.median(err)) if n else nan
    for t in abs_thresholds:
        out[f"pct_lt_{t:g}"] = float(100.0 * np.count_nonzero(err < t) / n) if n else nan
    if interval is not None:
        iv = _broadcast_interval(interval, mask.ndim)
        iv = np.broadcast_to(iv, mask.shape)[mask]
        if np.any(~(iv > 0)):
            raise ValueError("depth_metrics: interval must be positive")
        for k in (1, 2):
            out[f"pct_lt_{k}int"] = float(100.0 * np.count_nonzero(err < k * iv) / n) if n else nan
    out["n_valid"] = float(n)
    return out


def merge_depth_metrics(per_item: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Pixel-weighted mean of several ``depth_metrics`` results (``n_valid`` is summed).

    Exact for ``mae`` and the percentages; ``median_ae`` becomes the pixel-weighted mean of the
    per-item medians (an approximation - the true median needs all errors).
    """
    items = [m for m in per_item if m.get("n_valid", 0) > 0]
    keys: list[str] = []
    for m in per_item:
        keys += [k for k in m if k not in keys]
    total = float(sum(m["n_valid"] for m in items))
    out: dict[str, float] = {}
    for k in keys:
        if k == "n_valid":
            out[k] = total
        elif total == 0:
            out[k] = float("nan")
        else:
            out[k] = float(sum(m[k] * m["n_valid"] for m in items if k in m) / total)
    return out


_LABELS = {
    "mae": "mean abs. error",
    "median_ae": "median abs. error",
    "pct_lt_1int": "% < 1 interval",
    "pct_lt_2int": "% < 2 intervals",
    "n_valid": "valid pixels",
    "pct_pred_missing": "% no prediction",
    "n_views": "views",
}


def label_metric(key: str) -> str:
    """Human-readable row label of a metric key (``pct_lt_2`` -> ``% < 2``)."""
    if key in _LABELS:
        return _LABELS[key]
    if key.startswith("pct_lt_"):
        return f"% < {key[len('pct_lt_') :]}"
    return key


def format_metric(key: str, value: Any) -> str:
    """A metric value as table text (counts with separators, percentages with 2 decimals)."""
    if value is None:
        return "-"
    if isinstance(value, str):
        return value
    v = float(value)
    if np.isnan(v):
        return "n/a"
    if key == "n_valid" or key.startswith("n_"):
        return f"{int(v):,}"
    if key.startswith("pct_"):
        return f"{v:.2f}"
    return f"{v:.4g}"


def format_depth_table(results: Mapping[str, Mapping[str, Any]], title: str | None = None) -> Table:
    """A rich table with one row per metric and one column per result, side by side.

    Args:
        results: e.g. ``{"coarse": depth_metrics(...), "final": depth_metrics(...)}``; metrics
            missing from a result show as ``-``. Row order = first appearance.
        title: optional table title.
    """
    table = Table(title=title)
    table.add_column("metric", style="bold")
    for name in results:
        table.add_column(str(name), justify="right")
    keys: list[str] = []
    for r in results.values():
        keys += [k for k in r if k not in keys]
    for k in keys:
        table.add_row(label_metric(k), *(format_metric(k, r.get(k)) for r in results.values()))
    return table
