"""Source-view selection from shared sparse points (MVSNet, Yao et al. ECCV 2018, Sec. 4.1).

For a reference view i and a candidate source j, every sparse point p seen by both contributes

    theta_ij(p) = angle between the rays c_i - p and c_j - p   (degrees)
    G(theta)    = exp(-(theta - theta0)^2 / (2 sigma^2)),  sigma = sigma_small if theta <= theta0
                                                           sigma = sigma_large otherwise

and ``score(i, j) = sum_p G(theta_ij(p))``. The sources of i are the ``num_src`` views with the
highest positive score, less those scoring under ``min_relative_score`` times the best one (a
source that shares almost no surface with the reference only adds noise). Pure numpy.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from ..config import ViewSelectionConfig
from ..core.sparse import SparsePoints
from ..core.types import View

log = logging.getLogger(__name__)


def _pairs_within_tracks(obs_point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs (a, b), a < b, of observation rows that belong to the same point.

    Args:
        obs_point: (M,) point index per observation, sorted ascending.
    Returns:
        a, b: (Q,) row indices into the observation arrays.
    """
    M = len(obs_point)
    if M == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    # last row (exclusive) of each observation's group
    boundaries = np.flatnonzero(np.diff(obs_point)) + 1
    group_end = np.repeat(np.append(boundaries, M), np.diff(np.concatenate([[0], boundaries, [M]])))
    rows = np.arange(M)
    n_after = group_end - rows - 1  # partners after this row in its group
    a = np.repeat(rows, n_after)
    first = np.cumsum(n_after) - n_after  # position of each row's first pair
    b = a + 1 + (np.arange(len(a)) - np.repeat(first, n_after))
    return a, b


def view_scores(
    centers: np.ndarray,
    xyz: np.ndarray,
    obs_point: np.ndarray,
    obs_view: np.ndarray,
    theta0: float = 5.0,
    sigma_small: float = 1.0,
    sigma_large: float = 10.0,
) -> np.ndarray:
    """MVSNet pair scores.

    Args:
        centers: (N, 3) camera centres in world coordinates.
        xyz: (P, 3) sparse points.
        obs_point, obs_view: (M,) observations (point index sorted ascending, view index).
    Returns:
        (N, N) symmetric float64 score matrix, zero diagonal.
    """
    centers = np.asarray(centers, dtype=np.float64)
    N = len(centers)
    a, b = _pairs_within_tracks(np.asarray(obs_point))
    va, vb = obs_view[a], obs_view[b]
    distinct = va != vb
    a, va, vb = a[distinct], va[distinct], vb[distinct]
    X = xyz[obs_point[a]]  # (Q, 3)
    ra = centers[va] - X
    rb = centers[vb] - X
    cos = np.einsum("qc,qc->q", ra, rb) / np.maximum(
        np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-300
    )
    theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    sigma = np.where(theta <= theta0, sigma_small, sigma_large)
    g = np.exp(-((theta - theta0) ** 2) / (2.0 * sigma**2))
    scores = np.bincount(va * N + vb, weights=g, minlength=N * N).reshape(N, N)
    scores = scores + scores.T
    np.fill_diagonal(scores, 0.0)
    return scores


def prune_sources(
    sources: Sequence[tuple[int, float]], num_src: int, min_relative_score: float
) -> list[tuple[int, float]]:
    """The first ``num_src`` of ``sources`` (best first) whose score reaches ``min_relative_score``
    times the best score; the best source is always kept. Scores <= 0 (no shared points, or a
    pair file without scores) are pruned only when some source has a positive score."""
    sources = list(sources)[:num_src]
    if not sources or min_relative_score <= 0:
        return sources
    best = max(s for _, s in sources)
    if best <= 0:
        return sources
    return [sources[0], *[(j, s) for j, s in sources[1:] if s >= min_relative_score * best]]


def select_views(
    views: Sequence[View], points: SparsePoints, config: ViewSelectionConfig
) -> dict[int, list[tuple[int, float]]]:
    """Sources for every view, best first: ``{ref index: [(src index, score), ...]}``.

    A view that shares no point with any other view falls back to its nearest cameras (score 0)
    with a warning, so that every view still gets ``min(num_src, N - 1)`` sources.
    """
    N = len(views)
    centers = np.stack([v.center for v in views]) if N else np.zeros((0, 3))
    scores = view_scores(
        centers,
        points.xyz,
        points.obs_point,
        points.obs_view,
        config.theta0,
        config.sigma_small,
        config.sigma_large,
    )
    pairs: dict[int, list[tuple[int, float]]] = {}
    for i in range(N):
        order = np.argsort(-scores[i], kind="stable")
        chosen = [int(j) for j in order if j != i and scores[i, j] > 0][: config.num_src]
        chosen = [
            j
            for j, _ in prune_sources(
                [(j, scores[i, j]) for j in chosen], config.num_src, config.min_relative_score
            )
        ]
        if not chosen and N > 1:
            dist = np.linalg.norm(centers - centers[i], axis=1)
            dist[i] = np.inf
            chosen = [int(j) for j in np.argsort(dist, kind="stable")[: min(config.num_src, N - 1)]]
            log.warning(
                "view %s shares no sparse point with another view; using its nearest cameras "
                "as sources",
                views[i].name,
            )
        pairs[i] = [(j, float(scores[i, j])) for j in chosen]
    return pairs
