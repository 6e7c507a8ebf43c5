import numpy as np
import pytest

from raymvs_cli.config import DepthRangeConfig
from raymvs_cli.depth_range import estimate_depth_ranges, robust_depth_range
from raymvs_cli.errors import RaymvsError
from raymvs_cli.sparse import SparsePoints
from raymvs_cli.types import View

K = np.array([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]])
CFG = DepthRangeConfig()


def _points_at_depths(z, rng):
    xy = rng.uniform(-0.4, 0.4, (len(z), 2)) * np.asarray(z)[:, None]  # inside the image
    return np.concatenate([xy, np.asarray(z)[:, None]], axis=1)


def test_plain_range_and_padding():
    z = np.linspace(4.0, 6.0, 1001)
    lo, hi = robust_depth_range(z, CFG)
    p1, p99 = 4.02, 5.98  # percentiles of the uniform grid
    pad = 0.1 * (p99 - p1)
    assert lo == pytest.approx(p1 - pad, rel=1e-6)
    assert hi == pytest.approx(p99 + pad, rel=1e-6)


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
    lo, hi = robust_depth_range(np.full(100, 10.0), CFG)
    assert lo == pytest.approx(9.8) and hi == pytest.approx(10.2)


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
    ranges = estimate_depth_ranges(views, points, CFG)
    assert 3.5 < ranges[0][0] < 4.0 and 6.0 < ranges[0][1] < 6.5
    assert ranges[1] == pytest.approx(ranges[0])  # fallback: all points inside its image
    assert ranges[2] == pytest.approx(ranges[0])  # nothing in front: the scene's range
    assert "observes only 5 sparse points" in caplog.text


def test_no_points_at_all_is_an_error():
    views = [View("a", None, K, np.eye(4), 100, 100)]
    with pytest.raises(RaymvsError, match="depth range"):
        estimate_depth_ranges(views, SparsePoints.empty(), CFG)
