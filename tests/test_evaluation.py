"""Cloud, DTU, Tanks, alignment and depth-folder evaluation on hand-built cases."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.io import savemat
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from raymvs_cli.core.errors import RaymvsError
from raymvs_cli.evaluation.align import align_cams, apply_similarity, decompose_similarity, umeyama
from raymvs_cli.evaluation.cloud import evaluate_cloud, median_spacing, min_spacing_filter
from raymvs_cli.evaluation.depth_eval import error_curve, evaluate_depth_dir, plot_error_curves
from raymvs_cli.evaluation.dtu import evaluate_dtu, read_obs_mask, read_plane
from raymvs_cli.evaluation.tanks import box_volume, evaluate_tanks, read_crop, voxel_thin
from raymvs_cli.io.mvsnet import MVSNetCam, write_cam
from raymvs_cli.io.ply import write_ply


def plane_grid(n: int = 21, step: float = 0.5, z: float = 0.0) -> np.ndarray:
    """(n*n, 3) grid on the plane z, x and y in [0, (n - 1) * step]."""
    g = np.arange(n) * step
    x, y = np.meshgrid(g, g, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


GT = plane_grid()  # 0 .. 10 in x and y, spacing 0.5 (> the 0.2 downsampling: nothing removed)


# ---- generic clouds ------------------------------------------------------------------------
def test_cloud_against_itself_is_zero():
    r = evaluate_cloud(GT, GT)
    assert r["accuracy"] == 0 and r["completeness"] == 0 and r["overall"] == 0
    assert r["fscore_0.5"] == 100 and r["n_pred"] == len(GT) and r["n_gt"] == len(GT)


def test_cloud_shifted_by_one_scores_one():
    r = evaluate_cloud(GT + [0, 0, 1.0], GT)
    assert r["accuracy"] == pytest.approx(1.0)
    assert r["completeness"] == pytest.approx(1.0)
    assert r["overall"] == pytest.approx(1.0)
    assert r["accuracy_median"] == pytest.approx(1.0)
    assert r["precision_1"] == 0 and r["precision_2"] == 100  # strictly below t
    assert r["recall_0.5"] == 0 and r["fscore_4"] == 100


def test_missing_half_shows_in_completeness_only():
    pred = GT[GT[:, 0] < 4.9]  # columns x = 0 .. 4.5 (10 of 21)
    r = evaluate_cloud(pred, GT)
    assert r["accuracy"] == 0
    # the 11 missing columns x = 5 .. 10 are 0.5, 1.0, ..., 5.5 from the nearest kept column
    assert r["completeness"] == pytest.approx(0.5 * sum(range(1, 12)) / 21)
    assert r["recall_0.5"] == pytest.approx(100 * 10 / 21)
    assert r["recall_1"] == pytest.approx(100 * 11 / 21)
    assert r["precision_0.5"] == 100


def test_bbox_mask_and_outlier_cut():
    far = np.array([[50.0, 50.0, 50.0], [-40.0, 0.0, 0.0]])  # outside the bbox
    masked = np.array([[1.0, 1.0, 3.0]])  # inside the bbox, rejected by the pred mask
    outlier = np.array([[5.0, 5.0, 30.0]])  # inside bbox and mask, 30 from the GT
    pred = np.concatenate([GT + [0, 0, 1.0], far, masked, outlier])
    bbox = [[-1, -1, -5], [11, 11, 35]]

    def keep(p):
        return ~((np.abs(p[:, 0] - 1) < 1e-9) & (np.abs(p[:, 2] - 3) < 1e-9))

    r = evaluate_cloud(pred, GT, bbox=bbox, pred_mask_fn=keep, max_dist=20.0)
    assert r["n_pred"] == len(GT) + 1  # the far points and the masked one are gone
    assert r["accuracy"] == pytest.approx(1.0)  # the outlier is beyond max_dist
    assert r["pct_pred_outliers"] == pytest.approx(100 / (len(GT) + 1))
    assert r["precision_2"] == pytest.approx(100 * len(GT) / (len(GT) + 1))
    # a GT mask restricts completeness queries
    r2 = evaluate_cloud(GT[GT[:, 0] < 4.9], GT, gt_mask_fn=lambda p: p[:, 0] < 4.9)
    assert r2["completeness"] == 0 and r2["n_gt"] == 210


def test_empty_prediction_gives_nan_not_crash():
    r = evaluate_cloud(np.zeros((0, 3)), GT)
    assert np.isnan(r["accuracy"]) and np.isnan(r["completeness"]) and r["recall_1"] == 0


def test_min_spacing_filter_matches_sequential_greedy():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 5, (800, 3)) * [1, 1, 0.05]
    idx = min_spacing_filter(pts, 0.3, seed=7)
    kept = pts[idx]
    d, _ = cKDTree(kept).query(kept, k=2)
    assert d[:, 1].min() > 0.3  # minimum spacing
    d_all, _ = cKDTree(kept).query(pts, k=1)
    assert d_all.max() <= 0.3  # maximal: every removed point has a kept one within r
    # the sequential definition, visiting points in the same random order
    order = np.argsort(np.random.default_rng(7).permutation(len(pts)))
    neighbours = cKDTree(pts).query_ball_point(pts, 0.3)
    alive = np.ones(len(pts), dtype=bool)
    for i in order:
        if alive[i]:
            alive[neighbours[i]] = False
            alive[i] = True
    np.testing.assert_array_equal(idx, np.flatnonzero(alive))


def test_downsampling_reduces_duplicates():
    dup = np.concatenate([GT, GT + 0.01])
    r = evaluate_cloud(dup, GT, downsample=0.2)
    assert r["n_pred"] == len(GT)
    assert median_spacing(GT) == pytest.approx(0.5)


# ---- DTU ------------------------------------------------------------------------------------
def _write_dtu(root, scan: int) -> None:
    """A DTU-layout GT folder: GT plane z=0 plus points under the ground plane z > -1."""
    (root / "ObsMask").mkdir(parents=True)
    (root / "Points" / "stl").mkdir(parents=True)
    bb = np.array([[-1.0, -1.0, -6.0], [11.0, 11.0, 4.0]])
    res = 0.5
    shape = tuple(int(v) for v in np.round((bb[1] - bb[0]) / res) + 1)
    mask = np.zeros(shape, dtype=bool)
    mask[: int(round((6.0 - bb[0, 0]) / res)), :, :] = True  # observed where x < 6 (approx.)
    savemat(root / "ObsMask" / f"ObsMask{scan}_10.mat", {"ObsMask": mask, "BB": bb, "Res": res})
    savemat(root / "ObsMask" / f"Plane{scan}.mat", {"P": np.array([[0.0], [0.0], [1.0], [1.0]])})
    below = plane_grid(z=-5.0)  # under the plane: not used for completeness
    write_ply(root / "Points" / "stl" / f"stl{scan:03d}_total.ply", np.concatenate([GT, below]))


def test_dtu_mat_reading_and_protocol(tmp_path):
    _write_dtu(tmp_path / "gt", scan=7)
    obs = read_obs_mask(tmp_path / "gt" / "ObsMask" / "ObsMask7_10.mat")
    assert obs.res == 0.5 and obs.bbox.shape == (2, 3) and obs.mask.ndim == 3
    np.testing.assert_array_equal(
        read_plane(tmp_path / "gt" / "ObsMask" / "Plane7.mat"), [0, 0, 1, 1]
    )
    # voxel index = round((p - BB[0]) / Res): x = 5.7 -> round(13.4) = 13 (observed), 6.3 -> 15
    assert obs.contains(np.array([[5.7, 0, 0], [6.3, 0, 0], [-3.0, 0, 0]])).tolist() == [
        True,
        False,
        False,
    ]
    # prediction: the GT plane lifted by 1, plus junk in the unobserved part (x > 7)
    junk = plane_grid(n=5, step=0.5, z=3.5) + [8.0, 0, 0]
    pred = np.concatenate([GT + [0, 0, 1.0], junk])
    write_ply(tmp_path / "pred.ply", pred)
    r = evaluate_dtu(tmp_path / "pred.ply", 7, tmp_path / "gt")
    assert r["accuracy"] == pytest.approx(1.0, abs=1e-6)  # junk is outside ObsMask
    assert r["completeness"] == pytest.approx(1.0, abs=1e-6)  # the z=-5 points are below P
    assert r["n_gt"] == len(GT) and r["scan"] == 7
    assert r["fscore_2"] == 100 and r["fscore_0.5"] == 0


def test_dtu_missing_file_names_it(tmp_path):
    with pytest.raises(RaymvsError, match="ObsMask3_10.mat"):
        evaluate_dtu(tmp_path / "pred.ply", 3, tmp_path)


# ---- alignment ------------------------------------------------------------------------------
def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(0)
    R = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix()
    s, t = 2.5, np.array([1.0, -2.0, 3.0])
    src = rng.normal(size=(10, 3))
    dst = s * src @ R.T + t
    T = umeyama(src, dst)
    s_est, R_est, t_est = decompose_similarity(T)
    assert s_est == pytest.approx(s)
    np.testing.assert_allclose(R_est, R, atol=1e-10)
    np.testing.assert_allclose(t_est, t, atol=1e-10)
    np.testing.assert_allclose(apply_similarity(src, T), dst, atol=1e-10)
    with pytest.raises(ValueError):
        umeyama(src[:2], dst[:2])


def test_align_cams_by_file_name(tmp_path):
    R_sim = Rotation.from_euler("zyx", [40, 10, -25], degrees=True).as_matrix()
    s, t = 0.01, np.array([0.3, 0.1, -0.2])  # est frame in "mm-like" units, GT in metres
    K = np.array([[100.0, 0, 32], [0, 100, 24], [0, 0, 1]])
    for i in range(5):
        Rc = Rotation.from_euler("y", 15 * i, degrees=True).as_matrix()
        c_gt = np.array([np.sin(i), 0.2 * i, np.cos(i)]) * 2
        c_est = R_sim.T @ (c_gt - t) / s
        R_est = Rc @ R_sim  # same camera orientation expressed in the est frame
        for folder, R_w, c in (("gt", Rc, c_gt), ("est", R_est, c_est)):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R_w, -R_w @ c
            write_cam(tmp_path / folder / f"{i:08d}_cam.txt", MVSNetCam(T, K, 1.0, 0.1))
    T, info = align_cams(tmp_path / "est", tmp_path / "gt")
    assert info["n_cams"] == 5 and info["rms"] < 1e-9
    assert info["scale"] == pytest.approx(s)
    np.testing.assert_allclose(T[:3, :3], s * R_sim, atol=1e-9)


# ---- Tanks ----------------------------------------------------------------------------------
def test_tanks_crop_polygon_and_scores(tmp_path):
    crop_file = tmp_path / "crop.json"
    poly = [[-0.1, -0.1, 9.0], [10.1, -0.1, 9.0], [10.1, 10.1, 9.0], [-0.1, 10.1, 9.0]]
    crop_file.write_text(
        json.dumps(
            {
                "class_name": "SelectionPolygonVolume",
                "orthogonal_axis": "Z",
                "axis_min": -1.0,
                "axis_max": 1.0,
                "bounding_polygon": poly,
            }
        )
    )
    crop = read_crop(crop_file)
    outside = np.array([[20.0, 5, 0], [5, 5, 3.0]])  # outside the polygon / the z range
    assert crop.contains(np.concatenate([GT[:3], outside])).tolist() == [True] * 3 + [False] * 2
    pred = np.concatenate([GT, outside])
    r = evaluate_tanks(pred, GT, tau=0.25, crop=crop, voxel=0)
    assert r["precision"] == 100 and r["recall"] == 100 and r["fscore"] == 100
    half = evaluate_tanks(GT[GT[:, 0] < 4.9], GT, tau=0.25, crop=crop, voxel=0)
    assert half["precision"] == 100 and half["recall"] == pytest.approx(100 * 10 / 21)
    assert half["fscore"] == pytest.approx(2 * 100 * (1000 / 21) / (100 + 1000 / 21))
    shifted = evaluate_tanks(GT + [0, 0, 0.5], GT, tau=0.25, crop=box_volume([[-1] * 3, [11] * 3]))
    assert shifted["fscore"] == 0


def test_voxel_thin_means():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.1, 0.1]])
    out = voxel_thin(pts, 1.0)
    assert sorted(map(tuple, np.round(out, 6))) == [(0.2, 0.2, 0.2), (1.5, 0.1, 0.1)]


# ---- depth folders --------------------------------------------------------------------------
def _depth_scene(root):
    from raymvs_cli.core.types import View
    from raymvs_cli.io.scene import write_mvsnet_scene

    K = np.array([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]])
    views = [
        View(f"{i:08d}", None, K, np.eye(4), 8, 6, depth_min=100.0, depth_max=147.0)
        for i in range(2)
    ]
    gt = np.full((6, 8), 120.0, dtype=np.float32)
    gt[0, :] = 0  # no GT on the first row: 40 valid pixels
    images = [np.zeros((6, 8, 3), dtype=np.uint8)] * 2
    pairs = {0: [(1, 1.0)], 1: [(0, 1.0)]}
    write_mvsnet_scene(root, views, images, pairs, depths=[gt, gt])
    return gt


def test_evaluate_depth_dir_resizes_and_pools(tmp_path):
    from raymvs_cli.io.pfm import write_pfm

    _depth_scene(tmp_path / "scene")
    pred = np.full((3, 4), 120.5, dtype=np.float32)  # half size, resized with nearest
    pred[2, 3] = 0.0  # -> a 2x2 block of missing prediction in the bottom-right corner
    write_pfm(tmp_path / "pred" / "00000000.pfm", pred)
    out = evaluate_depth_dir(tmp_path / "pred", tmp_path / "scene", thresholds=[0.25, 1.0, 200])
    assert out["missing"] == ["00000001"]
    m = out["per_view"]["00000000"]
    assert m["n_valid"] == 40
    assert m["mae"] == pytest.approx((36 * 0.5 + 4 * 120.0) / 40)
    assert m["median_ae"] == pytest.approx(0.5)
    # coarse interval (147 - 100) / 47 = 1: 0.5 < 1 interval for 36 of 40 pixels
    assert m["pct_lt_1int"] == pytest.approx(90.0)
    assert out["interval"] == pytest.approx(1.0)
    assert out["curve"]["pct"] == pytest.approx([0.0, 90.0, 100.0])
    assert out["overall"]["pct_pred_missing"] == pytest.approx(10.0)
    assert out["overall"]["mae"] == pytest.approx(m["mae"])
    png = tmp_path / "curve.png"
    plot_error_curves(png, {"a": out["curve"], "b": out["curve"]})
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_error_curve_strictly_below():
    assert error_curve([0.0, 1.0, 2.0, 3.0], [1.0, 2.5, 10.0]).tolist() == [25.0, 75.0, 100.0]


# ---- CLI ------------------------------------------------------------------------------------
def _cli(args):
    from click.testing import CliRunner

    from raymvs_cli.cli import cli

    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def test_evaluate_depth_and_tanks_commands(tmp_path):
    from raymvs_cli.io.pfm import write_pfm

    gt = _depth_scene(tmp_path / "scene")
    for name, offset in (("a", 0.5), ("b", 3.0)):
        for i in range(2):
            write_pfm(tmp_path / name / f"{i:08d}.pfm", gt + offset)
    out = tmp_path / "depth.json"
    r = _cli(["evaluate", "depth", tmp_path / "a", tmp_path / "b", "--scene", tmp_path / "scene",
              "--plot", tmp_path / "curve.png", "--json", out])  # fmt: skip
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert data["predictions"]["a"]["overall"]["mae"] == pytest.approx(0.5)
    assert data["predictions"]["b"]["overall"]["pct_lt_2int"] == 0
    assert (tmp_path / "curve.png").stat().st_size > 1000

    write_ply(tmp_path / "gt.ply", GT)
    write_ply(tmp_path / "half.ply", GT[GT[:, 0] < 4.9])
    r = _cli(["evaluate", "tanks", tmp_path / "half.ply", "--gt-points", tmp_path / "gt.ply",
              "--tau", "0.25", "--voxel", "0", "--json", "-"])  # fmt: skip
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout[r.stdout.index("{") :])
    assert data["precision"] == 100 and data["recall"] == pytest.approx(100 * 10 / 21)
