import numpy as np
import torch
from _planes import look_at, plane_depth

from raymvs_cli.config import FusionConfig
from raymvs_cli.mvs.fusion import (
    PointCloud,
    depth_normals,
    depth_to_points,
    postprocess,
    remove_statistical_outliers,
    voxel_downsample,
)

K = np.array([[40.0, 0, 11.5], [0, 40.0, 7.5], [0, 0, 1]])
W, H = 24, 16


def test_identity_camera_hand_computed():
    # identity K and pose: pixel (u, v) at depth d is the point (u d, v d, d)
    depth = np.array([[1.0, 2.0, 0.0], [4.0, 0.5, 3.0]], np.float32)
    mask = np.array([[True, True, True], [False, True, True]])
    image = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    cloud = depth_to_points(depth, mask, image, np.eye(3), np.eye(4), normals=False)
    # (0, 2) has depth 0 and (1, 0) is masked out
    np.testing.assert_allclose(cloud.xyz, [[0, 0, 1], [2, 0, 2], [0.5, 0.5, 0.5], [6, 3, 3]])
    np.testing.assert_array_equal(cloud.rgb, image[[0, 0, 1, 1], [0, 1, 1, 2]])
    np.testing.assert_allclose(cloud.footprint, [1, 2, 0.5, 3])


def test_plane_points_and_normals():
    T = look_at([1.0, -0.5, -1.0], [0.0, 0.0, 4.0])
    normal = np.array([0.3, 0.2, -1.0])
    normal /= np.linalg.norm(normal)
    offset = normal @ np.array([0.0, 0.0, 4.0])
    depth = plane_depth(K, T, normal, offset, W, H)
    assert (depth > 0).all()
    mask = np.ones((H, W), bool)
    mask[5:8, 5:9] = False  # a hole: its neighbours use one-sided differences
    image = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    cloud = depth_to_points(depth, mask, image, K, T)
    assert len(cloud) == mask.sum()
    np.testing.assert_allclose(cloud.xyz @ normal, offset, atol=1e-4)
    np.testing.assert_array_equal(cloud.rgb, image[mask])
    # normals: the plane normal, oriented towards the camera centre
    center = np.linalg.inv(T)[:3, 3]
    expected = normal if (center - cloud.xyz[0]) @ normal > 0 else -normal
    np.testing.assert_allclose(
        cloud.normals, np.broadcast_to(expected, cloud.normals.shape), atol=1e-3
    )


def test_normals_fall_back_to_view_direction_when_isolated():
    pts = torch.tensor([0.0, 0.0, 2.0]).reshape(3, 1, 1)  # a single valid pixel
    n = depth_normals(pts, torch.tensor([[True]]))
    np.testing.assert_allclose(n[:, 0, 0].numpy(), [0, 0, -1])


def test_normals_ignore_depth_jumps():
    # left half at depth 1, right half at depth 2: both are fronto-parallel planes
    d = np.ones((6, 8), np.float32)
    d[:, 4:] = 2.0
    Ki = np.array([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]])
    cloud = depth_to_points(d, np.ones_like(d, bool), np.zeros((6, 8, 3), np.uint8), Ki, np.eye(4))
    np.testing.assert_allclose(cloud.normals, np.tile([0, 0, -1.0], (48, 1)), atol=1e-6)


def _cloud(xyz, rgb=None):
    xyz = np.asarray(xyz, float)
    n = len(xyz)
    rgb = np.zeros((n, 3), np.uint8) if rgb is None else np.asarray(rgb, np.uint8)
    normals = np.tile(np.array([0, 0, 1.0], np.float32), (n, 1))
    return PointCloud(xyz, rgb, normals, np.full(n, 0.1, np.float32))


def test_voxel_downsample_hand_computed():
    cloud = _cloud(
        [[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.2, 0.2]],
        [[0, 0, 0], [100, 50, 10], [7, 7, 7]],
    )
    out = voxel_downsample(cloud, 1.0)
    order = np.argsort(out.xyz[:, 0])
    np.testing.assert_allclose(out.xyz[order], [[0.2, 0.2, 0.2], [1.5, 0.2, 0.2]])
    np.testing.assert_array_equal(out.rgb[order], [[50, 25, 5], [7, 7, 7]])
    np.testing.assert_allclose(out.normals, [[0, 0, 1], [0, 0, 1]])


def test_voxel_size_is_relative_to_pixel_footprint():
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0, 1, (2000, 3))
    small = postprocess(_cloud(xyz), FusionConfig(voxel_size=1.0))  # voxel 0.1
    scaled = _cloud(xyz * 1000)
    scaled.footprint *= 1000
    big = postprocess(scaled, FusionConfig(voxel_size=1.0))  # voxel 100: same grid
    assert len(small) == len(big) <= 1000


def test_statistical_outliers_removed():
    rng = np.random.default_rng(2)
    xyz = np.concatenate([rng.normal(0, 0.01, (500, 3)), [[5.0, 5.0, 5.0]]])
    out = remove_statistical_outliers(_cloud(xyz), neighbors=8, std_ratio=2.0)
    assert len(out) >= 480
    assert np.abs(out.xyz).max() < 1.0
