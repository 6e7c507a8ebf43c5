"""NCC refinement of the depth (mvs/ncc_refine.py) on exactly rendered textured planes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _planes import look_at, plane_depth

from raymvs_cli.mvs.ncc_refine import INTERVAL_PLANES, NccOptions, ncc_profile_at, ncc_refine

H, W = 96, 128
K = np.array([[110.0, 0, 63.5], [0, 110.0, 47.5], [0, 0, 1]])
NORMAL = np.array([0.25, -0.1, 1.0]) / np.linalg.norm([0.25, -0.1, 1.0])  # a slanted plane
OFFSET = float(NORMAL @ np.array([0.0, 0.0, 10.0]))


def texture(X: np.ndarray) -> np.ndarray:
    """Grey level of world points: a few sinusoids (band-limited, so bilinear warps are exact
    to well below a pixel)."""
    x, y, z = X[..., 0], X[..., 1], X[..., 2]
    g = 0.5 + 0.15 * np.sin(7.1 * x + 2.3 * y) + 0.12 * np.sin(3.7 * y - 5.3 * x + 1.0 * z)
    return g + 0.1 * np.sin(9.7 * y + 1.3 * x + 0.4)


def render(cam_from_world: np.ndarray, flat: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(3, H, W) image in [0, 1] and (H, W) depth of the plane seen by the camera."""
    d = plane_depth(K, cam_from_world, NORMAL, OFFSET, W, H).astype(np.float64)
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T * d[..., None]
    world_from_cam = np.linalg.inv(cam_from_world)
    X = cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    g = np.full((H, W), 0.5) if flat else texture(X)
    return np.repeat(g[None], 3, 0).astype(np.float32), d.astype(np.float32)


def scene(flat: bool = False):
    centres = [(0.0, 0.0, 0.0), (1.0, 0.1, 0.0), (-0.9, -0.2, 0.1)]  # baselines ~1/10 depth
    T = np.stack([look_at(c, (0.0, 0.0, 10.0)) for c in centres])
    rendered = [render(t, flat) for t in T]
    images = torch.as_tensor(np.stack([r[0] for r in rendered]))
    Ks = torch.as_tensor(np.stack([K] * 3), dtype=torch.float32)
    return images, Ks, torch.as_tensor(T, dtype=torch.float32), torch.as_tensor(rendered[0][1])


def test_refinement_recovers_an_offset_depth_on_a_textured_slanted_plane():
    images, Ks, T, gt = scene()
    interval = 0.01 * gt  # 1 % of the depth per coarse interval (about 0.1 px of disparity)
    start = gt + 0.4 * interval
    depth, accepted, score = ncc_refine(images, Ks, T, start, interval, NccOptions())
    inner = torch.zeros(H, W, dtype=torch.bool)
    inner[8:-8, 8:-8] = True
    assert accepted[inner].float().mean() > 0.9
    err_before = ((start - gt) / interval)[inner & accepted].abs()
    err_after = ((depth - gt) / interval)[inner & accepted].abs()
    assert err_before.median() == pytest.approx(0.4, abs=1e-4)
    assert err_after.median() < 0.05  # a fifth of the 0.25-interval sample spacing and better
    assert score[inner].median() > 0.95
    # pixels not accepted are left exactly as they were
    torch.testing.assert_close(depth[~accepted], start[~accepted], rtol=0, atol=0)


def test_refinement_leaves_textureless_masked_and_invalid_pixels_alone():
    images, Ks, T, gt = scene(flat=True)
    interval = 0.01 * gt
    start = gt + 0.4 * interval
    depth, accepted, _ = ncc_refine(images, Ks, T, start, interval, NccOptions())
    assert not accepted.any()
    torch.testing.assert_close(depth, start, rtol=0, atol=0)

    images, Ks, T, gt = scene()
    start = gt + 0.4 * interval
    start[10:20, 10:20] = float("nan")
    start[30:40, 30:40] = 0.0
    mask = torch.ones(H, W, dtype=torch.bool)
    mask[50:60, 50:60] = False
    depth, accepted, _ = ncc_refine(images, Ks, T, start, interval, NccOptions(), mask)
    assert torch.isnan(depth[10:20, 10:20]).all() and (depth[30:40, 30:40] == 0).all()
    assert not accepted[10:20, 10:20].any() and not accepted[30:40, 30:40].any()
    assert not accepted[50:60, 50:60].any()
    torch.testing.assert_close(depth[50:60, 50:60], start[50:60, 50:60], rtol=0, atol=0)
    assert accepted[60:80, 60:100].float().mean() > 0.9  # the rest of the image still is


def test_bands_and_masks_do_not_change_the_result(monkeypatch):
    """Scoring in row bands cropped to the pixels to refine is the whole-image computation, bit
    for bit, and a mask only selects pixels: the others' scores do not depend on it."""
    import raymvs_cli.models.extensions.photo_search as photo_search

    images = torch.cat([scene()[0], scene()[0][1:2].flip(-1)])  # a 4th view, to use top-2 of 3
    Ks = torch.as_tensor(np.stack([K] * 4), dtype=torch.float32)
    T = torch.cat([scene()[2], scene()[2][1:2]])
    gt = scene()[3]
    interval = 0.01 * gt
    start = gt + 0.4 * interval
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[5:40, 20:70] = True
    mask[70:90, 100:120] = True
    monkeypatch.setattr(photo_search, "BAND_ROWS", 16)
    banded = ncc_refine(images, Ks, T, start, interval, NccOptions(), mask)
    all_pixels = ncc_refine(images, Ks, T, start, interval, NccOptions())
    monkeypatch.setattr(photo_search, "BAND_ROWS", H)
    whole = ncc_refine(images, Ks, T, start, interval, NccOptions(), mask)
    for a, b in zip(banded, whole, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(banded, all_pixels, strict=True):
        torch.testing.assert_close(a[mask], b[mask], rtol=0, atol=0)
    assert (banded[2][~mask] == -1).all() and not banded[1][~mask].any()
    assert banded[1][mask].float().mean() > 0.8


def test_mean_of_best_is_topk():
    from raymvs_cli.models.extensions.photo_search import _mean_of_best

    x = torch.randn(5, 7, 9)
    x[2, 0, 0] = x[4, 0, 0]  # ties
    for top in range(1, 6):
        expected = x.topk(top, 0).values.mean(0) if top < 5 else x.mean(0)
        torch.testing.assert_close(_mean_of_best(x, top), expected, rtol=0, atol=0)


def test_a_peak_outside_the_searched_range_is_not_taken():
    images, Ks, T, gt = scene()
    interval = 0.01 * gt
    start = gt + 2.5 * interval  # the true depth lies beyond a fixed +-2 interval search
    fixed = NccOptions(half_range=2.0, samples=25, range_px=0.0)
    depth, accepted, _ = ncc_refine(images, Ks, T, start, interval, fixed)
    inner = torch.zeros(H, W, dtype=torch.bool)
    inner[8:-8, 8:-8] = True
    assert accepted[inner].float().mean() < 0.05  # the best score sits at the range's end
    wider = NccOptions(half_range=3.0, samples=25, range_px=0.0)
    depth, accepted, _ = ncc_refine(images, Ks, T, start, interval, wider)
    assert accepted[inner].float().mean() > 0.9
    assert ((depth - gt) / interval)[inner & accepted].abs().median() < 0.05


def test_the_profile_at_a_pixel_is_the_search_the_refinement_ran():
    """``ncc_profile_at`` (what ``raymvs depth --ray`` plots): the depths tried at one pixel,
    centred on its start depth, and scores whose peak is the refinement's score there and whose
    best sample is next to the depth the refinement took."""
    images, Ks, T, gt = scene()
    interval = 0.01 * gt
    start = gt + 0.4 * interval
    options = NccOptions(range_px=0.5)
    depth, accepted, score = ncc_refine(images, Ks, T, start, interval, options)
    for u, v in ((64, 48), (20, 70), (100, 15)):
        assert accepted[v, u]
        depths, scores = ncc_profile_at(images, Ks, T, start, interval, (u, v), options)
        assert depths.shape == scores.shape == (options.samples,)
        mid = options.samples // 2
        assert float(depths[mid]) == pytest.approx(float(start[v, u]), rel=1e-6)
        assert torch.all(depths[1:] > depths[:-1])
        assert float(scores.max()) == pytest.approx(float(score[v, u]), abs=0.02)
        step = float(depths[1] - depths[0])
        assert abs(float(depths[scores.argmax()] - depth[v, u])) <= step
        assert float(depths[0]) < float(gt[v, u]) < float(depths[-1])


def test_range_in_pixels_sets_each_pixels_half_range():
    images, Ks, T, gt = scene()
    interval = 0.01 * gt  # here one interval moves the projection by about 0.1 px
    start = gt + 2.5 * interval
    inner = torch.zeros(H, W, dtype=torch.bool)
    inner[8:-8, 8:-8] = True

    def took(**kw):
        options = NccOptions(**{"half_range": 6.0, "samples": 49, **kw})
        depth, accepted, _ = ncc_refine(images, Ks, T, start, interval, options)
        return accepted[inner].float().mean(), depth

    # +-0.15 px is under 2 intervals: the true depth, 2.5 intervals off, is out of reach
    assert took(range_px=0.15)[0] < 0.05
    # +-0.5 px is over 4 intervals: found, as precisely as by a fixed search
    share, depth = took(range_px=0.5)
    assert share > 0.9
    assert ((depth - gt) / interval)[inner].abs().median() < 0.05
    # the half-range is clamped to [min_range, half_range] intervals
    assert took(range_px=0.5, half_range=2.0)[0] < 0.05
    assert took(range_px=0.01, min_range=3.0)[0] > 0.9


@pytest.mark.parametrize(
    "bad",
    [
        dict(samples=4),
        dict(samples=1),
        dict(half_range=0.0),
        dict(radius=0),
        dict(top=0),
        dict(min_score=1.0),
        dict(range_px=-1.0),
        dict(range_px=4.0, min_range=0.0),
    ],
)
def test_options_are_checked(bad):
    with pytest.raises(ValueError):
        NccOptions(**bad)


def test_predict_depth_refines_and_keeps_the_network_depth():
    from raymvs_cli.models.config import ModelConfig
    from raymvs_cli.models.raymvsnet import RayMVSNet
    from raymvs_cli.mvs.inference import predict_depth

    torch.manual_seed(0)
    model = RayMVSNet(ModelConfig(unet_base_channels=8, num_depth=16)).eval()
    images, Ks, T, gt = scene()
    lo, hi = float(gt.min()) * 0.9, float(gt.max()) * 1.1
    plain = predict_depth(model, images, Ks, T, lo, hi, ray_stride=2)
    refined = predict_depth(model, images, Ks, T, lo, hi, ray_stride=2, ncc={})
    np.testing.assert_array_equal(refined["depth_network"], plain["depth"])
    np.testing.assert_array_equal(refined["confidence"], plain["confidence"])
    took = refined["ncc_refined"]
    assert took.dtype == bool and took.shape == (H, W)
    np.testing.assert_array_equal(refined["depth"][~took], plain["depth"][~took])
    # the search spans +-half_range intervals of INTERVAL_PLANES planes (not the model's 16, nor
    # the planes chosen at inference): accepted pixels moved at most so far
    reach = NccOptions().half_range * (hi - lo) / (INTERVAL_PLANES - 1)
    moved = np.abs(refined["depth"] - plain["depth"])[took]
    assert moved.max() <= reach * (1 + 1e-4)
    finer = predict_depth(model, images, Ks, T, lo, hi, ray_stride=2, ncc={}, num_depth=32)
    moved_finer = np.abs(finer["depth"] - finer["depth_network"])[finer["ncc_refined"]]
    assert moved_finer.max() <= reach * (1 + 1e-4)
    assert refined["ncc_score"].shape == (H, W)


@pytest.mark.parametrize("radius, size", [(1, (5, 7)), (3, (20, 31)), (3, (4, 4)), (5, (9, 30))])
def test_box_mean_matches_brute_force_at_borders(radius, size):
    from raymvs_cli.models.extensions.photo_search import _box, _window_count

    H, W = size
    x = torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(radius))
    got = _box(x, radius, _window_count(H, W, radius, x.device).reciprocal())
    want = torch.zeros_like(x)
    for i in range(H):
        for j in range(W):
            window = x[
                ..., max(0, i - radius) : i + radius + 1, max(0, j - radius) : j + radius + 1
            ]
            want[..., i, j] = window.mean((-1, -2))
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
