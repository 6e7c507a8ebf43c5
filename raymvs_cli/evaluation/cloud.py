"""Point-cloud accuracy / completeness / F-score against a GT cloud (pure numpy + scipy).

The protocol follows DTU (Aanaes et al., IJCV 2016; the MATLAB ``BaseEvalMain_web``):

1. Reduce the prediction to a minimum point spacing ``downsample`` with a **greedy radius
   filter** (as DTU's ``reducePts_haa``): points are visited in a fixed pseudo-random order; a
   point is kept unless an earlier *kept* point lies within ``downsample`` of it. The result has
   no two points closer than ``downsample`` and every removed point has a kept one within it.
   It is computed exactly, with vectorised rounds instead of a per-point loop (see
   :func:`min_spacing_filter`).
2. Keep predicted points inside ``bbox``.
3. **Accuracy** queries = predicted points inside the bbox and ``pred_mask_fn`` (DTU: the
   observability mask); distance to the nearest *GT* point (all GT points are the reference).
4. **Completeness** queries = GT points inside the bbox and ``gt_mask_fn`` (DTU: above the
   ground plane); distance to the nearest predicted point inside the bbox.
5. Means and medians over the distances below ``max_dist`` (DTU's outlier cut at 20 mm);
   ``overall`` = (accuracy + completeness) / 2.
6. Precision / recall at each threshold ``t`` = percentage of *all* accuracy / completeness
   queries within ``t`` (``dist < t``, outliers included), F-score = 2PR / (P + R).

All distances and thresholds are in scene units (mm on DTU).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)

MaskFn = Callable[[np.ndarray], np.ndarray]

DTU_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)

# Scale-free defaults (`raymvs evaluate cloud` without --thresholds / --max-dist / --downsample):
# multiples of the GT cloud's median nearest-neighbour spacing s. Thresholds 2.5 s .. 20 s and the
# cut at 100 s are DTU's 0.5 .. 4 mm and 20 mm for s = 0.2 mm. Downsampling uses 0.5 s, not 1 s:
# a radius-s filter would thin a prediction that is exactly as dense as a regularly sampled GT.
RELATIVE_DOWNSAMPLE = 0.5
RELATIVE_THRESHOLDS = (2.5, 5.0, 10.0, 20.0)
RELATIVE_MAX_DIST = 100.0


def _as_points(xyz: np.ndarray, what: str) -> np.ndarray:
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{what}: expected (N, 3) points, got shape {pts.shape}")
    return pts[np.isfinite(pts).all(axis=1)]


def min_spacing_filter(xyz: np.ndarray, spacing: float, seed: int = 0) -> np.ndarray:
    """Indices of a subset of ``xyz`` with minimum spacing ``spacing`` (greedy radius filter).

    Sequential definition: visit points in the order of a random permutation (``seed``); keep a
    point unless a kept point visited before it lies within ``spacing``. Computed exactly in
    rounds: a point whose every earlier neighbour is already removed is kept; a point with a kept
    earlier neighbour is removed; repeat (typically ~10-20 rounds for a random order).

    Args:
        xyz: (N, 3) points.
        spacing: radius in scene units; ``<= 0`` keeps every point.
    Returns:
        (M,) int64 indices into ``xyz``, ascending.
    """
    n = len(xyz)
    if spacing <= 0 or n < 2:
        return np.arange(n, dtype=np.int64)
    rank = np.random.default_rng(seed).permutation(n)  # visiting position of each point
    pairs = cKDTree(xyz).query_pairs(float(spacing), output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n, dtype=np.int64)
    a, b = pairs[:, 0], pairs[:, 1]
    swap = rank[a] > rank[b]
    first = np.where(swap, b, a)  # visited earlier
    later = np.where(swap, a, b)
    undecided, kept, removed = 0, 1, 2
    state = np.zeros(n, dtype=np.int8)
    while True:
        # an undecided point is blocked while some earlier neighbour is not yet removed
        blocked = np.zeros(n, dtype=bool)
        blocked[later[state[first] != removed]] = True
        newly_kept = (state == undecided) & ~blocked
        state[newly_kept] = kept
        hit = later[state[first] == kept]
        state[hit[state[hit] == undecided]] = removed
        if not np.any(state == undecided):
            break
        # live pairs only: both ends still matter
        live = (state[later] == undecided) & (state[first] != removed)
        first, later = first[live], later[live]
    return np.flatnonzero(state == kept).astype(np.int64)


def inside_bbox(xyz: np.ndarray, bbox: np.ndarray | Sequence) -> np.ndarray:
    """(N,) bool: points with ``bbox[0] <= p <= bbox[1]`` on every axis (bbox (2, 3))."""
    box = np.asarray(bbox, dtype=np.float64).reshape(2, 3)
    return np.all((xyz >= box[0]) & (xyz <= box[1]), axis=1)


def median_spacing(xyz: np.ndarray, sample: int = 100_000, seed: int = 0) -> float:
    """Median distance from a point to its nearest other point (on a random sample)."""
    pts = _as_points(xyz, "median_spacing")
    if len(pts) < 2:
        raise ValueError("median_spacing: need at least 2 points")
    tree = cKDTree(pts)
    q = pts
    if len(pts) > sample:
        q = pts[np.random.default_rng(seed).choice(len(pts), sample, replace=False)]
    d, _ = tree.query(q, k=2, workers=-1)
    d = d[:, 1]
    d = d[d > 0]  # exact duplicates say nothing about spacing
    if len(d) == 0:
        raise ValueError("median_spacing: all points coincide")
    return float(np.median(d))


@dataclass
class CloudDistances:
    """Per-point distances behind a cloud evaluation (for error clouds and plots).

    Attributes:
        pred_xyz: (Np, 3) predicted points after downsampling and the bbox crop.
        pred_dist: (Np,) distance of each to the nearest GT point.
        pred_used: (Np,) bool, the accuracy queries (inside ``pred_mask_fn``).
        gt_xyz: (Ng, 3) GT points inside the bbox.
        gt_dist: (Ng,) distance of each to the nearest predicted point (``inf`` if none).
        gt_used: (Ng,) bool, the completeness queries (inside ``gt_mask_fn``).
    """

    pred_xyz: np.ndarray
    pred_dist: np.ndarray
    pred_used: np.ndarray
    gt_xyz: np.ndarray
    gt_dist: np.ndarray
    gt_used: np.ndarray


def _nn_dist(reference: np.ndarray, queries: np.ndarray) -> np.ndarray:
    if len(queries) == 0:
        return np.zeros(0)
    if len(reference) == 0:
        return np.full(len(queries), np.inf)
    d, _ = cKDTree(reference).query(queries, k=1, workers=-1)
    return np.asarray(d, dtype=np.float64)


def _mask(fn: MaskFn | None, xyz: np.ndarray, what: str) -> np.ndarray:
    if fn is None:
        return np.ones(len(xyz), dtype=bool)
    m = np.asarray(fn(xyz), dtype=bool)
    if m.shape != (len(xyz),):
        raise ValueError(f"{what} must return ({len(xyz)},) booleans, got {m.shape}")
    return m


def cloud_distances(
    pred_xyz: np.ndarray,
    gt_xyz: np.ndarray,
    bbox: np.ndarray | Sequence | None = None,
    downsample: float = 0.2,
    gt_mask_fn: MaskFn | None = None,
    pred_mask_fn: MaskFn | None = None,
) -> CloudDistances:
    """Steps 1-4 of the module docstring: the distances, not yet summarised."""
    pred = _as_points(pred_xyz, "prediction")
    gt = _as_points(gt_xyz, "ground truth")
    n_in = len(pred)
    pred = pred[min_spacing_filter(pred, downsample)]
    logger.debug("downsampled the prediction to %.3g: %d -> %d points", downsample, n_in, len(pred))
    gt_query = gt
    if bbox is not None:
        pred = pred[inside_bbox(pred, bbox)]
        gt_query = gt[inside_bbox(gt, bbox)]
    pred_used = _mask(pred_mask_fn, pred, "pred_mask_fn")
    gt_used = _mask(gt_mask_fn, gt_query, "gt_mask_fn")
    return CloudDistances(
        pred_xyz=pred,
        pred_dist=_nn_dist(gt, pred),
        pred_used=pred_used,
        gt_xyz=gt_query,
        gt_dist=_nn_dist(pred, gt_query),
        gt_used=gt_used,
    )


def summarize_distances(
    dist: CloudDistances, thresholds: Sequence[float] = DTU_THRESHOLDS, max_dist: float = 20.0
) -> dict[str, float]:
    """Steps 5-6 of the module docstring. Keys: see :func:`evaluate_cloud`."""
    acc = dist.pred_dist[dist.pred_used]
    comp = dist.gt_dist[dist.gt_used]
    acc_in, comp_in = acc[acc < max_dist], comp[comp < max_dist]
    nan = float("nan")
    out: dict[str, float] = {
        "accuracy": float(acc_in.mean()) if len(acc_in) else nan,
        "completeness": float(comp_in.mean()) if len(comp_in) else nan,
    }
    out["overall"] = (out["accuracy"] + out["completeness"]) / 2
    out["accuracy_median"] = float(np.median(acc_in)) if len(acc_in) else nan
    out["completeness_median"] = float(np.median(comp_in)) if len(comp_in) else nan
    for t in thresholds:
        p = float(100.0 * np.mean(acc < t)) if len(acc) else nan
        r = float(100.0 * np.mean(comp < t)) if len(comp) else nan
        f = 2 * p * r / (p + r) if p + r > 0 else (0.0 if p == p and r == r else nan)
        out[f"precision_{t:g}"] = p
        out[f"recall_{t:g}"] = r
        out[f"fscore_{t:g}"] = float(f)
    out["n_pred"] = float(len(acc))
    out["n_gt"] = float(len(comp))
    out["pct_pred_outliers"] = float(100.0 * np.mean(acc >= max_dist)) if len(acc) else nan
    out["max_dist"] = float(max_dist)
    return out


def evaluate_cloud(
    pred_xyz: np.ndarray,
    gt_xyz: np.ndarray,
    bbox: np.ndarray | Sequence | None = None,
    thresholds: Sequence[float] = DTU_THRESHOLDS,
    max_dist: float = 20.0,
    downsample: float = 0.2,
    gt_mask_fn: MaskFn | None = None,
    pred_mask_fn: MaskFn | None = None,
    return_distances: bool = False,
) -> dict[str, float] | tuple[dict[str, float], CloudDistances]:
    """Accuracy, completeness, overall, medians and P/R/F of a predicted cloud (module docstring).

    Args:
        pred_xyz: (Np, 3) predicted points (non-finite rows are dropped).
        gt_xyz: (Ng, 3) ground-truth points.
        bbox: optional (2, 3) ``[[min xyz], [max xyz]]`` evaluation volume.
        thresholds: distances for precision / recall / F-score (scene units).
        max_dist: outlier cut for the means and medians (DTU: 20 mm).
        downsample: minimum spacing of the prediction (DTU: 0.2 mm); 0 disables it.
        gt_mask_fn: ``(M, 3) -> (M,) bool`` selecting GT points for completeness.
        pred_mask_fn: ``(M, 3) -> (M,) bool`` selecting predicted points for accuracy.
        return_distances: also return the per-point :class:`CloudDistances`.
    Returns:
        ``{"accuracy", "completeness", "overall", "accuracy_median", "completeness_median",
        "precision_{t:g}", "recall_{t:g}", "fscore_{t:g}" (percent) for each t, "n_pred",
        "n_gt" (query counts), "pct_pred_outliers" (accuracy queries beyond max_dist),
        "max_dist", "downsample"}``; means/medians are ``nan`` when no distance is below max_dist.
    """
    dist = cloud_distances(pred_xyz, gt_xyz, bbox, downsample, gt_mask_fn, pred_mask_fn)
    out = summarize_distances(dist, thresholds, max_dist)
    out["downsample"] = float(downsample)
    return (out, dist) if return_distances else out
