"""Per-view depth range from the sparse points the view observes.

Rule (scale-free: only ratios and percentiles of the view's own depths are used):

1. ``z`` = depths (camera z) of the sparse points the view observes, z > 0.
2. ``lo, hi`` = the 1st and 99th percentiles of ``z``. The near end also looks at every sparse
   point that projects into the image (1st percentile): sparse points cluster on textured
   surfaces, and a foreground object with few features of its own would otherwise fall in
   front of the range and be lost (``near_from_projected``).
3. Robust clamp: with ``m = median(z)`` and ``s = median(|ln z - ln m|)`` (MAD of log depth),
   ``lo >= m exp(-w)`` and ``hi <= m exp(w)``, ``w = max(k s, ln r)`` (k = 6, r = 2).
   Background points (sky, far walls) that survive the percentiles cannot stretch the range
   beyond the bulk of the scene; the floor ``r`` keeps a tight cluster of points on one
   surface from cutting the rest of the scene off.
4. Padding: the far end moves out by ``max(padding (hi - lo), 0.02 m)``, the near end by
   ``max(near_padding (hi - lo), 0.02 m)`` (0.1 both by default); ``lo`` never drops below
   ``lo / 2`` (depths stay positive). With fewer sparse points (e.g. SfM without guided
   matching, ``guided_matching=false``) both percentiles move inwards: ``padding=0.3,
   near_padding=0.4`` then keeps the views' geometry inside.

Steps 2 and 3 keep the GT geometry of held-out 49-view synthetic scenes inside the views' ranges
(0.2-0.4 % of it outside; benchmarks/RESULTS.md has the measurement).

Fallback when a view observes fewer than ``min_points`` points: the same rule on all sparse
points that project into the image in front of the camera, then on all points in front of the
camera, then the union of the other views' ranges.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from ..config import DepthRangeConfig
from ..core.errors import RaymvsError
from ..core.sparse import SparsePoints
from ..core.types import View

log = logging.getLogger(__name__)


def _positive(z) -> np.ndarray:
    z = np.asarray(z, dtype=np.float64)
    return z[np.isfinite(z) & (z > 0)]


def robust_depth_range(
    z: np.ndarray, config: DepthRangeConfig, near: np.ndarray | None = None
) -> tuple[float, float]:
    """Depth range of a set of point depths (rule steps 2-5 above).

    Args:
        z: (n,) positive depths, n >= 1.
        near: optional depths of more points (all those projecting into the image) whose low
            percentile may lower the near end (step 2); ignored below ``config.min_points``.
    Returns:
        (depth_min, depth_max) with 0 < depth_min < depth_max.
    """
    z = _positive(z)
    if z.size == 0:
        raise ValueError("robust_depth_range: no positive depth")
    lo, hi = (float(x) for x in np.percentile(z, [config.low_percentile, config.high_percentile]))
    if near is not None:
        near = _positive(near)
        if near.size >= config.min_points:
            lo = min(lo, float(np.percentile(near, config.low_percentile)))
    m = float(np.median(z))
    s = float(np.median(np.abs(np.log(z) - np.log(m))))
    w = max(config.clamp_mads * s, np.log(config.min_clamp_ratio))
    lo = max(lo, m * np.exp(-w))
    hi = min(hi, m * np.exp(w))
    floor = config.min_relative_padding * m
    near = max(config.near_padding * (hi - lo), floor)
    far = max(config.padding * (hi - lo), floor)
    return max(lo - near, 0.5 * lo), hi + far


def _camera_depths(view: View, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n,) camera-space depths of ``xyz`` and (n,) bool: projects inside the image."""
    cam = xyz @ view.R.T + view.t
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = cam @ view.K.T
        u, v = uvw[:, 0] / z, uvw[:, 1] / z
    inside = (
        (z > 0) & (u >= -0.5) & (u <= view.width - 0.5) & (v >= -0.5) & (v <= view.height - 0.5)
    )
    return z, inside


def estimate_depth_ranges(
    views: Sequence[View], points: SparsePoints, config: DepthRangeConfig
) -> list[tuple[float, float]]:
    """(depth_min, depth_max) for every view, from the sparse points (see the module rule).

    Raises:
        RaymvsError: no view has any sparse point in front of it.
    """
    ranges: list[tuple[float, float] | None] = []
    seen = points.points_by_view(len(views))
    for i, view in enumerate(views):
        z_all, inside = _camera_depths(view, points.xyz)
        observed = z_all[seen[i]]
        observed = observed[observed > 0]
        candidates = (
            ("observed points", observed),
            ("points projecting into the image", z_all[inside]),
            ("points in front of the camera", z_all[z_all > 0]),
        )
        near = z_all[inside] if config.near_from_projected else None
        chosen = None
        for what, z in candidates:
            if z.size >= config.min_points:
                chosen = robust_depth_range(z, config, near)
                if what != "observed points":
                    log.warning(
                        "view %s observes only %d sparse points; depth range from %d %s",
                        view.name,
                        observed.size,
                        z.size,
                        what,
                    )
                break
        ranges.append(chosen)
    known = [r for r in ranges if r is not None]
    if not known:
        raise RaymvsError(
            "no view has enough sparse points in front of it to estimate a depth range "
            f"(need {config.min_points})"
        )
    union = (min(r[0] for r in known), max(r[1] for r in known))
    out = []
    for view, r in zip(views, ranges, strict=True):
        if r is None:
            log.warning(
                "view %s: no sparse points in front of it; using the scene's range", view.name
            )
            r = union
        out.append((float(r[0]), float(r[1])))
    return out


def with_depth_ranges(
    views: Sequence[View], points: SparsePoints, config: DepthRangeConfig
) -> list[View]:
    """``views`` with ``depth_min`` / ``depth_max`` set by :func:`estimate_depth_ranges`."""
    ranges = estimate_depth_ranges(views, points, config)
    return [v.with_depth_range(lo, hi) for v, (lo, hi) in zip(views, ranges, strict=True)]
