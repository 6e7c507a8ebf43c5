"""Depth-map evaluation of a folder of predictions against a scene's GT depth maps.

For every view of the scene (MVSNet layout) with GT depth ``depths/{id:08d}.pfm`` and a
prediction ``pred_dir/{name}.pfm`` (``name`` = image stem, e.g. ``00000012``):

- the prediction is resized to the GT size with nearest-neighbour sampling if needed;
- :func:`~raymvs_cli.evaluation.metrics.depth_metrics` over the valid GT pixels (``gt > 0``),
  with the *coarse interval* ``(depth_max - depth_min) / 47`` of the view's cam-file depth range,
  i.e. the spacing of RayMVSNet's 48 coarse depth planes, for ``pct_lt_1int`` / ``pct_lt_2int``;
- the errors of all views are pooled for the overall numbers (exact pooled median) and for the
  accuracy curve of the paper's Figure 8: the percentage of pixels with error below each
  threshold, for thresholds on a log grid (default from 0.05 to 10 coarse intervals).

A prediction pixel that is 0 or non-finite (filtered out) still counts at a valid GT pixel (as an
error of ``gt`` or infinity); ``pct_pred_missing`` reports how many there were.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..core.errors import RaymvsError
from .metrics import depth_metrics

logger = logging.getLogger(__name__)

COARSE_PLANES = 48


def coarse_interval(depth_min: float, depth_max: float, planes: int = COARSE_PLANES) -> float:
    """Spacing of ``planes`` depth planes spanning [depth_min, depth_max]."""
    return (float(depth_max) - float(depth_min)) / (planes - 1)


def default_curve_thresholds(interval: float, n: int = 40) -> np.ndarray:
    """``n`` thresholds, log-spaced from 0.05 to 10 coarse intervals (scene units)."""
    return np.geomspace(0.05 * interval, 10.0 * interval, n)


def _resize_nearest(pred: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize with pixel-centre alignment (no interpolation across edges)."""
    h, w = pred.shape
    ys = np.clip(np.floor((np.arange(height) + 0.5) * h / height).astype(np.int64), 0, h - 1)
    xs = np.clip(np.floor((np.arange(width) + 0.5) * w / width).astype(np.int64), 0, w - 1)
    return pred[ys[:, None], xs[None, :]]


def _load_pred(path: Path, shape: tuple[int, int]) -> np.ndarray:
    from ..io.pfm import read_pfm

    pred = read_pfm(path)
    if pred.ndim != 2:
        raise RaymvsError(f"{path}: a depth map must have one channel, got shape {pred.shape}")
    if pred.shape != shape:
        logger.debug("%s: resizing %s -> %s (nearest)", path, pred.shape, shape)
        pred = _resize_nearest(pred, *shape)
    return pred


def evaluate_depth_dir(
    pred_dir: str | os.PathLike,
    scene_dir: str | os.PathLike,
    thresholds: Sequence[float] | None = None,
    abs_thresholds: Sequence[float] = (1.0, 2.0, 4.0),
    error_png_dir: str | os.PathLike | None = None,
) -> dict:
    """Evaluate ``pred_dir/{name}.pfm`` against ``scene_dir/depths/{id:08d}.pfm``.

    Args:
        pred_dir: folder of predicted depth maps named by view (``00000012.pfm``).
        scene_dir: scene in MVSNet layout with ``depths/``.
        thresholds: curve thresholds in scene units (default :func:`default_curve_thresholds`
            of the median coarse interval of the evaluated views).
        abs_thresholds: absolute thresholds for ``pct_lt_{t:g}`` (scene units).
        error_png_dir: if given, write ``{name}_error.png`` error maps there (red = 2 coarse
            intervals or more, black = no GT).
    Returns:
        ``{"overall": metrics over all pooled pixels (+ "pct_pred_missing", "n_views"),
        "per_view": {name: metrics}, "curve": {"thresholds": [...], "pct": [...]},
        "interval": median coarse interval, "missing": [views with GT but no prediction]}``.
    Raises:
        RaymvsError when the scene has no GT depth or no prediction matches.
    """
    from ..io.pfm import read_pfm
    from ..io.scene import load_mvsnet_scene

    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise RaymvsError(f"{pred_dir}: prediction folder not found")
    scene = load_mvsnet_scene(scene_dir)
    if not scene.gt_depth_paths:
        raise RaymvsError(f"{scene_dir}: no GT depth maps (depths/{{id:08d}}.pfm)")

    per_view: dict[str, dict[str, float]] = {}
    missing: list[str] = []
    errors: list[np.ndarray] = []
    intervals: list[np.ndarray] = []
    view_intervals: list[float] = []
    n_missing_px = 0
    for index in sorted(scene.gt_depth_paths):
        view = scene.views[index]
        pred_path = pred_dir / f"{view.name}.pfm"
        if not pred_path.is_file():
            missing.append(view.name)
            continue
        gt = read_pfm(scene.gt_depth_paths[index])
        pred = _load_pred(pred_path, gt.shape)
        iv = coarse_interval(view.depth_min, view.depth_max)
        m = depth_metrics(pred, gt, interval=iv, abs_thresholds=abs_thresholds)
        per_view[view.name] = m
        view_intervals.append(iv)
        ok = np.isfinite(gt) & (gt > 0)
        err = np.abs(pred[ok].astype(np.float64) - gt[ok])
        err[~np.isfinite(err)] = np.inf
        n_missing_px += int(np.count_nonzero(~(pred[ok] > 0) | ~np.isfinite(pred[ok])))
        errors.append(err.astype(np.float32))
        intervals.append(np.full(len(err), iv, dtype=np.float32))
        if error_png_dir is not None:
            from ..viz.colormaps import write_error_png

            write_error_png(Path(error_png_dir) / f"{view.name}_error.png", pred, gt, 2 * iv)
    if not per_view:
        raise RaymvsError(
            f"{pred_dir}: no prediction named like the views with GT depth "
            f"(expected e.g. {scene.views[min(scene.gt_depth_paths)].name}.pfm)"
        )
    if missing:
        logger.warning(
            "%s: no prediction for %d view(s) with GT depth (%s)",
            pred_dir,
            len(missing),
            ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else ""),
        )
    err = np.concatenate(errors)
    ivs = np.concatenate(intervals)
    overall = _pooled_metrics(err, ivs, abs_thresholds)
    overall["pct_pred_missing"] = float(100.0 * n_missing_px / len(err)) if len(err) else 0.0
    overall["n_views"] = float(len(per_view))
    median_iv = float(np.median(view_intervals))
    thr = np.asarray(
        default_curve_thresholds(median_iv) if thresholds is None else thresholds, dtype=np.float64
    )
    return {
        "overall": overall,
        "per_view": per_view,
        "curve": {"thresholds": thr.tolist(), "pct": error_curve(err, thr).tolist()},
        "interval": median_iv,
        "missing": missing,
    }


def _pooled_metrics(
    err: np.ndarray, intervals: np.ndarray, abs_thresholds: Sequence[float]
) -> dict[str, float]:
    """``depth_metrics`` keys from pooled errors (and each pixel's own interval)."""
    n = len(err)
    nan = float("nan")
    e = err.astype(np.float64)
    out = {
        "mae": float(e.mean()) if n else nan,
        "median_ae": float(np.median(e)) if n else nan,
    }
    for t in abs_thresholds:
        out[f"pct_lt_{t:g}"] = float(100.0 * np.mean(e < t)) if n else nan
    for k in (1, 2):
        out[f"pct_lt_{k}int"] = float(100.0 * np.mean(e < k * intervals)) if n else nan
    out["n_valid"] = float(n)
    return out


def error_curve(errors: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """Percentage of ``errors`` strictly below each threshold (the paper's Figure 8 y-axis)."""
    e = np.sort(np.asarray(errors, dtype=np.float64).ravel())
    thr = np.asarray(thresholds, dtype=np.float64)
    if len(e) == 0:
        return np.full(thr.shape, np.nan)
    return 100.0 * np.searchsorted(e, thr, side="left") / len(e)


def plot_error_curves(
    path: str | os.PathLike,
    curves: Mapping[str, Mapping[str, Sequence[float]]],
    title: str = "Depth accuracy",
    units: str = "scene units",
    log_x: bool = True,
) -> None:
    """Write a PNG with one accuracy curve per prediction (matplotlib Agg, atomically).

    Args:
        curves: ``{label: {"thresholds": [...], "pct": [...]}}`` (the ``"curve"`` entry of
            :func:`evaluate_depth_dir`).
        units: x-axis unit label.
        log_x: logarithmic threshold axis.
    """
    from matplotlib.figure import Figure  # no pyplot: no display, no global backend state

    from ..io.atomic import atomic_write

    fig = Figure(figsize=(6.0, 4.5), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    for label, curve in curves.items():
        ax.plot(curve["thresholds"], curve["pct"], label=str(label), linewidth=1.8)
    if log_x:
        ax.set_xscale("log")
    ax.set_xlabel(f"error threshold ({units})")
    ax.set_ylabel("pixels with error below threshold (%)")
    ax.set_ylim(0, 100)
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png")
