"""Guided feature matching: re-match an image pair inside its verified two-view geometry.

COLMAP's guided matching (Schoenberger & Frahm, CVPR 2016, and COLMAP's documentation) finds
more correspondences on wide baselines and low-contrast photos: once a pair's epipolar
geometry is verified, each feature is matched only against the features of the other image that
agree with that geometry, so the ratio test compares a handful of candidates instead of all of
them. COLMAP's CPU implementation scores every feature against every other (a dense distance
matrix: 0.4 s per pair of 12 MP photos with ~5,000 features here); this one visits only the
candidates (73 ms on one thread), with the same acceptance rules. Steps of
:func:`guided_matches`:

1. Candidates:
   - fundamental matrix F: the pairs whose squared Sampson error is at most ``max_error ** 2``.
     Such a pair lies within ``sqrt(2) * max_error`` of its epipolar line in at least one of
     the two images. So the candidates of each side are searched in the band around the lines
     (:func:`band_pairs`: every epipolar line of an image passes through its epipole; the
     points are sorted by their angle about it, in rings of distance, so each line's band is a
     window of the sorted order), then the exact Sampson test is applied to their union;
   - homography H (planar or panoramic pairs): the pairs whose transfer error
     ``|x2 - H x1|`` is at most ``max_error`` (points sorted by x, a window of +-max_error,
     then the exact test).
2. Similarity of each candidate: the cosine of the two descriptors; distance = its arccos
   (COLMAP's SIFT distance, radians).
3. Acceptance, as COLMAP's brute-force matcher: per feature of image 1 its nearest candidate,
   kept if the distance is at most ``max_distance`` and below ``max_ratio`` times the second
   nearest candidate's (no second candidate: accepted); the same from image 2's side; with
   ``cross_check``, only the pairs that are each other's choice.

Steps 1-3 are pure numpy: keypoints, descriptors and a geometry in, index pairs out. On COLMAP's
database (a native stage: :mod:`raymvs_cli.sfm.native` runs it in a child process):

- :func:`rematch_guided`: the verified pairs (all, or the named ones) matched again under their
  verified geometry; COLMAP's default matching and verification tolerances;
- :func:`guided_pairs`: the pairs worth it after a first model left images out (verified pairs
  that involve such an image: guidance starts from a verified geometry, so other pairs would
  come out as they are), re-matched by :func:`rematch_unregistered`.
"""

from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np
import pycolmap

from ..core.progress import ProgressFn, no_progress
from ..core.threads import colmap_threads
from .colmap import open_database

if TYPE_CHECKING:
    from ..config import SfMConfig

log = logging.getLogger(__name__)

_EPIPOLE_AT_INFINITY = 1e-12  # |w| / |(x, y)| of the epipole below this: parallel epipolar lines
_BAND_MARGIN = 1.0  # px added to band searches: F is rank 2 only to rounding


def epipole(lines_matrix: np.ndarray) -> np.ndarray:
    """The point every line ``lines_matrix @ x`` passes through: the unit null vector of
    ``lines_matrix.T`` (3,), float64 (for F: the epipole of image 2)."""
    u, _, _ = np.linalg.svd(np.asarray(lines_matrix, dtype=np.float64))
    return u[:, 2]


def _expand(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Windows ``[lo[i], hi[i])`` of a sorted order -> (query index, position) per element."""
    count = np.maximum(hi - lo, 0)
    query = np.repeat(np.arange(len(lo)), count)
    start = np.repeat(lo - np.cumsum(count) + count, count)
    return query, start + np.arange(len(query))


def _window_pairs(keys: np.ndarray, centres: np.ndarray, half_width) -> tuple:
    """(query, point) index pairs with ``|keys[point] - centres[query]| <= half_width``
    (a superset is fine: callers test exactly afterwards)."""
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    lo = np.searchsorted(sorted_keys, centres - half_width, side="left")
    hi = np.searchsorted(sorted_keys, centres + half_width, side="right")
    query, pos = _expand(lo, hi)
    return query, order[pos]


def band_pairs(points: np.ndarray, lines: np.ndarray, e: np.ndarray, width: float) -> tuple:
    """Pairs (line index, point index) whose point-line distance is at most ``width`` (and
    some farther pairs: a superset), for lines that all pass through ``e``.

    Args:
        points: (N, 2) pixel coordinates.
        lines: (M, 3) lines ``a x + b y + c = 0``.
        e: (3,) homogeneous point common to the lines (the epipole).
        width: band half-width in pixels.
    Returns:
        ``(line_idx, point_idx)``, two int64 arrays of one length.
    """
    points = np.asarray(points, dtype=np.float64)
    lines = np.asarray(lines, dtype=np.float64)
    if len(points) == 0 or len(lines) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    width = width + _BAND_MARGIN
    if abs(e[2]) <= _EPIPOLE_AT_INFINITY * np.hypot(e[0], e[1]):
        # parallel lines along (e0, e1): the signed offset along the common normal
        normal = np.array([-e[1], e[0]]) / np.hypot(e[0], e[1])
        offsets = points @ normal
        ab = lines[:, :2]
        along = ab @ normal  # each line's normal is +-normal (up to rounding)
        ok = np.abs(along) > 1e-12 * np.linalg.norm(ab, axis=1)
        centres = np.where(ok, -lines[:, 2] / np.where(ok, along, 1.0), np.inf)
        return _window_pairs(offsets, centres, width)
    centre = e[:2] / e[2]
    rel = points - centre
    radius = np.hypot(rel[:, 0], rel[:, 1])
    angle = np.mod(np.arctan2(rel[:, 1], rel[:, 0]), np.pi)  # a line's points: one angle mod pi
    line_angle = np.mod(np.arctan2(lines[:, 0], -lines[:, 1]), np.pi)  # direction (-b, a)
    # distance to a line through the epipole = radius * |sin(angle difference)|: within one
    # ring of radius >= r0 the band is the angle window asin(width / r0)
    ring = np.floor(np.log2(np.maximum(radius, width) / width)).astype(np.int64)
    out_l, out_p = [], []
    for k in np.unique(ring):
        members = np.flatnonzero(ring == k)
        if k == 0:  # within 2 widths of the epipole: any line may pass close
            out_l.append(np.repeat(np.arange(len(lines)), len(members)))
            out_p.append(np.tile(members, len(lines)))
            continue
        half = np.arcsin(2.0**-k)  # ring k: radius >= width 2^k, so sin <= 2^-k
        # angles wrap at pi: search a copy shifted down and up by pi as well (half < pi / 2,
        # so no point enters one window twice)
        keys = np.concatenate([angle[members] - np.pi, angle[members], angle[members] + np.pi])
        ids = np.tile(members, 3)
        q, p = _window_pairs(keys, line_angle, half)
        out_l.append(q)
        out_p.append(ids[p])
    return np.concatenate(out_l), np.concatenate(out_p)


def _homogeneous(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


def _unit_lines(lines: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(n, 3) lines -> their coefficients scaled to a unit normal (a, b, c as 1D arrays, so
    that ``a x + b y + c`` is the signed distance) and the squared norms of the normals."""
    sq = lines[:, 0] ** 2 + lines[:, 1] ** 2
    inv = 1.0 / np.sqrt(np.maximum(sq, 1e-300))
    return lines[:, 0] * inv, lines[:, 1] * inv, lines[:, 2] * inv, sq


def _distances(unit: tuple, x: np.ndarray, y: np.ndarray, li: np.ndarray, pi: np.ndarray):
    """Distances of points ``(x[pi], y[pi])`` to the unit lines ``unit[.][li]``."""
    a, b, c, _ = unit
    return np.abs(a[li] * x[pi] + b[li] * y[pi] + c[li])


def candidate_pairs(
    xy1: np.ndarray, xy2: np.ndarray, kind: str, matrix: np.ndarray, max_error: float
) -> tuple[np.ndarray, np.ndarray]:
    """Feature pairs that agree with a two-view geometry (step 1), each pair once.

    Args:
        xy1, xy2: (N1, 2), (N2, 2) keypoint coordinates of images 1 and 2.
        kind: ``"F"`` (``x2^T F x1 = 0``; Sampson error) or ``"H"`` (``x2 ~ H x1``; transfer
            error in image 2).
        matrix: the 3x3 F or H.
        max_error: pixels.
    Returns:
        ``(i1, i2)`` int64 index arrays (no order).
    """
    xy1 = np.asarray(xy1, dtype=np.float64)
    xy2 = np.asarray(xy2, dtype=np.float64)
    m = np.asarray(matrix, dtype=np.float64)
    if kind == "F":
        lines2 = _homogeneous(xy1) @ m.T  # epipolar line in image 2 of each point of image 1
        lines1 = _homogeneous(xy2) @ m  # and in image 1 of each point of image 2
        band = np.sqrt(2.0) * max_error
        a1, a2 = band_pairs(xy2, lines2, epipole(m), band)
        b2, b1 = band_pairs(xy1, lines1, epipole(m.T), band)
        unit2, sq1 = _unit_lines(lines2), lines1[:, 0] ** 2 + lines1[:, 1] ** 2
        x2, y2 = np.ascontiguousarray(xy2[:, 0]), np.ascontiguousarray(xy2[:, 1])
        # a pair in both bands would be found twice: the first search keeps exactly the pairs
        # within `near` of the line in image 2 (it finds all of them), the second the others
        near = band + _BAND_MARGIN / 2
        dist_a = _distances(unit2, x2, y2, a1, a2)
        dist_b = _distances(unit2, x2, y2, b1, b2)
        in_a, fresh = dist_a <= near, ~(dist_b <= near)
        i1 = np.concatenate([a1[in_a], b1[fresh]])
        i2 = np.concatenate([a2[in_a], b2[fresh]])
        dist2 = np.concatenate([dist_a[in_a], dist_b[fresh]])
        # Sampson: (x2^T F x1)^2 / (|F x1|_ab^2 + |F^T x2|_ab^2), x2^T F x1 = dist2 |F x1|_ab
        sq2 = unit2[3][i1]
        keep = dist2 * dist2 * sq2 <= max_error**2 * (sq2 + sq1[i2])
    elif kind == "H":
        mapped = _homogeneous(xy1) @ m.T
        with np.errstate(divide="ignore", invalid="ignore"):
            p = mapped[:, :2] / mapped[:, 2:]
        p[~np.isfinite(p).all(axis=1)] = np.inf
        i1, i2 = _window_pairs(xy2[:, 0], p[:, 0], max_error)
        keep = ((xy2[i2] - p[i1]) ** 2).sum(1) <= max_error**2
    else:
        raise ValueError(f"geometry kind must be 'F' or 'H', got {kind!r}")
    return i1[keep], i2[keep]


def _best_two(group: np.ndarray, other: np.ndarray, dist: np.ndarray, size: int) -> tuple:
    """Per group value (0..size-1): the nearest ``other`` and its distance, and the second
    nearest distance (inf when there is none). No candidate: other -1, distance inf."""
    order = np.argsort(group * 4.0 + dist, kind="stable")  # by group, then distance (< 4)
    g, d, o = group[order], dist[order], other[order]
    first = np.ones(len(g), dtype=bool)
    first[1:] = g[1:] != g[:-1]
    best_other = np.full(size, -1, dtype=np.int64)
    best = np.full(size, np.inf)
    second = np.full(size, np.inf)
    best_other[g[first]] = o[first]
    best[g[first]] = d[first]
    nxt = np.flatnonzero(first) + 1
    has_second = nxt < len(g)
    nxt = nxt[has_second]
    same = g[nxt] == g[nxt - 1]
    second[g[nxt[same]]] = d[nxt[same]]
    return best_other, best, second


def guided_matches(
    xy1: np.ndarray,
    xy2: np.ndarray,
    desc1: np.ndarray,
    desc2: np.ndarray,
    kind: str,
    matrix: np.ndarray,
    max_error: float = 4.0,
    max_ratio: float = 0.8,
    max_distance: float = 0.7,
    cross_check: bool = True,
) -> np.ndarray:
    """Matches of image 1's features to image 2's under a verified geometry (module steps 1-3).

    Args:
        xy1, xy2: (N1, 2), (N2, 2) keypoint coordinates.
        desc1, desc2: (N1, D), (N2, D) descriptors (any dtype; compared by cosine).
        kind, matrix: the geometry (:func:`candidate_pairs`).
        max_error: geometric tolerance, pixels (COLMAP: the verification's RANSAC max_error).
        max_ratio, max_distance, cross_check: COLMAP's SIFT matching options.
    Returns:
        (M, 2) int64 ``(i1, i2)`` rows, sorted by ``i1``; each index at most once.
    """
    n1, n2 = len(xy1), len(xy2)
    if len(desc1) != n1 or len(desc2) != n2:
        raise ValueError("one descriptor per keypoint expected")
    i1, i2 = candidate_pairs(xy1, xy2, kind, matrix, max_error)
    if len(i1) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    d1 = np.asarray(desc1, dtype=np.float32)
    d2 = np.asarray(desc2, dtype=np.float32)
    inv1 = 1.0 / np.maximum(np.linalg.norm(d1, axis=1), 1e-12)
    inv2 = 1.0 / np.maximum(np.linalg.norm(d2, axis=1), 1e-12)
    cos = np.einsum("ij,ij->i", d1[i1], d2[i2]) * inv1[i1] * inv2[i2]
    dist = np.arccos(np.clip(cos, -1.0, 1.0))
    best12, dist12, second12 = _best_two(i1, i2, dist, n1)
    ok12 = (best12 >= 0) & (dist12 <= max_distance) & (dist12 < max_ratio * second12)
    rows = np.flatnonzero(ok12)
    cols = best12[rows]
    if cross_check:
        best21, dist21, second21 = _best_two(i2, i1, dist, n2)
        ok21 = (dist21 <= max_distance) & (dist21 < max_ratio * second21)
        mutual = ok21[cols] & (best21[cols] == rows)
        rows, cols = rows[mutual], cols[mutual]
    return np.stack([rows, cols], axis=1).astype(np.int64)


# ---- on COLMAP's database ------------------------------------------------------------------
_F_CONFIGS = ("CALIBRATED", "UNCALIBRATED")  # geometries guided by F; by H:
_H_CONFIGS = ("PLANAR", "PANORAMIC", "PLANAR_OR_PANORAMIC")


def rematch_guided(
    database: str | os.PathLike,
    pairs: list[tuple[str, str]] | None,
    config: SfMConfig,
    progress: ProgressFn = no_progress,
) -> int:
    """Guided matching (:func:`guided_matches`) of the verified pairs in ``database``
    (``pairs``: only these ``(name1, name2)``; None: all): each pair's inlier matches are
    replaced by the guided matches under its verified F (or H), with COLMAP's default matching
    and verification tolerances. A pair whose guided matches are fewer than verification's
    minimum keeps its matches. Pairs run on ``config.num_threads`` threads.

    Returns:
        the number of pairs matched again.
    """
    tolerances = pycolmap.TwoViewGeometryOptions()
    sift = pycolmap.SiftMatchingOptions()
    kinds = {int(getattr(pycolmap.TwoViewGeometryConfiguration, n)): "F" for n in _F_CONFIGS}
    kinds |= {int(getattr(pycolmap.TwoViewGeometryConfiguration, n)): "H" for n in _H_CONFIGS}
    with open_database(database) as db:
        name_of = {int(img.image_id): img.name for img in db.read_all_images()}
        wanted = None if pairs is None else {tuple(sorted(p)) for p in pairs}
        jobs = []
        for pair_id, geometry in zip(*db.read_two_view_geometries(), strict=True):
            ids = tuple(int(i) for i in pycolmap.pair_id_to_image_pair(pair_id))
            kind = kinds.get(int(geometry.config))
            if kind is None or len(geometry.inlier_matches) == 0:
                continue  # unverified or degenerate: nothing to guide by
            if wanted is not None and tuple(sorted(name_of[i] for i in ids)) not in wanted:
                continue
            jobs.append((ids, geometry, kind))
        used = sorted({i for ids, _, _ in jobs for i in ids})
        xy = {i: np.ascontiguousarray(db.read_keypoints(i)[:, :2], dtype=np.float64) for i in used}
        desc = {i: db.read_descriptors(i).data for i in used}

        def match(job) -> np.ndarray:
            (a, b), geometry, kind = job
            matrix = geometry.F if kind == "F" else geometry.H
            return guided_matches(
                xy[a],
                xy[b],
                desc[a],
                desc[b],
                kind,
                matrix,
                max_error=tolerances.ransac.max_error,
                max_ratio=sift.max_ratio,
                max_distance=sift.max_distance,
                cross_check=sift.cross_check,
            )

        task = f"SfM: matching (guided, {len(jobs)} pairs)"
        progress(task, 0, len(jobs))
        threads = colmap_threads(config.num_threads)
        with ThreadPoolExecutor(threads if threads > 0 else os.cpu_count() or 1) as pool:
            for k, (job, found) in enumerate(zip(jobs, pool.map(match, jobs), strict=True)):
                (a, b), geometry, _ = job
                if len(found) >= tolerances.min_num_inliers:
                    geometry.inlier_matches = found.astype(np.uint32)
                    db.update_two_view_geometry(a, b, geometry)
                progress(task, k + 1, len(jobs))
    return len(jobs)


def guided_pairs(database: str | os.PathLike, registered: set[str]) -> list[tuple[str, str]]:
    """The pairs re-matched after a first model: verified pairs (at least one inlier) that
    involve an image not in ``registered``.

    Returns:
        ``(name1, name2)`` sorted, in the database's order within a pair.
    """
    with open_database(database) as db:
        name_of = {int(img.image_id): img.name for img in db.read_all_images()}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    out = []
    for pair_id, count in zip(pair_ids, inliers, strict=True):
        if count <= 0:
            continue
        a, b = (name_of[int(i)] for i in pycolmap.pair_id_to_image_pair(pair_id))
        if a not in registered or b not in registered:
            out.append((a, b))
    return sorted(out)


def rematch_unregistered(
    database: str | os.PathLike,
    registered: list[str],
    num_images: int,
    config: SfMConfig,
    progress: ProgressFn = no_progress,
) -> dict:
    """Guided matching of the :func:`guided_pairs` of a first model that registered
    ``registered`` of ``num_images`` images.

    Returns:
        ``{"pairs": pairs selected, "matched": pairs matched again}`` (no pairs: nothing
        guidance could change, the database untouched).
    """
    pairs = guided_pairs(database, set(registered))
    log.info(
        "SfM registered %d of %d images; matching again with guided matching (%d pairs)",
        len(registered),
        num_images,
        len(pairs),
    )
    matched = rematch_guided(database, pairs, config, progress) if pairs else 0
    return {"pairs": len(pairs), "matched": matched}
