import numpy as np
import pytest

from raymvs_cli.config import DepthRangeConfig
from raymvs_cli.core.errors import RaymvsError
from raymvs_cli.core.sparse import SparsePoints
from raymvs_cli.core.types import View
from raymvs_cli.mvs.depth_range import estimate_depth_ranges, robust_depth_range

K = np.array([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]])
CFG = DepthRangeConfig()
NARROW = DepthRangeConfig(near_padding=0.1)


def _points_at_depths(z, rng):
    xy = rng.uniform(-0.4, 0.4, (len(z), 2)) * np.asarray(z)[:, None]  # inside the image
    return np.concatenate([xy, np.asarray(z)[:, None]], axis=1)


def test_plain_range_and_padding():
    z = np.linspace(4.0, 6.0, 1001)
    lo, hi = robust_depth_range(z, NARROW)
    p1, p99 = 4.02, 5.98  # percentiles of the uniform grid
    pad = 0.1 * (p99 - p1)
    assert lo == pytest.approx(p1 - pad, rel=1e-6)
    assert hi == pytest.approx(p99 + pad, rel=1e-6)


def test_the_near_end_has_its_own_padding():
    z = np.linspace(4.0, 6.0, 1001)
    lo, hi = robust_depth_range(z, DepthRangeConfig(near_padding=0.4, padding=0.1))
    assert lo == pytest.approx(4.02 - 0.4 * 1.96, rel=1e-6)
    assert hi == pytest.approx(5.98 + 0.1 * 1.96, rel=1e-6)
    # never below half the near percentile: depths stay positive
    lo, _ = robust_depth_range(z, DepthRangeConfig(near_padding=5.0))
    assert lo == pytest.approx(0.5 * 4.02, rel=1e-6)
    with pytest.raises(ValueError, match="paddings"):
        DepthRangeConfig(near_padding=-0.1)


def test_background_outliers_do_not_blow_up_range():
    rng = np.random.default_rng(0)
    z = np.concatenate([rng.uniform(4.0, 6.0, 900), rng.uniform(500, 1000, 100)])  # 10 % sky
    lo, hi = robust_depth_range(z, CFG)
    # the 99th percentile is ~950: the log-MAD clamp keeps it near 2x the median (~5.1)
    assert 3.0 < lo < 4.0
    assert 6.0 < hi < 11.0  # instead of ~1000
    # a few points very close to the camera do not pull depth_min to ~0 either
    z2 = np.concatenate([rng.uniform(4.0, 6.0, 900), rng.uniform(1e-4, 1e-3, 60)])
    lo2, hi2 = robust_depth_range(z2, CFG)
    assert lo2 > 2.0 and hi2 < 7.0


def test_scale_free():
    rng = np.random.default_rng(1)
    z = np.concatenate([rng.uniform(4.0, 6.0, 500), rng.uniform(100, 200, 30)])
    a = np.array(robust_depth_range(z, CFG))
    b = np.array(robust_depth_range(z * 1000.0, CFG))
    np.testing.assert_allclose(b, a * 1000.0, rtol=1e-9)


def test_flat_scene_gets_a_positive_width():
    lo, hi = robust_depth_range(np.full(100, 10.0), NARROW)
    assert lo == pytest.approx(9.8) and hi == pytest.approx(10.2)


def test_tight_cluster_does_not_cut_the_rest_of_the_scene():
    # most points on one textured surface at 5.0, the rest of the scene between 3 and 8: the
    # MAD of log depth is tiny, and 6 MADs alone would keep only ~4.9 .. 5.1
    rng = np.random.default_rng(3)
    z = np.concatenate([rng.normal(5.0, 0.01, 900), rng.uniform(3.0, 8.0, 100)])
    lo, hi = robust_depth_range(z, CFG)
    assert lo < 3.3 and hi > 7.8  # the 1st / 99th percentiles are ~3.5 / ~7.5
    clamp_alone = DepthRangeConfig(min_clamp_ratio=1.0)  # the MAD clamp without its floor
    lo_mad, hi_mad = robust_depth_range(z, clamp_alone)
    assert lo_mad > 4.5 and hi_mad < 5.5
    assert hi < 11.0  # the floor is a clamp too: at most 2x the median (+ padding)


def test_near_end_from_points_projecting_into_the_image():
    rng = np.random.default_rng(4)
    observed = rng.uniform(4.0, 9.0, 300)
    near = np.concatenate([observed, rng.uniform(2.6, 3.0, 100)])  # a featureless foreground
    lo, hi = robust_depth_range(observed, CFG, near)
    assert lo < 2.6 and hi >= robust_depth_range(observed, CFG)[1]  # padding grows with it
    assert robust_depth_range(observed, CFG)[0] > 3.0  # without it the foreground is lost
    assert robust_depth_range(observed, CFG, near[:5])[0] > 3.0  # too few to count


def test_views_use_projected_points_for_the_near_end():
    rng = np.random.default_rng(5)
    xyz = _points_at_depths(np.concatenate([rng.uniform(4.0, 6.0, 300), np.full(50, 2.4)]), rng)
    views = [View("a", None, K, np.eye(4), 100, 100), View("b", None, K, np.eye(4), 100, 100)]
    tracks = [[0, 1] if p < 300 else [1] for p in range(350)]  # a does not see the near points
    points = SparsePoints.from_tracks(xyz, tracks)
    ranges = estimate_depth_ranges(views, points, CFG)
    assert ranges[0][0] < 2.4
    off = estimate_depth_ranges(views, points, DepthRangeConfig(near_from_projected=False))
    assert off[0][0] > 2.4


def test_views_and_fallback(caplog):
    rng = np.random.default_rng(2)
    xyz = _points_at_depths(rng.uniform(4.0, 6.0, 300), rng)
    views = [
        View("a", None, K, np.eye(4), 100, 100),
        View("b", None, K, np.eye(4), 100, 100),
        View("c", None, K, np.diag([-1.0, 1.0, -1.0, 1.0]), 100, 100),  # looks away
    ]
    # view a observes everything, view b only 5 points, view c none and sees none in front
    tracks = [[0] + ([1] if p < 5 else []) for p in range(300)]
    points = SparsePoints.from_tracks(xyz, tracks)
    ranges = estimate_depth_ranges(views, points, NARROW)
    assert 3.5 < ranges[0][0] < 4.0 and 6.0 < ranges[0][1] < 6.5
    assert ranges[1] == pytest.approx(ranges[0])  # fallback: all points inside its image
    assert ranges[2] == pytest.approx(ranges[0])  # nothing in front: the scene's range
    assert "observes only 5 sparse points" in caplog.text


def test_no_points_at_all_is_an_error():
    views = [View("a", None, K, np.eye(4), 100, 100)]
    with pytest.raises(RaymvsError, match="depth range"):
        estimate_depth_ranges(views, SparsePoints.empty(), CFG)


def test_points_by_view_is_points_of_view_for_every_view():
    rng = np.random.default_rng(0)
    sp = SparsePoints(rng.random((50, 3)), rng.integers(0, 50, 400), rng.integers(0, 6, 400))
    grouped = sp.points_by_view(8)  # views 6 and 7 observe nothing
    assert len(grouped) == 8 and grouped[6].size == 0 and grouped[7].size == 0
    for i in range(8):
        np.testing.assert_array_equal(grouped[i], sp.points_of_view(i))
