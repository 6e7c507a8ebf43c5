"""Geometry: hand-computed cases, round trips, plane-sweep warping, gradcheck."""

import math

import numpy as np
import torch

from raymvs_cli.core.geometry import (
    fetch_point_features,
    homography_warp,
    pixel_grid,
    project_points,
    sample_image,
    unproject_depth,
)
from raymvs_cli.core.types import View
from raymvs_cli.synthetic.cameras import look_at as synth_look_at


def look_at(center, target):
    """cam_from_world looking from ``center`` at ``target``, image y down along world -y."""
    return synth_look_at(center, target, up=np.array([0.0, 1.0, 0.0]))


def test_unproject_identity_hand_computed():
    K = torch.eye(3)[None]
    T = torch.eye(4)[None]
    depth = torch.full((1, 3, 4), 2.0)
    pts = unproject_depth(depth, K, T)
    # pixel (u=3, v=1) with identity K lies on the ray (3, 1, 1): at depth 2 -> (6, 2, 2)
    assert torch.allclose(pts[0, 1, 3], torch.tensor([6.0, 2.0, 2.0]))
    assert torch.allclose(pts[0, 0, 0], torch.tensor([0.0, 0.0, 2.0]))


def test_project_hand_computed_translation():
    K = torch.tensor([[[100.0, 0, 10], [0, 100.0, 20], [0, 0, 1]]])
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = 1.0  # camera at x = -1
    uv, z = project_points(torch.tensor([[[0.0, 0.0, 2.0]]]), K, T)
    assert torch.allclose(uv[0, 0], torch.tensor([10 + 100 * 1 / 2, 20.0]))
    assert torch.allclose(z[0, 0], torch.tensor(2.0))


def test_unproject_project_round_trip_sub_1e4_px():
    g = torch.Generator().manual_seed(0)
    B, H, W = 2, 12, 17
    K = torch.tensor([[300.0, 0, 8.3], [0, 310.0, 5.9], [0, 0, 1]], dtype=torch.float64)
    K = K.expand(B, 3, 3)
    T = torch.stack([torch.tensor(look_at([0.3 * b, -0.2, -3.0], [0, 0, 0])) for b in range(B)])
    depth = 2.0 + torch.rand(B, H, W, generator=g, dtype=torch.float64)
    pts = unproject_depth(depth, K, T)
    uv, z = project_points(pts, K, T)
    grid = pixel_grid(H, W, dtype=torch.float64).expand(B, H, W, 2)
    assert (uv - grid).abs().max() < 1e-4
    assert torch.allclose(z, depth)


def test_sample_image_integer_centres():
    img = torch.arange(12.0).reshape(1, 1, 3, 4)
    uv = torch.tensor([[[0.0, 0.0], [3.0, 2.0], [1.5, 0.0], [10.0, 10.0]]])
    out = sample_image(img, uv)[0, 0]
    assert torch.allclose(out, torch.tensor([0.0, 11.0, 1.5, 0.0]))


def _plane_scene(H=48, W=64):
    """A textured plane z = 5 (world) seen by a reference and a shifted source camera."""
    K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])
    T_ref = np.eye(4)
    T_src = look_at([0.4, 0.1, 0.0], [0.4 * 0.2, 0.0, 5.0])

    def texture(x, y):
        return np.sin(3.1 * x) * np.cos(2.3 * y) + 0.5 * np.sin(7.0 * x + 4.0 * y)

    def render(T):
        v, u = np.mgrid[0:H, 0:W].astype(float)
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
        R, t = T[:3, :3], T[:3, 3]
        c = -R.T @ t
        dirs = rays @ R  # world directions (R^T d)
        s = (5.0 - c[2]) / dirs[..., 2]
        p = c + dirs * s[..., None]
        return texture(p[..., 0], p[..., 1])

    return K, T_ref, T_src, render(T_ref), render(T_src)


def test_homography_warp_plane_reproduces_reference():
    K, T_ref, T_src, ref_img, src_img = _plane_scene()
    t = lambda a: torch.tensor(a, dtype=torch.float64)[None]  # noqa: E731
    depths = torch.tensor([[4.0, 5.0, 6.0]], dtype=torch.float64)
    warped, valid = homography_warp(
        t(src_img)[:, None], t(K), t(T_src), t(K), t(T_ref), depths, ref_size=ref_img.shape
    )
    assert warped.shape == (1, 1, 3, *ref_img.shape)
    m = valid[0, 1].numpy()
    m[:2], m[-2:], m[:, :2], m[:, -2:] = False, False, False, False
    assert m.mean() > 0.5
    err_true = np.abs(warped[0, 0, 1].numpy() - ref_img)[m]
    err_wrong = np.abs(warped[0, 0, 0].numpy() - ref_img)[valid[0, 0].numpy()]
    assert err_true.mean() < 0.02  # bilinear interpolation error only
    assert err_wrong.mean() > 10 * err_true.mean()


def test_homography_warp_zero_invalid_equals_masking():
    K, T_ref, T_src, ref_img, src_img = _plane_scene()
    t = lambda a: torch.tensor(a, dtype=torch.float64)[None]  # noqa: E731
    feat = torch.stack([t(src_img), t(src_img) ** 2 + 1.0], dim=1)  # (1, 2, H, W), non-zero
    depths = torch.tensor([[0.5, 4.0, 5.0, 6.0]], dtype=torch.float64)  # 0.5: mostly outside
    args = (feat, t(K), t(T_src), t(K), t(T_ref), depths)
    warped, valid = homography_warp(*args, ref_size=ref_img.shape)
    zeroed, valid2 = homography_warp(*args, ref_size=ref_img.shape, zero_invalid=True)
    assert torch.equal(valid, valid2) and 0.05 < valid.float().mean() < 0.95
    assert (warped[:, :, ~valid[0]] != 0).any()  # plain warps leave values where invalid
    torch.testing.assert_close(zeroed, warped * valid[:, None], rtol=0, atol=0)


def test_fetch_point_features_validity_and_values():
    K = torch.tensor([[[10.0, 0, 2], [0, 10.0, 1], [0, 0, 1]]])
    T = torch.eye(4)[None]
    feat = torch.arange(15.0).reshape(1, 1, 3, 5)
    pts = torch.tensor([[[[0.0, 0.0, 1.0], [0.2, 0.1, 1.0]], [[0.0, 0.0, -1.0], [5.0, 0.0, 1.0]]]])
    f, valid = fetch_point_features(feat, K, T, pts)
    assert valid.tolist() == [[[True, True], [False, False]]]
    assert f[0, 0, 0, 0] == 7.0  # pixel (2, 1)
    assert f[0, 0, 1, 0] == 14.0  # pixel (4, 2)
    assert (f[0, 1] == 0).all()


def test_gradcheck_geometry_float64():
    torch.manual_seed(0)
    K = torch.tensor([[[20.0, 0, 3.5], [0, 20.0, 2.5], [0, 0, 1]]], dtype=torch.float64)
    T = torch.tensor(look_at([0.1, 0.0, -2.0], [0, 0, 0]), dtype=torch.float64)[None]
    depth = (2.0 + torch.rand(1, 3, 4, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda d: unproject_depth(d, K, T), (depth,))
    feat = torch.rand(1, 2, 6, 8, dtype=torch.float64, requires_grad=True)
    pts = torch.tensor([[[[0.05, 0.02, 0.1], [-0.03, 0.04, 0.2]]]], dtype=torch.float64)
    pts.requires_grad_()
    assert torch.autograd.gradcheck(lambda f, p: fetch_point_features(f, K, T, p)[0], (feat, pts))


def test_view_rescale_and_crop_keep_projection():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 255.5], [0, 0, 1]])
    v = View("a", None, K, np.eye(4), 640, 512, 1.0, 2.0)
    half = v.rescaled(0.5)
    assert (half.width, half.height) == (320, 256)
    assert math.isclose(half.K[0, 2], (319.5 + 0.5) * 0.5 - 0.5)
    crop = v.cropped(10, 20, 100, 50)
    assert crop.K[0, 2] == 309.5 and crop.K[1, 2] == 235.5 and crop.width == 100
    # a world point projects to the same stored pixel before and after the crop (shifted)
    p = np.array([0.1, -0.05, 1.5])
    uv = (K @ p)[:2] / p[2]
    uv_c = (crop.K @ p)[:2] / p[2]
    assert np.allclose(uv - uv_c, [10, 20])
