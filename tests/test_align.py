"""ICP refinement of the camera-based alignment (raymvs_cli.evaluation.icp) on synthetic scenes.

The scene: a bumpy closed object standing on a table in front of a wall (DTU-like, mm). The GT
cloud samples all of it; the prediction is an independent sampling of what a front-facing rig
sees (the front of the object, part of the table and of the wall) with noise along the normals
and 1 % outliers, so the two clouds overlap partially and no point has an exact twin.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from raymvs_cli.evaluation import icp as icp_module
from raymvs_cli.evaluation.align import align_cams, apply_similarity, decompose_similarity, umeyama
from raymvs_cli.evaluation.icp import align_to_gt, refine_alignment, rotation_angle_deg
from raymvs_cli.io.mvsnet import MVSNetCam, write_cam
from raymvs_cli.io.ply import write_ply

BOX = np.array([[-80.0, -80.0, -1.0], [80.0, 82.0, 80.0]])  # the evaluation box (GT frame)
# gt_from_est of the synthetic "SfM" frame: another scale, orientation and origin
EST = np.eye(4)
EST[:3, :3] = 2.0 * Rotation.from_euler("xyz", [30, -20, 50], degrees=True).as_matrix()
EST[:3, 3] = [10.0, -5.0, 3.0]


def _object(rng: np.random.Generator, n: int, front_only: bool = False):
    """Points on a bumpy closed surface of radius ~30 above the table, and their normals."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    u, v = np.arctan2(d[:, 1], d[:, 0]), np.arccos(np.clip(d[:, 2], -1, 1))
    r = 30.0 * (1 + 0.12 * np.sin(3 * u) * np.sin(2 * v) + 0.08 * np.cos(5 * v))
    r *= 1 + 0.05 * np.sin(2 * u + 1)
    p = d * r[:, None] + [0.0, 0.0, 28.0]
    keep = p[:, 2] > 0.5
    if front_only:  # the side the cameras (at negative y) see
        keep &= np.abs(u + np.pi / 2) < 2.0
    return p[keep], d[keep]


def make_scene(seed: int = 0, n: int = 40000, noise: float = 0.15):
    """(GT points, predicted points, camera centres), all in the GT frame."""
    rng = np.random.default_rng(seed)
    obj, _ = _object(rng, n)
    table = rng.uniform([-80, -80], [80, 80], (n // 2, 2))
    table = table[np.hypot(*table.T) > 26]
    wall = np.column_stack(
        [rng.uniform(-80, 80, n // 4), np.full(n // 4, 80.0), rng.uniform(0, 80, n // 4)]
    )
    gt = np.concatenate([obj, np.column_stack([table, np.zeros(len(table))]), wall])

    p_obj, normals = _object(rng, 3 * n // 4, front_only=True)
    p_obj = p_obj + normals * rng.normal(0, noise, (len(p_obj), 1))
    p_table = rng.uniform([-60, -70], [60, 40], (n // 3, 2))
    p_table = p_table[np.hypot(*p_table.T) > 30]
    p_table = np.column_stack([p_table, rng.normal(0, noise, len(p_table))])
    m = n // 8
    p_wall = np.column_stack(
        [rng.uniform(-50, 50, m), 80 + rng.normal(0, noise, m), rng.uniform(0, 60, m)]
    )
    outliers = rng.uniform([-80, -80, 0], [80, 80, 80], (n // 100, 3))
    pred = np.concatenate([p_obj, p_table, p_wall, outliers])

    az = np.radians(np.linspace(-160, -20, 10))  # a DTU-like arc in front of the object
    cams = np.column_stack([220 * np.cos(az), 220 * np.sin(az), np.full(len(az), 160.0)])
    return gt, pred, cams


def tilt(degrees: float, about: np.ndarray, axis=(1.0, 0.4, 0.2)) -> np.ndarray:
    """4x4 rotation by ``degrees`` about ``axis`` through the point ``about``."""
    axis = np.asarray(axis) / np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(degrees) * axis).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, about - R @ about
    return T


def residual_deg(T: np.ndarray, truth: np.ndarray) -> float:
    """Rotation angle of ``T @ inv(truth)``: how far ``T`` is from the true gt_from_est."""
    return rotation_angle_deg(decompose_similarity(T @ np.linalg.inv(truth))[1])


def tilted_case(degrees: float, seed: int = 0):
    """The prediction in the est frame, rotated by ``degrees`` about the cameras' centroid
    (the cameras' centres themselves exact), the centres' similarity and the truth."""
    gt, pred, cams = make_scene(seed)
    P = tilt(degrees, cams.mean(0))
    pred_est = apply_similarity(pred, np.linalg.inv(EST) @ P)
    cams_est = apply_similarity(cams, np.linalg.inv(EST))
    init = umeyama(cams_est, cams)
    truth = np.linalg.inv(P) @ EST  # what maps the tilted prediction onto GT
    return gt, pred_est, init, truth


@pytest.mark.parametrize("seed", [0, 1])
def test_icp_takes_out_a_half_degree_rotation(seed):
    gt, pred_est, init, truth = tilted_case(0.5, seed)
    assert residual_deg(init, truth) == pytest.approx(0.5, abs=1e-6)  # the centres are blind
    T, info = refine_alignment(pred_est, gt, init, bbox=BOX)
    assert info["accepted"]
    assert residual_deg(T, truth) < 0.02
    assert info["rotation_deg"] == pytest.approx(0.5, abs=0.02)
    assert abs(info["scale_change"]) < 1e-3
    assert info["mean_dist_after"] < info["mean_dist_before"]
    # the prediction scored in the refined frame is as close to the truth's mapping as noise
    moved = apply_similarity(pred_est, T) - apply_similarity(pred_est, truth)
    assert np.median(np.linalg.norm(moved, axis=1)) < 0.02


def test_icp_leaves_an_aligned_cloud_in_place():
    gt, pred_est, init, truth = tilted_case(0.0)
    T, info = refine_alignment(pred_est, gt, init, bbox=BOX)
    assert residual_deg(T, truth) < 0.02
    assert info["rotation_deg"] < 0.02 and abs(info["scale_change"]) < 1e-3
    s, _, _ = decompose_similarity(T @ np.linalg.inv(truth))
    assert s == pytest.approx(1.0, abs=1e-3)


def test_icp_refuses_a_large_correction():
    gt, pred_est, init, _ = tilted_case(0.5)
    T, info = refine_alignment(pred_est, gt, init, bbox=BOX, max_rotation_deg=0.1)
    assert not info["accepted"] and "too large" in info["reason"]
    np.testing.assert_array_equal(T, init)


def test_no_icp_without_gt_cloud(monkeypatch):
    def must_not_run(*args, **kwargs):
        raise AssertionError("ICP ran without a GT cloud")

    monkeypatch.setattr(icp_module, "refine_alignment", must_not_run)
    _, pred_est, init, _ = tilted_case(0.5)
    for gt in (None, np.zeros((0, 3))):
        T, info = align_to_gt(pred_est, init, gt)
        np.testing.assert_array_equal(T, init)
        assert info == {"ran": False, "reason": "no GT cloud"}
    T, info = align_to_gt(pred_est, init, np.ones((10, 3)), icp=False)
    np.testing.assert_array_equal(T, init)
    assert not info["ran"]


def _write_cams(folder, centres: np.ndarray) -> None:
    K = np.array([[500.0, 0, 320], [0, 500.0, 256], [0, 0, 1]])
    for i, c in enumerate(centres):
        T = np.eye(4)
        T[:3, 3] = -c  # identity orientation: only the centres matter to the alignment
        write_cam(folder / f"{i:08d}_cam.txt", MVSNetCam(T, K, 100.0, 1.0))


def _cli(args):
    from click.testing import CliRunner

    from raymvs_cli.cli import cli

    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def test_cli_align_cams_with_and_without_icp(tmp_path):
    gt, pred, cams = make_scene(0)
    P = tilt(0.5, cams.mean(0))
    write_ply(tmp_path / "gt.ply", gt.astype(np.float32))
    write_ply(tmp_path / "pred.ply", apply_similarity(pred, np.linalg.inv(EST) @ P))
    _write_cams(tmp_path / "cams_gt", cams)
    _write_cams(tmp_path / "cams_est", apply_similarity(cams, np.linalg.inv(EST)))
    raw, _ = align_cams(tmp_path / "cams_est", tmp_path / "cams_gt")
    base = ["evaluate", "cloud", tmp_path / "pred.ply", "--gt-points", tmp_path / "gt.ply",
            "--bbox", ",".join(str(v) for v in BOX.ravel()),
            "--align-cams", tmp_path / "cams_est", tmp_path / "cams_gt"]  # fmt: skip
    results = {}
    for flag in ("--no-icp", "--icp"):
        out = tmp_path / f"{flag[2:]}.json"
        r = _cli([*base, flag, "--json", out])
        assert r.exit_code == 0, r.output
        results[flag] = json.loads(out.read_text())
    no_icp, icp = results["--no-icp"], results["--icp"]
    # --no-icp: the centres' similarity as it is
    assert no_icp["alignment"]["icp"] == {"ran": False, "reason": "ICP turned off"}
    np.testing.assert_allclose(no_icp["alignment"]["gt_from_est"], raw, atol=1e-12)
    # default: refined, the correction printed and in the JSON
    info = icp["alignment"]["icp"]
    assert info["ran"] and info["accepted"]
    assert info["rotation_deg"] == pytest.approx(0.5, abs=0.02)
    assert {"translation", "scale_change", "correction"} <= set(info)
    printed = re.search(r"ICP correction: rotation ([0-9.]+) deg", r.output)
    assert printed and float(printed.group(1)) == pytest.approx(info["rotation_deg"], abs=1e-3)
    np.testing.assert_allclose(icp["alignment"]["gt_from_est_cameras"], raw, atol=1e-12)
    truth = np.linalg.inv(P) @ EST
    assert residual_deg(np.asarray(icp["alignment"]["gt_from_est"]), truth) < 0.02
    assert icp["accuracy"] < no_icp["accuracy"] and icp["completeness"] < no_icp["completeness"]
