from dataclasses import replace

import numpy as np
import pytest
import torch
from _planes import look_at, plane_depth, project

from raymvs_cli.config import FilterConfig, preset
from raymvs_cli.core.types import View
from raymvs_cli.mvs.filtering import filter_depth, filter_view, reproject_source

K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
W, H = 32, 24


def t(x):
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def run(ref_depth, src_depths, Ts, config, conf=None, K_list=None):
    K_list = K_list or [K] * (1 + len(src_depths))
    return filter_depth(
        torch.from_numpy(np.asarray(ref_depth, np.float32)),
        None if conf is None else torch.from_numpy(np.asarray(conf, np.float32)),
        t(K_list[0]),
        t(Ts[0]),
        [torch.from_numpy(np.asarray(d, np.float32)) for d in src_depths],
        [t(k) for k in K_list[1:]],
        [t(T) for T in Ts[1:]],
        config,
    )


def test_identical_cameras_hand_computed():
    # 3x4 depth maps, identity pose for both: the round trip lands on the same pixel.
    Ki = np.eye(3)
    ref = np.array([[1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 1.0, 1.0], [0.0, 2.0, 2.0, 2.0]])
    src = ref * 1.005  # 0.5 % deeper: within the 1 % tolerance
    src[1, 3] = 1.02  # 2 % deeper: inconsistent
    cfg = FilterConfig(
        conf_threshold=0.0, max_rel_depth_diff=0.01, min_consistent=1, sample_mode="nearest"
    )
    out = run(ref, [src], [np.eye(4), np.eye(4)], cfg, K_list=[Ki, Ki])
    expected = ref > 0
    expected[1, 3] = False
    np.testing.assert_array_equal(out["mask"].numpy(), expected)
    np.testing.assert_array_equal(out["num_consistent"].numpy(), expected.astype(int))
    avg = np.where(expected, (ref + src) / 2, 0.0)
    np.testing.assert_allclose(out["depth"].numpy(), avg, rtol=1e-6)


def test_tight_level_two_close_views_suffice():
    # identity cameras, ref depth 2 at 4 pixels; three sources deeper by these fractions:
    Ki = np.eye(3)
    ref = np.full((1, 4), 2.0)
    rel = np.array(
        [
            [0.001, 0.002, 0.020],  # two within the tight 0.25 %, one off: kept by the tight level
            [0.001, 0.004, 0.020],  # one tight, one loose, one off: 1 tight, 2 loose: dropped
            [0.004, 0.004, 0.004],  # three within the loose 0.5 %: kept by the base level
            [0.001, 0.020, 0.020],  # one tight only: dropped
        ]
    )
    srcs = [ref * (1 + rel[:, k][None, :]) for k in range(3)]
    Ts = [np.eye(4)] * 4
    cfg = FilterConfig(
        conf_threshold=0.0,
        max_rel_depth_diff=0.005,
        min_consistent=3,
        tight_consistent=2,
        tight_factor=0.5,
        sample_mode="nearest",
    )
    out = run(ref, srcs, Ts, cfg, K_list=[Ki] * 4)
    np.testing.assert_array_equal(out["mask"].numpy()[0], [True, False, True, False])
    np.testing.assert_array_equal(out["num_consistent"].numpy()[0], [2, 2, 3, 1])
    np.testing.assert_array_equal(out["num_tight"].numpy()[0], [2, 1, 0, 1])
    # the kept depth averages the reference with every source within the loose thresholds
    ok = rel < 0.005
    avg = 2.0 * (1 + (ok * (1 + rel)).sum(1)) / (1 + ok.sum(1))
    np.testing.assert_allclose(out["depth"].numpy()[0, [0, 2]], avg[[0, 2]], rtol=1e-6)
    off = run(ref, srcs, Ts, replace(cfg, tight_consistent=0), K_list=[Ki] * 4)
    np.testing.assert_array_equal(off["mask"].numpy()[0], [False, False, True, False])


def test_confidence_threshold():
    ref = np.full((3, 4), 2.0)
    conf = np.array([[0.1, 0.5, 0.9, 1.0]] * 3)
    cfg = FilterConfig(conf_threshold=0.5, min_consistent=1, sample_mode="nearest")
    out = run(ref, [ref], [np.eye(4), np.eye(4)], cfg, conf=conf, K_list=[np.eye(3)] * 2)
    np.testing.assert_array_equal(out["confident"].numpy(), conf >= 0.5)
    np.testing.assert_array_equal(out["mask"].numpy(), conf >= 0.5)


def _two_views():
    T0 = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 5.0])
    T1 = look_at([0.6, 0.1, 0.0], [0.0, 0.0, 5.0])
    normal = np.array([0.2, -0.1, 1.0])
    normal /= np.linalg.norm(normal)
    offset = 5.0 * normal[2]
    d0 = plane_depth(K, T0, normal, offset, W, H)
    d1 = plane_depth(K, T1, normal, offset, W, H)
    return T0, T1, d0, d1


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_plane_two_cameras_consistent(mode):
    T0, T1, d0, d1 = _two_views()
    # expected: every ref pixel whose plane point projects inside the source image (bilinear
    # needs its four neighbours inside, i.e. within [0, W-1] x [0, H-1])
    X = np.linalg.inv(T0)[:3, :3] @ (
        np.linalg.inv(K)
        @ np.stack([*np.meshgrid(np.arange(W), np.arange(H)), np.ones((H, W))], 0).reshape(3, -1)
        * d0.reshape(1, -1)
    )
    uv, _ = project(K, T1, (X + np.linalg.inv(T0)[:3, 3:4]).T)
    if mode == "bilinear":
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    else:
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5)
        inside &= uv[:, 1] < H - 0.5
    margin = np.minimum.reduce([uv[:, 0], W - 1 - uv[:, 0], uv[:, 1], H - 1 - uv[:, 1]])
    clear = np.abs(margin) > 0.05  # ignore pixels landing within rounding of the border
    cfg = FilterConfig(conf_threshold=0.0, min_consistent=1, sample_mode=mode)
    out = run(d0, [d1], [T0, T1], cfg)
    mask = out["mask"].numpy().reshape(-1)
    assert inside.sum() > 0.5 * W * H
    np.testing.assert_array_equal(mask[clear], inside[clear])
    if mode == "bilinear":  # a plane is exact under bilinear interpolation up to float error
        kept = out["mask"].numpy()
        np.testing.assert_allclose(out["depth"].numpy()[kept], d0[kept], rtol=2e-3)


def test_reprojection_error_on_a_plane():
    T0, T1, d0, d1 = _two_views()
    rel = t(T1 @ np.linalg.inv(T0))
    errs = {}
    for mode in ("nearest", "bilinear"):
        err, depth, valid = reproject_source(
            torch.from_numpy(d0), t(K), torch.from_numpy(d1), t(K), rel, mode
        )
        assert valid.sum() > 0.5 * W * H
        errs[mode] = err[valid].numpy()
        np.testing.assert_allclose(depth[valid].numpy(), d0[valid.numpy()], rtol=0.02)
    # the round trip starts from the exact projection; only the depth read there differs:
    # bilinear is exact on a plane (float error), nearest is off by the depth slope
    assert errs["bilinear"].max() < 2e-3
    assert 1e-3 < errs["nearest"].max() < 0.2


def test_plane_perturbed_fails():
    T0, T1, d0, d1 = _two_views()
    cfg = FilterConfig(conf_threshold=0.0, min_consistent=1)
    out = run(d0, [d1 * 1.05], [T0, T1], cfg)  # 5 % too deep: round trip misses in px and z
    assert out["mask"].sum() == 0
    # a perturbation in a patch only removes that patch
    bad = d1.copy()
    bad[8:16, 10:20] *= 1.2
    good = run(d0, [d1], [T0, T1], cfg)["mask"].numpy()
    partial = run(d0, [bad], [T0, T1], cfg)["mask"].numpy()
    assert 0 < partial.sum() < good.sum()
    assert not (partial & ~good).any()


def test_min_consistent_clamped_to_number_of_sources():
    ref = np.full((3, 4), 2.0)
    eye = [np.eye(4)] * 3
    cfg = FilterConfig(
        conf_threshold=0.0, min_consistent=3, tight_consistent=0, sample_mode="nearest"
    )
    out = run(ref, [ref, ref], eye, cfg, K_list=[np.eye(3)] * 3)  # 2 sources: need 2
    assert out["mask"].all()
    out = run(ref, [ref, ref * 1.5], eye, cfg, K_list=[np.eye(3)] * 3)  # only 1 agrees
    assert not out["mask"].any()
    three = run(ref, [ref, ref, ref * 1.5], [np.eye(4)] * 4, cfg, K_list=[np.eye(3)] * 4)
    assert not three["mask"].any()  # 3 sources, 2 agree < 3
    tight = run(ref, [ref, ref, ref * 1.5], [np.eye(4)] * 4, replace(cfg, tight_consistent=2))
    assert tight["mask"].all()  # ... unless 2 closely agreeing views suffice
    one = run(ref, [ref, ref * 1.5], eye, replace(cfg, tight_consistent=2), K_list=[np.eye(3)] * 3)
    assert not one["mask"].any()  # 2 sources: need min(2, 2) tight ones, only 1 agrees


def test_invalid_depths_never_kept():
    ref = np.array([[np.nan, -1.0, 0.0, 2.0]])
    cfg = FilterConfig(conf_threshold=0.0, min_consistent=1, sample_mode="nearest")
    out = run(ref, [np.full((1, 4), 2.0)], [np.eye(4)] * 2, cfg, K_list=[np.eye(3)] * 2)
    np.testing.assert_array_equal(out["mask"].numpy(), [[False, False, False, True]])


def test_bilinear_rejects_invalid_neighbours():
    # the source has a hole; bilinear sampling next to it must not blend with zero depth
    ref = np.full((4, 6), 2.0)
    src = ref.copy()
    src[:, 3] = 0.0
    Ki = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])
    T1 = np.eye(4)
    T1[0, 3] = 0.25  # at depth 2 with f = 1: the source pixel is u + 0.125
    cfg = FilterConfig(conf_threshold=0.0, min_consistent=1, sample_mode="bilinear")
    out = run(ref, [src], [np.eye(4), T1], cfg, K_list=[Ki, Ki])
    mask = out["mask"].numpy()
    # u_src = u + 0.125: columns 2 and 3 touch the hole, column 5 falls outside
    np.testing.assert_array_equal(mask[0], [True, True, False, False, True, False])


def test_filter_view_with_different_source_size():
    T0, T1, d0, _ = _two_views()
    K1 = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])  # the source at 2x
    normal = np.array([0.2, -0.1, 1.0])
    normal /= np.linalg.norm(normal)
    d1 = plane_depth(K1, T1, normal, 5.0 * normal[2], 2 * W, 2 * H)
    views = [View("a", None, K, T0, W, H), View("b", None, K1, T1, 2 * W, 2 * H)]
    depths = {0: (d0, np.ones_like(d0)), 1: (d1, np.ones_like(d1))}
    cfg = FilterConfig(conf_threshold=0.5, min_consistent=3)
    res = filter_view(0, views, [1], depths.__getitem__, cfg)
    assert res.kept > 0.5 * W * H
    np.testing.assert_allclose(res.depth[res.mask], d0[res.mask], rtol=2e-3)


def test_presets_thresholds():
    assert preset("default").filter.max_reproj_error == 1.0
    assert preset("default").filter.max_rel_depth_diff == 0.005
    assert preset("default").filter.min_consistent == 3
    assert preset("default").filter.tight_consistent == 2
    assert preset("default").filter.tight_factor == 0.5
    assert preset("fast").filter.max_rel_depth_diff == 0.01
    assert preset("strict").filter.tight_consistent == 0
    assert preset("strict").filter.max_reproj_error == 0.3
    assert preset("strict").filter.max_rel_depth_diff == 0.001


def test_no_sources_keeps_nothing():
    ref = np.full((3, 4), 2.0)
    out = run(ref, [], [np.eye(4)], FilterConfig(conf_threshold=0.0), K_list=[np.eye(3)])
    assert not out["mask"].any() and out["num_consistent"].sum() == 0
