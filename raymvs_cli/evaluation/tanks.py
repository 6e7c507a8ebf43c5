"""Tanks-and-Temples style precision / recall / F-score at a distance threshold tau.

Follows the published protocol (Knapitsch et al., SIGGRAPH 2017) as far as it goes without the
benchmark's own files:

1. crop the prediction and the GT to the evaluation volume (an axis-aligned box or a crop
   polygon JSON as the official ``{scene}.json``);
2. thin both clouds on a voxel grid of size ``voxel`` (default tau; one point per occupied
   voxel, the mean of its points - what the official script's ``voxel_down_sample(tau)`` does);
3. precision = % of predicted points within tau of the GT, recall = % of GT points within tau
   of the prediction, F-score = 2PR / (P + R).

**Not official numbers.** The benchmark first registers the reconstruction to the GT with its
``{scene}_trans.txt`` / ``{scene}_COLMAP_SfM.log`` alignment and an ICP refinement; this module
does no such alignment (give it clouds already in GT coordinates, e.g. aligned with
:func:`raymvs_cli.evaluation.align.align_cams`). Official F-scores need the official toolbox.

Crop polygon JSON (official ``SelectionPolygonVolume``)::

    {"class_name": "SelectionPolygonVolume", "orthogonal_axis": "Z",
     "axis_min": -1.0, "axis_max": 2.5, "bounding_polygon": [[x, y, z], ...]}

A point is inside when its coordinate along ``orthogonal_axis`` is in [axis_min, axis_max] and
its projection onto the other two axes is inside the polygon (the polygon's own coordinate
along the orthogonal axis is ignored). A JSON with ``"bbox": [[min], [max]]`` (as
``gt/meta.json``) is read as an axis-aligned box.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..core.errors import RaymvsError
from .cloud import CloudDistances

_AXES = {"X": 0, "Y": 1, "Z": 2}


@dataclass(frozen=True)
class CropVolume:
    """An evaluation volume: a polygon prism along one axis, or an axis-aligned box.

    Attributes:
        polygon: (M, 2) polygon in the two axes other than ``axis`` (None for a box).
        axis: index (0, 1, 2) of the orthogonal axis.
        axis_min, axis_max: extent along ``axis``.
        bbox: (2, 3) box ``[[min], [max]]`` when this is an axis-aligned box.
    """

    polygon: np.ndarray | None = None
    axis: int = 2
    axis_min: float = -np.inf
    axis_max: float = np.inf
    bbox: np.ndarray | None = None

    def contains(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) bool: points inside the volume."""
        pts = np.asarray(xyz, dtype=np.float64)
        if self.bbox is not None:
            return np.all((pts >= self.bbox[0]) & (pts <= self.bbox[1]), axis=1)
        from matplotlib.path import Path as PolygonPath

        along = pts[:, self.axis]
        inside = (along >= self.axis_min) & (along <= self.axis_max)
        others = [i for i in range(3) if i != self.axis]
        if np.any(inside):
            poly = PolygonPath(self.polygon)
            inside[inside] = poly.contains_points(pts[inside][:, others])
        return inside


def box_volume(bbox: np.ndarray | Sequence) -> CropVolume:
    """A crop volume for the axis-aligned box ``[[min xyz], [max xyz]]``."""
    box = np.asarray(bbox, dtype=np.float64).reshape(2, 3)
    if np.any(box[0] > box[1]):
        raise ValueError(f"box_volume: min {box[0].tolist()} exceeds max {box[1].tolist()}")
    return CropVolume(bbox=box)


def read_crop(path: str | os.PathLike) -> CropVolume:
    """Read a crop JSON (official polygon volume, or ``{"bbox": [[min], [max]]}``)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise RaymvsError(f"{path}: cannot read crop file ({exc.strerror or exc})") from exc
    except json.JSONDecodeError as exc:
        raise RaymvsError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise RaymvsError(f"{path}: crop file must hold a JSON object")
    if "bounding_polygon" not in data:
        if "bbox" in data:
            try:
                return box_volume(data["bbox"])
            except (ValueError, TypeError) as exc:
                raise RaymvsError(f"{path}: bad 'bbox' ({exc})") from None
        raise RaymvsError(f"{path}: crop file needs 'bounding_polygon' (or 'bbox')")
    axis_name = str(data.get("orthogonal_axis", "Z")).upper()
    if axis_name not in _AXES:
        raise RaymvsError(f"{path}: orthogonal_axis must be X, Y or Z, got {axis_name!r}")
    axis = _AXES[axis_name]
    try:
        poly = np.asarray(data["bounding_polygon"], dtype=np.float64)
        axis_min, axis_max = float(data["axis_min"]), float(data["axis_max"])
    except KeyError as exc:
        raise RaymvsError(f"{path}: crop file lacks {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise RaymvsError(f"{path}: bad crop numbers ({exc})") from None
    if poly.ndim != 2 or poly.shape[1] != 3 or len(poly) < 3:
        raise RaymvsError(f"{path}: bounding_polygon must be 3 or more [x, y, z] points")
    others = [i for i in range(3) if i != axis]
    return CropVolume(polygon=poly[:, others], axis=axis, axis_min=axis_min, axis_max=axis_max)


def voxel_thin(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) one point per occupied voxel of size ``voxel`` (the mean of its points)."""
    pts = np.asarray(xyz, dtype=np.float64)
    if voxel <= 0 or len(pts) == 0:
        return pts
    keys = np.floor((pts - pts.min(0)) / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, pts)
    return sums / counts[:, None]


def evaluate_tanks(
    pred_xyz: np.ndarray,
    gt_xyz: np.ndarray,
    tau: float,
    crop: CropVolume | None = None,
    voxel: float | None = None,
    return_distances: bool = False,
) -> dict[str, float] | tuple[dict[str, float], CloudDistances]:
    """Precision, recall and F-score (percent) at ``tau`` (module docstring; scene units).

    Args:
        pred_xyz, gt_xyz: (N, 3) clouds in the same (GT) frame.
        tau: distance threshold (> 0).
        crop: evaluation volume applied to both clouds (None = everything).
        voxel: thinning voxel size for both clouds (default ``tau``; 0 disables it).
        return_distances: also return the per-point distances of the thinned clouds.
    Returns:
        ``{"precision", "recall", "fscore", "tau", "n_pred", "n_gt", "accuracy_median",
        "completeness_median"}`` (medians of the distances, scene units).
    """
    if not tau > 0:
        raise ValueError(f"evaluate_tanks: tau must be positive, got {tau}")
    pred = np.asarray(pred_xyz, dtype=np.float64)
    gt = np.asarray(gt_xyz, dtype=np.float64)
    pred = pred[np.isfinite(pred).all(1)]
    gt = gt[np.isfinite(gt).all(1)]
    if crop is not None:
        pred, gt = pred[crop.contains(pred)], gt[crop.contains(gt)]
    v = tau if voxel is None else voxel
    pred, gt = voxel_thin(pred, v), voxel_thin(gt, v)
    nan = float("nan")
    if len(pred) and len(gt):
        d_pred, _ = cKDTree(gt).query(pred, k=1, workers=-1)
        d_gt, _ = cKDTree(pred).query(gt, k=1, workers=-1)
    else:
        d_pred = np.full(len(pred), np.inf)
        d_gt = np.full(len(gt), np.inf)
    p = float(100.0 * np.mean(d_pred < tau)) if len(pred) else nan
    r = float(100.0 * np.mean(d_gt < tau)) if len(gt) else nan
    f = 2 * p * r / (p + r) if p + r > 0 else (0.0 if len(pred) and len(gt) else nan)
    out = {
        "precision": p,
        "recall": r,
        "fscore": float(f),
        "tau": float(tau),
        "n_pred": float(len(pred)),
        "n_gt": float(len(gt)),
        "accuracy_median": float(np.median(d_pred)) if len(pred) else nan,
        "completeness_median": float(np.median(d_gt)) if len(gt) else nan,
    }
    if not return_distances:
        return out
    used_p, used_g = np.ones(len(pred), dtype=bool), np.ones(len(gt), dtype=bool)
    return out, CloudDistances(pred, np.asarray(d_pred), used_p, gt, np.asarray(d_gt), used_g)
