"""``--masks DIR``: masked pixels get no depth and are never fused; bad masks are one-line
errors before any work; the masks are part of the depth cache's identity."""

import json

import cv2
import numpy as np
import pycolmap
import pytest
from _pipeline_helpers import PlanePredictor, plane_scene
from test_pipeline_errors import assert_one_line_error, run_cli

from raymvs_cli.core.errors import RaymvsError
from raymvs_cli.io.images import apply_exif_orientation, inverse_orientation, write_image
from raymvs_cli.io.masks import (
    check_masks,
    mask_digest,
    mask_names,
    oriented_mask,
    read_mask,
    resize_mask,
)
from raymvs_cli.io.pfm import read_pfm
from raymvs_cli.io.ply import read_ply
from raymvs_cli.mvs import predictor as predictor_stage
from raymvs_cli.sfm import warp_mask

W, H = 48, 40  # plane_scene's photos


def _write_masks(folder, names, keep, colmap_names=False):
    """One grey mask per photo name: ``keep`` (H, W) bool, 255 where kept."""
    for name in names:
        mask_name = mask_names(name)[1 if colmap_names else 0]
        write_image(folder / mask_name, keep.astype(np.uint8) * 255)
    return folder


def _left_half():
    keep = np.zeros((H, W), bool)
    keep[:, : W // 2] = True
    return keep


@pytest.fixture
def scene(tmp_path):
    info = plane_scene(tmp_path / "scene")
    info["root"] = tmp_path / "scene"
    info["names"] = [f"{i:08d}.png" for i in range(5)]
    return info


@pytest.fixture
def predictor(monkeypatch):
    pred = PlanePredictor([0, 0, 1], 5.0)
    monkeypatch.setattr(predictor_stage, "default_predictor", lambda w, d, **kw: pred)
    return pred


# ---- reading and matching masks ----------------------------------------------------------------
def test_mask_names_and_reading(tmp_path):
    assert mask_names("IMG_0001.jpg") == ("IMG_0001.png", "IMG_0001.jpg.png")
    assert mask_names("sub/a.b.JPG") == ("sub/a.b.png", "sub/a.b.JPG.png")
    keep = np.zeros((4, 6), bool)
    keep[1:3, 2:5] = True
    grey = keep.astype(np.uint8) * 7  # any non-zero value keeps
    cv2.imwrite(str(tmp_path / "grey.png"), grey)
    np.testing.assert_array_equal(read_mask(tmp_path / "grey.png"), keep)
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 2] = keep * 1  # one channel is enough
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb)
    np.testing.assert_array_equal(read_mask(tmp_path / "rgb.png"), keep)
    # a cut-out: colour everywhere, transparent background -> alpha is the mask
    rgba = np.full((4, 6, 4), 200, np.uint8)
    rgba[..., 3] = keep * 255
    cv2.imwrite(str(tmp_path / "cutout.png"), rgba)
    np.testing.assert_array_equal(read_mask(tmp_path / "cutout.png"), keep)
    # fully opaque alpha: the colours are the mask
    rgba[..., 3] = 255
    rgba[..., :3] = keep[..., None] * 255
    cv2.imwrite(str(tmp_path / "opaque.png"), rgba)
    np.testing.assert_array_equal(read_mask(tmp_path / "opaque.png"), keep)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(RaymvsError, match="not a readable mask"):
        read_mask(tmp_path / "bad.png")
    assert mask_digest(keep) != mask_digest(~keep)
    assert mask_digest(keep) != mask_digest(keep.T)
    assert mask_digest(keep) == mask_digest(keep.copy())


def test_resize_is_nearest_neighbour():
    keep = np.zeros((4, 6), bool)
    keep[:, :3] = True
    small = resize_mask(keep, 3, 2)
    np.testing.assert_array_equal(small, [[True, True, False], [True, True, False]])
    big = resize_mask(keep, 12, 8)
    np.testing.assert_array_equal(big[:, :6], True)
    np.testing.assert_array_equal(big[:, 6:], False)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_orientation_round_trip(orientation):
    stored = np.random.default_rng(orientation).random((3, 5)) > 0.5
    upright = apply_exif_orientation(stored, orientation)
    back = apply_exif_orientation(upright, inverse_orientation(orientation))
    np.testing.assert_array_equal(back, stored)
    w, h = upright.shape[1], upright.shape[0]
    # a mask made on the upright photo, and (rotated photos) one made on the stored pixels
    np.testing.assert_array_equal(oriented_mask(upright, "m", "p", (w, h), orientation), upright)
    if orientation >= 5:
        np.testing.assert_array_equal(oriented_mask(stored, "m", "p", (w, h), orientation), upright)
    np.testing.assert_array_equal(
        oriented_mask(upright, "m", "p", (w, h), orientation, stored=True), stored
    )


def test_check_masks_errors(tmp_path):
    photos = {}
    for name in ("a.jpg", "b.jpg", "sub/c.jpg"):
        write_image(tmp_path / "photos" / name, np.zeros((H, W, 3), np.uint8))
        photos[name] = tmp_path / "photos" / name
    masks = tmp_path / "masks"
    with pytest.raises(RaymvsError, match="masks folder not found"):
        check_masks(masks, photos)
    _write_masks(masks, ["a.jpg"], _left_half())
    _write_masks(masks, ["sub/c.jpg"], _left_half(), colmap_names=True)  # both names accepted
    with pytest.raises(RaymvsError, match=r"no mask for 1 of 3 photo\(s\), e.g. b.jpg"):
        check_masks(masks, photos)
    write_image(masks / "b.png", np.zeros((H, W + 1), np.uint8))
    with pytest.raises(RaymvsError, match=r"b.png: mask is 49x40 but photo b.jpg is 48x40"):
        check_masks(masks, photos)
    (masks / "b.png").write_bytes(b"not a png")
    with pytest.raises(RaymvsError, match="b.png: not a readable mask"):
        check_masks(masks, photos)
    _write_masks(masks, ["b.jpg"], _left_half())
    found = check_masks(masks, photos)
    assert found == {
        "a.jpg": masks / "a.png",
        "b.jpg": masks / "b.png",
        "sub/c.jpg": masks / "sub" / "c.jpg.png",
    }
    _write_masks(masks, ["b.jpg"], _left_half(), colmap_names=True)
    with pytest.raises(RaymvsError, match="two masks for photo b.jpg"):
        check_masks(masks, photos)


# ---- the undistortion of masks ----------------------------------------------------------------
def test_warp_mask_follows_the_camera_models():
    """A mask of a distorted camera in its undistorted pinhole image: each pinhole pixel takes
    the mask value at the distorted projection of its ray (hand-computed here)."""
    f, cx, cy, k = 100.0, 40.0, 30.0, -0.2
    distorted = pycolmap.Camera(model="SIMPLE_RADIAL", width=80, height=60, params=[f, cx, cy, k])
    pinhole = pycolmap.Camera(model="PINHOLE", width=90, height=64, params=[f, f, 45.0, 32.0])
    mask = np.zeros((60, 80), bool)
    mask[:, 20:50] = True
    mask[10:15] = True
    out = warp_mask(mask, distorted, pinhole)
    assert out.shape == (64, 90)
    v, u = np.mgrid[0:64, 0:90] + 0.5
    x, y = (u - 45.0) / f, (v - 32.0) / f
    r2 = x * x + y * y
    xd, yd = f * x * (1 + k * r2) + cx, f * y * (1 + k * r2) + cy
    col, row = np.floor(xd).astype(int), np.floor(yd).astype(int)
    inside = (col >= 0) & (col < 80) & (row >= 0) & (row < 60)
    expected = np.zeros_like(out)
    expected[inside] = mask[row[inside], col[inside]]
    np.testing.assert_array_equal(out, expected)
    assert 0.2 < out.mean() < 0.8
    same = warp_mask(mask, distorted, distorted)
    np.testing.assert_array_equal(same, mask)


# ---- the pipeline ----------------------------------------------------------------------------
def _views(scene_root):
    from raymvs_cli.io.scene import load_mvsnet_scene

    return load_mvsnet_scene(scene_root).views


def _pixels(view, xyz):
    """(N, 2) pixel coordinates of world points in ``view``."""
    cam = xyz.astype(np.float64) @ view.R.T + view.t
    uv = cam @ view.K.T
    return uv[:, :2] / uv[:, 2:]


def test_masked_half_is_never_fused(scene, tmp_path, capsys, predictor):
    masks = _write_masks(tmp_path / "masks", scene["names"], _left_half())
    out = tmp_path / "o.ply"
    argv = ["reconstruct", "--mvsnet-scene", str(scene["root"]), str(out), "--num-src", "3"]
    code, text, err = run_cli(argv + ["--masks", str(masks)], capsys)
    assert code == 0, err
    assert str(masks) in text + err  # the summary table names the masks
    work = tmp_path / "o_work"
    summary = json.loads((work / "summary.json").read_text())
    assert summary["masks"] == str(masks)
    views = _views(scene["root"])
    xyz = read_ply(out)["xyz"]
    assert summary["points"] == len(xyz) > 0.5 * 5 * H * W / 2
    # on the plane; within 0.05 % next to the mask's edge, where the filter's bilinear read of
    # a source depth may give up to 0.1 % weight to a masked (zero) neighbour
    assert np.mean(np.abs(xyz[:, 2] - 5.0) < 1e-4) > 0.98
    np.testing.assert_allclose(xyz[:, 2], 5.0, atol=2.6e-3)
    # the PLY holds the views' points one view after the other: each view's points project
    # into its own left half, never into the masked right half
    start = 0
    for view in views:
        n = summary["points_per_view"][view.name]
        assert n > 0.5 * H * W / 2
        u = _pixels(view, xyz[start : start + n])[:, 0]
        assert u.max() < W / 2 - 0.5 + 1e-3, view.name
        start += n
        depth = read_pfm(work / "depth" / f"{view.name}.pfm")
        conf = read_pfm(work / "depth" / f"{view.name}_conf.pfm")
        assert (depth[:, W // 2 :] == 0).all() and (conf[:, W // 2 :] == 0).all()
        assert (depth[:, : W // 2] > 0).all()
        record = json.loads((work / "depth" / f"{view.name}.json").read_text())
        assert len(record["mask"]) == 16
        kept = read_mask(work / "masks" / f"{view.name}_mask.png")
        assert not kept[:, W // 2 :].any()
    assert start == len(xyz)

    # the same masks again: every depth map is reused; other masks: every one is recomputed
    code, _, err = run_cli(argv + ["--masks", str(masks)], capsys)
    assert code == 0, err
    assert len(predictor.calls) == 5
    top = np.zeros((H, W), bool)
    top[: H // 2] = True
    other = _write_masks(tmp_path / "top", scene["names"], top)
    code, _, err = run_cli(argv + ["--masks", str(other)], capsys)
    assert code == 0, err
    assert len(predictor.calls) == 10
    depth = read_pfm(work / "depth" / "00000002.pfm")
    assert (depth[H // 2 :] == 0).all() and (depth[: H // 2] > 0).all()
    # without masks: the unmasked maps are computed again and the whole plane is fused
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    assert len(predictor.calls) == 15
    assert "mask" not in json.loads((work / "depth" / "00000002.json").read_text())
    assert (read_pfm(work / "depth" / "00000002.pfm") > 0).all()
    assert json.loads((work / "summary.json").read_text())["masks"] is None


@pytest.mark.parametrize("case", ["missing", "size", "unreadable", "two", "no folder", "same"])
def test_bad_masks_are_one_line_errors_before_any_work(scene, tmp_path, capsys, monkeypatch, case):
    loads = []
    monkeypatch.setattr(predictor_stage, "default_predictor", lambda *a, **kw: loads.append(1))
    masks = _write_masks(tmp_path / "masks", scene["names"], _left_half())
    expected = {
        "missing": "no mask for 1 of 5 photo(s), e.g. 00000003.png",
        "size": "mask is 47x40 but photo 00000001.png is 48x40",
        "unreadable": "00000004.png: not a readable mask",
        "two": "two masks for photo 00000000.png",
        "no folder": "masks folder not found",
        "same": "the masks folder is the photo folder",
    }[case]
    if case == "missing":
        (masks / "00000003.png").unlink()
    elif case == "size":
        write_image(masks / "00000001.png", np.ones((H, W - 1), np.uint8))
    elif case == "unreadable":
        (masks / "00000004.png").write_bytes(b"\x89PNG\r\n truncated")
    elif case == "two":
        _write_masks(masks, ["00000000.png"], _left_half(), colmap_names=True)
    elif case == "no folder":
        masks = tmp_path / "nope"
    elif case == "same":
        masks = scene["root"] / "images"
    out = tmp_path / "o.ply"
    argv = ["reconstruct", "--mvsnet-scene", str(scene["root"]), str(out)]
    code, _, err = run_cli(argv + ["--masks", str(masks)], capsys)
    assert_one_line_error(code, err, expected)
    assert loads == []  # the weights were not even loaded
    assert not out.exists() and not (tmp_path / "o_work").exists()
    # raymvs depth checks the same way
    argv = ["depth", str(scene["root"]), "--view", "00000000", "--out", str(tmp_path / "d")]
    code, _, err = run_cli(argv + ["--masks", str(masks)], capsys)
    assert_one_line_error(code, err, expected)
    assert not (tmp_path / "d").exists()


def test_depth_command_honours_masks(scene, tmp_path, capsys, predictor):
    masks = _write_masks(tmp_path / "masks", scene["names"], _left_half())
    out = tmp_path / "d"
    argv = ["depth", str(scene["root"]), "--view", "00000001", "--out", str(out)]
    code, _, err = run_cli(argv + ["--masks", str(masks)], capsys)
    assert code == 0, err
    depth = read_pfm(out / "00000001.pfm")
    assert (depth[:, W // 2 :] == 0).all() and (depth[:, : W // 2] > 0).all()
    assert (read_pfm(out / "00000001_coarse.pfm")[:, W // 2 :] == 0).all()
    # a reconstruct work folder made with masks: depth uses them without being told
    argv = ["reconstruct", "--mvsnet-scene", str(scene["root"]), str(tmp_path / "o.ply")]
    code, _, err = run_cli(argv + ["--masks", str(masks)], capsys)
    assert code == 0, err
    work_out = tmp_path / "d2"
    argv = ["depth", str(tmp_path / "o_work"), "--view", "00000002", "--out", str(work_out)]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    assert (read_pfm(work_out / "00000002.pfm")[:, W // 2 :] == 0).all()
    code, _, err = run_cli(argv + ["--masks", str(masks)], capsys)
    assert_one_line_error(code, err, "uses the masks of its reconstruct run")
