"""``raymvs view`` draws ordinary captures upright: image up is the photos' up.

Each case writes a cloud whose half on the photos' "up" side is red and the other half blue,
plus a reconstruct work folder (``views.json``) with the cameras next to it, runs
``raymvs view --png`` and checks in the PNG that the red pixels lie above the blue ones. Every
layout is also tried in an arbitrarily rotated world frame (an SfM model's frame is arbitrary).

Before the fix, ``facade_walk`` was drawn edge-on from the end of the walk (the cameras'
positions, seen from the facade's centre, spread so wide that they counted as a ring) and
``ring_first_portrait`` lay on its side (image up was the first photo's own up); the other
layouts were already upright. Without cameras the sign of image up was whatever SVD returned.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_pipeline_errors import run_cli

from raymvs_cli.io.images import read_image
from raymvs_cli.io.ply import write_ply
from raymvs_cli.viz.camera import auto_camera, look_at

W, H = 200, 150
Z_UP = np.array([0.0, 0.0, 1.0])


def _roll(T: np.ndarray, degrees: float) -> np.ndarray:
    """``T`` with the camera turned by ``degrees`` about its optical axis."""
    a = np.radians(degrees)
    Rz = np.eye(4)
    Rz[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return Rz @ T


def _sphere(n: int = 6000, radius: float = 1.0) -> np.ndarray:
    p = np.random.default_rng(0).normal(size=(n, 3))
    return radius * p / np.linalg.norm(p, axis=1, keepdims=True)


def upright_arc(roll: float = 0.0):
    """9 cameras on an arc in front of a unit sphere (azimuth -60..60 deg, elevation 25 deg)."""
    Ts = []
    for az in np.radians(np.linspace(-60, 60, 9)):
        e = np.radians(25.0)
        eye = 5.0 * np.array([np.cos(e) * np.sin(az), -np.cos(e) * np.cos(az), np.sin(e)])
        Ts.append(_roll(look_at(eye, np.zeros(3), Z_UP), roll))
    return _sphere(), Ts


def ring(first_roll: float = 0.0):
    """16 cameras all around a unit sphere, 20 deg above it (a turntable / walk-around); the
    first photo turned by ``first_roll`` degrees (a portrait shot among landscape ones)."""
    Ts = []
    for az in np.radians(np.arange(16) * 22.5):
        e = np.radians(20.0)
        eye = 5.0 * np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)])
        Ts.append(look_at(eye, np.zeros(3), Z_UP))
    Ts[0] = _roll(Ts[0], first_roll)
    return _sphere(), Ts


def facade(length: float = 50.0, distance: float = 5.0):
    """A ``length`` x 12 facade (plane y = 0) photographed by 11 upright cameras walking along
    it ``distance`` in front at eye height, all looking straight at the wall (parallel viewing
    directions), tilted up to get the roofs in."""
    rng = np.random.default_rng(1)
    n = 8000
    half = length / 2
    pts = np.stack([rng.uniform(-half, half, n), rng.normal(0, 0.05, n), rng.uniform(0, 12, n)], 1)
    Ts = [
        look_at(np.array([x, -distance, 1.6]), np.array([x, 0.0, 6.0]), Z_UP)
        for x in np.linspace(-half, half, 11)
    ]
    return pts, Ts


LAYOUTS = {
    "upright": upright_arc,
    "rolled_90": lambda: upright_arc(roll=90.0),
    "rolled_-90": lambda: upright_arc(roll=-90.0),
    "ring": ring,
    # the view is from the first camera; image up is still the photos' (mean) up, not its own
    "ring_first_portrait": lambda: ring(first_roll=90.0),
    "facade": facade,
    # a walk along a long facade from across a narrow street: the cameras' directions from the
    # facade's centre spread so far to both sides that they looked like a ring around it
    "facade_walk": lambda: facade(length=60.0, distance=4.0),
}


def _rotation(seed: int) -> np.ndarray:
    if seed < 0:
        return np.eye(3)
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _layout(name: str, seed: int):
    """(points, cam_from_world list, photos' mean up) of a layout in a rotated world frame."""
    pts, Ts = LAYOUTS[name]()
    Q = _rotation(seed)
    pts = pts @ Q.T
    moved = []
    for T in Ts:
        T2 = T.copy()
        T2[:3, :3] = T[:3, :3] @ Q.T  # X_cam = R X = (R Q^T) (Q X)
        moved.append(T2)
    up = np.mean([-T[1, :3] for T in moved], axis=0)
    return pts, moved, up / np.linalg.norm(up)


def _red_blue(pts: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Red above the cloud's median along ``up``, blue below."""
    top = (pts - np.median(pts, axis=0)) @ up > 0
    return np.where(top[:, None], [[230, 20, 20]], [[20, 20, 230]]).astype(np.uint8)


def _rows(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row indices of the red and of the blue pixels."""
    img = image.astype(int)
    r, b = img[..., 0], img[..., 2]
    red = (r > 60) & (r > 2 * b)
    blue = (b > 60) & (b > 2 * r)
    return np.nonzero(red)[0], np.nonzero(blue)[0]


@pytest.mark.parametrize("seed", [-1, 3])
@pytest.mark.parametrize("name", list(LAYOUTS))
def test_view_renders_the_photos_up_as_image_up(tmp_path, capsys, name, seed):
    pts, Ts, up = _layout(name, seed)
    ply = tmp_path / "cloud.ply"
    write_ply(ply, pts.astype(np.float32), _red_blue(pts, up))
    (tmp_path / "cloud_work").mkdir()
    views = [{"name": f"{i:08d}", "cam_from_world": T.tolist()} for i, T in enumerate(Ts)]
    (tmp_path / "cloud_work" / "views.json").write_text(json.dumps({"views": views}))
    png = tmp_path / "view.png"
    argv = ["view", str(ply), "--png", str(png), "--width", str(W), "--height", str(H)]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    red_rows, blue_rows = _rows(read_image(png))
    assert len(red_rows) > 200 and len(blue_rows) > 200
    # the red (upper) half is drawn above the blue one, by a good part of the object's height
    assert red_rows.mean() < blue_rows.mean() - 0.15 * (blue_rows.max() - red_rows.min())
    if name.startswith("facade"):  # seen from the front: the long wall spans the image's width
        img = read_image(png)
        ys, xs = np.nonzero(np.any(img != 255, axis=2))
        assert xs.max() - xs.min() > 2.5 * (ys.max() - ys.min())


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_auto_camera_image_up_is_the_photos_mean_up(name):
    """The view matrix directly: world up (the photos' mean -y axis) projected into the image
    points to decreasing row index, at any azimuth around it."""
    pts, Ts, up = _layout(name, seed=7)
    centres = np.array([-T[:3, :3].T @ T[:3, 3] for T in Ts])
    ups = np.array([-T[1, :3] for T in Ts])
    forwards = np.array([T[2, :3] for T in Ts])
    for azimuth in (0.0, 90.0, 180.0):
        cam = auto_camera(
            pts, W, H, cam_centres=centres, cam_ups=ups, cam_forwards=forwards, azimuth=azimuth
        )
        R, t = cam.cam_from_world[:3, :3], cam.cam_from_world[:3, 3]
        centre = np.median(pts, axis=0)
        a, b = R @ centre + t, R @ (centre + 0.1 * up) + t
        fy, cy = cam.K[1, 1], cam.K[1, 2]
        assert fy * b[1] / b[2] + cy < fy * a[1] / a[2] + cy  # up goes to a smaller row
        assert -R[1] @ up > 0.9  # image up is the photos' up (made perpendicular to the view)


def test_view_without_cameras_uses_the_sfm_frame_up(tmp_path):
    """No cameras: a flat facade in an SfM-like frame (world y down, as the first photo's
    camera) renders with -y up, whatever the sign SVD gives its principal axes."""
    rng = np.random.default_rng(2)
    for k in range(6):
        n = 4000
        a = np.radians(60 * k)  # the facade turned about the vertical axis
        x, h = rng.uniform(-20, 20, n), rng.uniform(0, 10, n)
        pts = np.stack([x * np.cos(a), -h, x * np.sin(a)], 1)
        normals = np.tile([-np.sin(a), 0.0, np.cos(a)], (n, 1))
        cam = auto_camera(pts, W, H, normals=normals)
        assert -cam.cam_from_world[1, :3] @ [0.0, -1.0, 0.0] > 0.99, k
