"""The point renderer (silhouettes, z-buffer, auto camera), colour maps and the CLI commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from raymvs_cli.viz.camera import RenderCamera, auto_camera, look_at
from raymvs_cli.viz.colormaps import colorize_depth, colorize_error, depth_error_map
from raymvs_cli.viz.render import render_points

W, H, F = 128, 96, 100.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])


def square(n: int = 101, z: float = 0.0, size: float = 1.0) -> np.ndarray:
    g = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def head_on(distance: float = 2.0) -> RenderCamera:
    """Camera on the -z side at ``distance`` from the origin, looking along +z, y down."""
    T = np.eye(4)
    T[2, 3] = distance
    return RenderCamera(K, T, W, H)


def test_square_renders_as_square():
    img = render_points(square(), head_on(), background=(255, 255, 255))
    fg = np.any(img != 255, axis=2)
    ys, xs = np.nonzero(fg)
    # the unit square at depth 2 spans F * 0.5 / 2 = 25 px on each side of the centre
    cx, cy = (W - 1) / 2, (H - 1) / 2
    assert xs.min() == pytest.approx(cx - 25, abs=2) and xs.max() == pytest.approx(cx + 25, abs=2)
    assert ys.min() == pytest.approx(cy - 25, abs=2) and ys.max() == pytest.approx(cy + 25, abs=2)
    inner = fg[int(cy) - 22 : int(cy) + 23, int(cx) - 22 : int(cx) + 23]
    assert inner.all()  # splats close the gaps between points
    assert fg.sum() == pytest.approx(51 * 51, rel=0.08)  # and nothing else is drawn


def test_adaptive_splats_close_sparse_and_dense_parts():
    dense = square(101)  # spacing 0.01
    sparse = square(11) + [1.0, 0, 0]  # spacing 0.1, beside it
    img = render_points(np.concatenate([dense, sparse]), head_on(distance=4.0))
    fg = np.any(img != 255, axis=2)
    cx, cy = (W - 1) / 2, (H - 1) / 2
    # dense square spans x in cx + [-12.5, 12.5], sparse one cx + [12.5, 37.5]; both filled
    rows = slice(int(cy) - 9, int(cy) + 10)
    assert fg[rows, int(cx) - 9 : int(cx) + 10].all()
    assert fg[rows, int(cx) + 16 : int(cx) + 35].all()


def test_nearest_point_wins():
    near = square(41, z=-0.5, size=0.4)  # smaller red square in front
    far = square(101, z=0.0)
    rgb = np.concatenate(
        [np.tile([[255, 0, 0]], (len(near), 1)), np.tile([[0, 0, 255]], (len(far), 1))]
    ).astype(np.uint8)
    # the far plane is listed last: drawing order must not matter
    img, depth = render_points(np.concatenate([near, far]), head_on(), rgb=rgb, return_depth=True)
    cy, cx = H // 2, W // 2
    assert img[cy, cx, 0] > 150 and img[cy, cx, 2] < 80
    assert depth[cy, cx] == pytest.approx(1.5)
    assert img[cy, cx + 20, 2] > 150  # outside the red square: the blue plane at depth 2
    assert depth[cy, cx + 20] == pytest.approx(2.0)


def test_normal_shading_darkens_oblique_surfaces():
    pts = square()
    facing = render_points(pts, head_on(), normals=np.tile([0.0, 0, -1], (len(pts), 1)))
    oblique = render_points(pts, head_on(), normals=np.tile([1.0, 0, -1], (len(pts), 1)))
    c = (H // 2, W // 2)
    assert facing[c][0] == 200  # grey * (0.35 + 0.65 * 1)
    assert oblique[c][0] == pytest.approx(200 * (0.35 + 0.65 / np.sqrt(2)), abs=2)


def test_auto_camera_frames_the_cloud_and_look_at_convention():
    pts = square() * [4.0, 2.0, 1.0] + [10.0, -3.0, 7.0]  # a flat 4 x 2 rectangle off-origin
    cam = auto_camera(pts, W, H, normals=np.tile([0.0, 0, 1], (len(pts), 1)))
    # the eye is on the side the normals face (+z), looking at the centre
    centre_cam = cam.cam_from_world[:3, :3] @ [10.0, -3.0, 7.0] + cam.cam_from_world[:3, 3]
    assert centre_cam[:2] == pytest.approx([0, 0], abs=1e-9) and centre_cam[2] > 0
    eye = -cam.cam_from_world[:3, :3].T @ cam.cam_from_world[:3, 3]
    assert eye[2] > 7.0
    img = render_points(pts, cam)
    fg = np.any(img != 255, axis=2)
    ys, xs = np.nonzero(fg)
    assert 0.2 < fg.mean() < 0.9
    assert xs.max() - xs.min() > ys.max() - ys.min()  # long side across the image
    T = look_at([0, 0, -5.0], [0, 0, 0], [0, -1.0, 0])
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)  # y down, z forward


def ring(n: int, elevation_deg: float, span_deg: float = 360.0) -> tuple[np.ndarray, np.ndarray]:
    """Centres and world-up vectors (camera -y) of ``n`` cameras at distance 5 around the
    origin, ``elevation_deg`` above the z = 0 plane (world up +z), over ``span_deg``."""
    e = np.radians(elevation_deg)
    az = np.radians(np.linspace(0.0, span_deg, n, endpoint=span_deg < 360.0))
    centres = 5.0 * np.stack(
        [np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.full(n, np.sin(e))], 1
    )
    ups = []
    for c in centres:
        fwd = -c / np.linalg.norm(c)
        right = np.cross(fwd, [0.0, 0, 1])
        right /= np.linalg.norm(right)
        ups.append(np.cross(right, fwd))  # camera -y in the world, towards +z
    return centres, np.array(ups)


def test_auto_camera_looks_from_a_camera_when_they_surround_the_scene():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (2000, 3)) * [0.5, 0.5, 1.0]  # a tall box at the origin
    centres, ups = ring(16, 20.0)

    def eye_dir(cam: RenderCamera) -> np.ndarray:
        eye = -cam.cam_from_world[:3, :3].T @ cam.cam_from_world[:3, 3]
        return eye / np.linalg.norm(eye)

    # a full ring: their mean direction is straight up (length sin 20 deg); look from the first
    # camera (the first photo)
    cam = auto_camera(pts, W, H, cam_centres=centres, cam_ups=ups)
    np.testing.assert_allclose(eye_dir(cam), centres[0] / 5.0, atol=0.02)
    image_up = -cam.cam_from_world[1, :3]  # world direction of image up
    assert image_up @ [0, 0, 1.0] > 0.9  # that camera's up: the box stands upright
    # a half ring (DTU-like): the mean direction, between the cameras
    half, half_ups = ring(9, 20.0, span_deg=180.0)
    cam = auto_camera(pts, W, H, cam_centres=half, cam_ups=half_ups)
    mean = np.mean(half / 5.0, 0)
    np.testing.assert_allclose(eye_dir(cam), mean / np.linalg.norm(mean), atol=0.02)


def test_empty_and_behind_camera_render_background():
    img = render_points(square(z=-5.0), head_on())  # everything behind the camera
    assert (img == 255).all()


def test_colour_maps():
    depth = np.array([[0.0, 1.0], [2.0, np.nan]])
    rgb = colorize_depth(depth, None, vmin=1.0, vmax=2.0)
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    assert (rgb[0, 0] == 0).all() and (rgb[1, 1] == 0).all()  # invalid: black
    assert not np.array_equal(rgb[0, 1], rgb[1, 0])
    err = colorize_error(np.array([0.0, 1.0, 5.0, np.nan]), max_err=1.0)
    assert err[0, 1] > err[0, 0]  # green at 0
    assert err[1, 0] > 150 and err[1, 1] < 100  # red at max
    assert np.array_equal(err[1], err[2])  # clipped
    assert (err[3] == 0).all()
    e = depth_error_map(np.array([[1.0, 5.0, 2.0]]), np.array([[1.5, 0.0, 2.0]]))
    assert e[0, 0] == 0.5 and np.isnan(e[0, 1]) and e[0, 2] == 0


# ---- CLI ------------------------------------------------------------------------------------
def _run(args):
    from click.testing import CliRunner

    from raymvs_cli.cli import cli

    return CliRunner().invoke(cli, args, catch_exceptions=False)


def test_view_command_writes_png(tmp_path):
    from raymvs_cli.io.images import read_image
    from raymvs_cli.io.ply import write_ply

    write_ply(tmp_path / "sq.ply", square().astype(np.float32))
    result = _run(["view", str(tmp_path / "sq.ply"), "--png", str(tmp_path / "sq.png"),
                   "--width", "160", "--height", "120"])  # fmt: skip
    assert result.exit_code == 0, result.output
    img = read_image(tmp_path / "sq.png")
    assert img.shape == (120, 160, 3)
    assert 0.2 < np.any(img != 255, axis=2).mean() < 0.9


def test_view_cameras_from_a_work_folder_match_the_mvsnet_cams(tmp_path):
    from raymvs_cli.commands.view import _cameras
    from raymvs_cli.io.mvsnet import MVSNetCam, write_cam

    up = np.array([0.0, -1.0, 0.0])
    Ts = [look_at(np.array([x, -1.0, -3.0]), np.zeros(3), up) for x in (-1.0, 0.0, 1.0)]
    (tmp_path / "cams").mkdir()
    for i, T in enumerate(Ts):
        write_cam(tmp_path / "cams" / f"{i:08d}_cam.txt", MVSNetCam(T, np.eye(3), 1.0, 0.1, 4, 1.3))
    work = tmp_path / "out_work"
    work.mkdir()
    views = [{"name": str(i), "cam_from_world": T.tolist()} for i, T in enumerate(Ts)]
    (work / "views.json").write_text(json.dumps({"views": views}))
    c1, u1 = _cameras(tmp_path / "cams")
    c2, u2 = _cameras(work)
    np.testing.assert_allclose(c1, c2, atol=1e-6)
    np.testing.assert_allclose(u1, u2, atol=1e-6)
    np.testing.assert_allclose(c2[1], [0.0, -1.0, -3.0], atol=1e-9)
    (work / "views.json").write_text("{")
    with pytest.raises(Exception, match="unreadable"):
        _cameras(work)


def test_evaluate_cloud_command_json_and_error_cloud(tmp_path):
    from raymvs_cli.io.ply import read_ply, write_ply

    gt = square(21, size=10.0)  # spacing 0.5
    write_ply(tmp_path / "gt.ply", gt.astype(np.float32))
    write_ply(tmp_path / "pred.ply", (gt + [0, 0, 1.0]).astype(np.float32))
    pred, gt_ply, err_ply = (str(tmp_path / n) for n in ("pred.ply", "gt.ply", "err.ply"))
    args = ["evaluate", "cloud", pred, "--gt-points", gt_ply, "--thresholds", "0.5,2",
            "--json", "-", "--error-cloud", err_ply]  # fmt: skip
    result = _run(args)
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout[result.stdout.index("{") :])
    assert data["accuracy"] == pytest.approx(1.0) and data["completeness"] == pytest.approx(1.0)
    assert data["fscore_2"] == 100 and data["fscore_0.5"] == 0
    assert data["gt_spacing"] == pytest.approx(0.5)  # defaults for max_dist/downsample from it
    assert data["max_dist"] == pytest.approx(50.0)
    err = read_ply(tmp_path / "err.ply")
    assert len(err["xyz"]) == len(gt) and "rgb" in err
    assert (tmp_path / "err_gt.ply").is_file()
