"""Refinement of a camera-based similarity by scaled point-to-point ICP against the GT cloud.

A similarity fitted to camera centres alone (:func:`raymvs_cli.evaluation.align.align_cams`)
leaves the rotation as uncertain as the centres, and SfM errors shared by every camera (a
principal point held at the image centre tilts all cameras the same way) rotate the whole
reconstruction while its shape stays right. Scoring such a cloud against GT then measures the
frame, not the shape. As in the Tanks and Temples protocol (Knapitsch et al., SIGGRAPH 2017),
the camera-based similarity is the initial guess of an ICP registration of the prediction onto
the GT cloud, with scale (Umeyama's closed form inside each ICP step):

1. map the prediction into GT coordinates with the initial similarity and keep the points in
   the evaluation box (the GT's bounding box without one) grown by a margin;
2. run open3d's point-to-point ICP with scaling, coarse to fine: both clouds voxel-downsampled
   and the correspondence distance shrinking level by level (:data:`ICP_LEVELS`, in units of
   the GT cloud's median point spacing); a last rigid point-to-plane level (normals of the GT
   cloud) polishes rotation and translation at the scale found. Point-to-point ICP between two
   samplings of a surface stops where the nearest-neighbour pairs stop changing, which leaves
   a tangential slack of a fraction of the point spacing (0.01-0.05 degrees on the synthetic
   cases of ``tests/test_align.py``); pairing each point with the GT's tangent plane removes
   it (0.002-0.01 degrees there);
3. accept the result when it lowers the truncated mean distance of the prediction to the GT
   (distances cut at the finest level's correspondence distance) and the correction stays
   small (a refinement, not a registration from scratch); otherwise keep the initial
   similarity and say why.

The correction ``gt_from_est_refined @ inv(gt_from_est_initial)`` is reported as a rotation
angle (degrees), the distance it moves the cropped prediction's centroid, and a scale change.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .align import apply_similarity, decompose_similarity


@dataclass(frozen=True)
class IcpLevel:
    """One ICP level, lengths in units of the GT cloud's median point spacing.

    Attributes:
        voxel: voxel size of the downsampling of both clouds.
        max_dist: largest correspondence distance.
        iterations: most ICP iterations.
        plane: rigid point-to-plane ICP against the GT's normals (otherwise point-to-point,
            with scaling when the refinement estimates scale).
    """

    voxel: float
    max_dist: float
    iterations: int
    plane: bool = False


ICP_LEVELS = (
    IcpLevel(4.0, 20.0, 30),
    IcpLevel(2.0, 8.0, 30),
    IcpLevel(1.5, 3.0, 50),
    IcpLevel(1.5, 3.0, 30, plane=True),
)
"""Coarse to fine. For a DTU-like scene (0.5 mm spacing) the first level's 10 mm correspondence
distance covers the ~1-2 mm a rotation of half a degree moves the edges of a 250 mm object; the
last levels' 1.5 mm keeps mostly the accurate part of the prediction (the evaluation's
thresholds are 1-4 mm)."""

NORMAL_NEIGHBOURS = 12  # GT points per normal estimate of a point-to-plane level

MAX_POINTS = 100_000
"""Most prediction points per level (a seeded random subset of the voxel-downsampled cloud):
ICP's cost is a nearest-neighbour query per point and iteration, and a few hundred thousand
points over an object fix a similarity far better than the evaluation can tell."""
MAX_ROTATION_DEG = 5.0
MAX_SCALE_CHANGE = 0.05
MIN_POINTS = 100


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (degrees) of the rotation matrix ``R``."""
    c = (float(np.trace(np.asarray(R, dtype=np.float64))) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _pcd(xyz: np.ndarray):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(xyz, dtype=np.float64))
    return pcd


def _inside(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((xyz >= lo) & (xyz <= hi), axis=1)


def _truncated_mean(tree: cKDTree, xyz: np.ndarray, cut: float) -> float:
    d, _ = tree.query(xyz, k=1, distance_upper_bound=cut)
    return float(np.mean(np.minimum(d, cut)))


def refine_alignment(
    pred_xyz: np.ndarray,
    gt_xyz: np.ndarray,
    init: np.ndarray,
    *,
    bbox: np.ndarray | None = None,
    spacing: float | None = None,
    levels: tuple[IcpLevel, ...] = ICP_LEVELS,
    margin: float | None = None,
    with_scale: bool = True,
    max_rotation_deg: float = MAX_ROTATION_DEG,
    max_scale_change: float = MAX_SCALE_CHANGE,
    max_points: int = MAX_POINTS,
    seed: int = 0,
) -> tuple[np.ndarray, dict]:
    """Refine the similarity ``init`` (GT from estimate) by scaled ICP of the prediction on GT.

    Args:
        pred_xyz: (N, 3) predicted points in the estimate's frame.
        gt_xyz: (M, 3) GT points.
        init: (4, 4) initial similarity ``gt_from_est`` (e.g. from the camera centres).
        bbox: (2, 3) evaluation box ``[[min], [max]]`` in GT coordinates (default: the GT
            cloud's bounding box); the prediction is cropped to it grown by ``margin``.
        spacing: length unit of ``levels`` (default: the GT cloud's median point spacing).
        levels: the coarse-to-fine schedule.
        margin: growth of the crop box (default: the first level's correspondence distance).
        with_scale: estimate a scale change too (otherwise a rigid correction).
        max_rotation_deg, max_scale_change: largest correction accepted.
        max_points, seed: most prediction points per level (a random subset, seeded).
    Returns:
        (4x4 refined ``gt_from_est`` - ``init`` itself when the refinement is not accepted,
        info: ``accepted`` (and ``reason`` when not), ``rotation_deg``, ``translation`` (how far
        the correction moves the cropped prediction's centroid, GT units), ``scale_change``
        (relative), ``correction`` (4x4, GT frame), ``mean_dist_before`` / ``mean_dist_after``
        (mean distance to GT cut at ``cut``), ``spacing``, ``n_pred`` / ``n_gt`` (points in the
        crops), ``levels`` (per level: voxel, max_dist, method, points, fitness, inlier_rmse,
        seconds), and ``seconds``).
    """
    import open3d as o3d

    from .cloud import median_spacing

    t0 = time.perf_counter()
    init = np.asarray(init, dtype=np.float64)
    gt = np.asarray(gt_xyz, dtype=np.float64)
    if spacing is None:
        spacing = median_spacing(gt)
    spacing = float(spacing)
    if margin is None:
        margin = levels[0].max_dist * spacing
    box = np.asarray(bbox, dtype=np.float64).reshape(2, 3) if bbox is not None else None
    if box is None:
        box = np.stack([gt.min(0), gt.max(0)])
    lo, hi = box[0] - margin, box[1] + margin
    pred = apply_similarity(np.asarray(pred_xyz, dtype=np.float64), init)
    pred = pred[_inside(pred, lo, hi)]
    reach = levels[0].max_dist * spacing  # GT points a cropped prediction point can match
    gt = gt[_inside(gt, lo - reach, hi + reach)]
    info: dict = {"spacing": spacing, "n_pred": len(pred), "n_gt": len(gt)}

    def keep_init(reason: str) -> tuple[np.ndarray, dict]:
        info.update(accepted=False, reason=reason, seconds=time.perf_counter() - t0)
        return init, info

    if len(pred) < MIN_POINTS or len(gt) < MIN_POINTS:
        return keep_init(
            f"too few points near the evaluation box ({len(pred)} predicted, {len(gt)} GT; "
            f"need {MIN_POINTS})"
        )
    src_full, tgt_full = _pcd(pred), _pcd(gt)
    reg = o3d.pipelines.registration
    point_to_point = reg.TransformationEstimationPointToPoint(with_scaling=with_scale)
    D = np.eye(4)
    per_level = []
    src_pts = pred
    rng = np.random.default_rng(seed)
    for level in levels:
        t_level = time.perf_counter()
        voxel = level.voxel * spacing
        src = src_full.voxel_down_sample(voxel)
        if len(src.points) > max_points:
            src = src.select_by_index(np.sort(rng.choice(len(src.points), max_points, False)))
        tgt = tgt_full.voxel_down_sample(voxel)
        estimation = point_to_point
        if level.plane:
            tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=NORMAL_NEIGHBOURS))
            estimation = reg.TransformationEstimationPointToPlane()
        result = reg.registration_icp(
            src,
            tgt,
            level.max_dist * spacing,
            D,
            estimation,
            reg.ICPConvergenceCriteria(
                relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=level.iterations
            ),
        )
        D = np.asarray(result.transformation, dtype=np.float64).copy()
        src_pts = np.asarray(src.points)
        per_level.append(
            {
                "voxel": voxel,
                "max_dist": level.max_dist * spacing,
                "method": "point-to-plane" if level.plane else "point-to-point",
                "points": len(src_pts),
                "fitness": float(result.fitness),
                "inlier_rmse": float(result.inlier_rmse),
                "seconds": time.perf_counter() - t_level,
            }
        )
    cut = levels[-1].max_dist * spacing
    tree = cKDTree(gt)
    before = _truncated_mean(tree, src_pts, cut)
    after = _truncated_mean(tree, apply_similarity(src_pts, D), cut)
    s, R, _ = decompose_similarity(D)
    centroid = pred.mean(0)
    info.update(
        rotation_deg=rotation_angle_deg(R),
        translation=float(np.linalg.norm(apply_similarity(centroid[None], D)[0] - centroid)),
        scale_change=s - 1.0,
        correction=D,
        mean_dist_before=before,
        mean_dist_after=after,
        cut=cut,
        levels=per_level,
    )
    if not np.all(np.isfinite(D)):
        return keep_init("ICP diverged (non-finite transform)")
    if info["rotation_deg"] > max_rotation_deg or abs(info["scale_change"]) > max_scale_change:
        return keep_init(
            f"correction too large for a refinement (rotation {info['rotation_deg']:.3g} deg, "
            f"scale change {100 * info['scale_change']:+.3g} %; limits {max_rotation_deg:g} deg, "
            f"{100 * max_scale_change:g} %)"
        )
    if after > before:
        return keep_init(
            f"ICP did not bring the prediction closer to GT (mean distance {before:.4g} -> "
            f"{after:.4g})"
        )
    info.update(accepted=True, seconds=time.perf_counter() - t0)
    return D @ init, info


def align_to_gt(
    pred_xyz: np.ndarray,
    init: np.ndarray,
    gt_xyz: np.ndarray | None = None,
    *,
    icp: bool = True,
    **kwargs,
) -> tuple[np.ndarray, dict]:
    """``init`` refined by :func:`refine_alignment` when ICP is on and a GT cloud is given.

    ICP needs the GT cloud: without one (or with ``icp=False``) ``init`` is returned as it is.

    Returns:
        (4x4 ``gt_from_est``, info with ``ran`` (bool) and either ``reason`` (not run) or the
        fields of :func:`refine_alignment`).
    """
    if not icp:
        return np.asarray(init, dtype=np.float64), {"ran": False, "reason": "ICP turned off"}
    if gt_xyz is None or len(gt_xyz) == 0:
        return np.asarray(init, dtype=np.float64), {"ran": False, "reason": "no GT cloud"}
    T, info = refine_alignment(pred_xyz, gt_xyz, init, **kwargs)
    return T, {"ran": True, **info}


def describe_correction(info: dict) -> str:
    """One line about an :func:`align_to_gt` result, for the console."""
    if not info.get("ran"):
        return f"ICP not run: {info.get('reason', '')}"
    if "rotation_deg" not in info:
        return f"ICP not applied: {info.get('reason', '')}"
    text = (
        f"ICP correction: rotation {info['rotation_deg']:.3f} deg, translation "
        f"{info['translation']:.4g}, scale change {100 * info['scale_change']:+.3f} %; mean "
        f"distance to GT (cut at {info['cut']:.3g}) {info['mean_dist_before']:.4g} -> "
        f"{info['mean_dist_after']:.4g}"
    )
    return text if info.get("accepted") else f"{text}; not applied: {info['reason']}"
