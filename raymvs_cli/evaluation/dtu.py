"""The official DTU point-cloud protocol (Aanaes et al., IJCV 2016), re-implemented.

Files, as in the ``SampleSet/MVS Data`` download (``gt_dir`` is the folder holding them)::

    ObsMask/ObsMask{scan}_10.mat   ObsMask (X, Y, Z) bool voxel grid, BB (2, 3) [[min], [max]],
                                   Res (voxel size, mm)
    ObsMask/Plane{scan}.mat        P (4,) ground plane; GT points with P . [x, 1] > 0 are kept
    Points/stl/stl{scan:03d}_total.ply   the structured-light GT points

Protocol (see :mod:`raymvs_cli.evaluation.cloud` for the shared steps):

- the prediction is reduced to a minimum spacing of 0.2 mm (greedy radius filter) and cropped
  to BB;
- accuracy: predicted points whose voxel ``round((p - BB[0]) / Res)`` (0-based) lies in the grid
  and is true in ObsMask, distance to the nearest GT point;
- completeness: GT points inside BB and above the plane, distance to the nearest predicted point
  inside BB;
- means (and medians) over distances below 20 mm, overall = the mean of both;
- also precision / recall / F-score at 0.5, 1, 2, 4 mm.

Numbers match the MATLAB code up to its tie-breaking (its random point order in the
downsampling and MATLAB's round-half-away-from-zero).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import RaymvsError
from .cloud import DTU_THRESHOLDS, CloudDistances, evaluate_cloud

DTU_DOWNSAMPLE = 0.2
DTU_MAX_DIST = 20.0


@dataclass(frozen=True)
class ObsMask:
    """DTU's observability mask.

    Attributes:
        mask: (X, Y, Z) bool voxel grid.
        bbox: (2, 3) float64 ``[[min xyz], [max xyz]]`` (mm).
        res: voxel size (mm).
    """

    mask: np.ndarray
    bbox: np.ndarray
    res: float

    def contains(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) bool: points whose voxel ``round((p - BB[0]) / Res)`` is in the grid and true."""
        idx = np.round((np.asarray(xyz, dtype=np.float64) - self.bbox[0]) / self.res)
        shape = np.array(self.mask.shape)
        ok = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(len(idx), dtype=bool)
        i = idx[ok].astype(np.int64)
        out[ok] = self.mask[i[:, 0], i[:, 1], i[:, 2]]
        return out


def _loadmat(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    from scipy.io import loadmat

    if not path.is_file():
        raise RaymvsError(f"{path}: DTU file not found")
    try:
        data = loadmat(str(path))
    except NotImplementedError as exc:  # MATLAB v7.3 (HDF5) files
        raise RaymvsError(f"{path}: MATLAB v7.3 file, only v5 .mat files are supported") from exc
    except Exception as exc:  # noqa: BLE001 - scipy raises several types for broken files
        raise RaymvsError(f"{path}: cannot read .mat file ({exc})") from exc
    missing = [k for k in keys if k not in data]
    if missing:
        found = sorted(k for k in data if not k.startswith("__"))
        raise RaymvsError(f"{path}: missing variable(s) {missing} (found {found})")
    return {k: data[k] for k in keys}


def read_obs_mask(path: str | os.PathLike) -> ObsMask:
    """Read ``ObsMask{scan}_10.mat`` (variables ObsMask, BB, Res)."""
    path = Path(path)
    d = _loadmat(path, ("ObsMask", "BB", "Res"))
    mask = np.asarray(d["ObsMask"]).astype(bool)
    bbox = np.asarray(d["BB"], dtype=np.float64)
    if mask.ndim != 3:
        raise RaymvsError(f"{path}: ObsMask must be a 3-D grid, got shape {mask.shape}")
    if bbox.size != 6:
        raise RaymvsError(f"{path}: BB must be 2x3, got shape {bbox.shape}")
    bbox = bbox.reshape(2, 3)
    res = np.asarray(d["Res"], dtype=np.float64).ravel()
    if res.size != 1 or not res[0] > 0:
        raise RaymvsError(f"{path}: Res must be one positive number, got {res.tolist()}")
    return ObsMask(mask=mask, bbox=bbox, res=float(res[0]))


def read_plane(path: str | os.PathLike) -> np.ndarray:
    """Read ``Plane{scan}.mat`` -> (4,) plane ``P``; kept points satisfy ``P . [x, 1] > 0``."""
    path = Path(path)
    p = np.asarray(_loadmat(path, ("P",))["P"], dtype=np.float64).ravel()
    if p.size != 4:
        raise RaymvsError(f"{path}: P must have 4 numbers, got {p.size}")
    return p


def above_plane(xyz: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """(N,) bool: ``plane . [x, y, z, 1] > 0``."""
    return np.asarray(xyz, dtype=np.float64) @ plane[:3] + plane[3] > 0


def dtu_paths(scan: int, gt_dir: str | os.PathLike) -> dict[str, Path]:
    """Where the protocol's files for ``scan`` live under ``gt_dir``."""
    root = Path(gt_dir)
    return {
        "obs_mask": root / "ObsMask" / f"ObsMask{scan}_10.mat",
        "plane": root / "ObsMask" / f"Plane{scan}.mat",
        "stl": root / "Points" / "stl" / f"stl{scan:03d}_total.ply",
    }


def evaluate_dtu_points(
    pred_xyz: np.ndarray,
    gt_xyz: np.ndarray,
    obs_mask: ObsMask,
    plane: np.ndarray,
    return_distances: bool = False,
) -> dict[str, float] | tuple[dict[str, float], CloudDistances]:
    """The DTU protocol on in-memory points (module docstring); keys as ``evaluate_cloud``."""
    return evaluate_cloud(
        pred_xyz,
        gt_xyz,
        bbox=obs_mask.bbox,
        thresholds=DTU_THRESHOLDS,
        max_dist=DTU_MAX_DIST,
        downsample=DTU_DOWNSAMPLE,
        gt_mask_fn=lambda p: above_plane(p, plane),
        pred_mask_fn=obs_mask.contains,
        return_distances=return_distances,
    )


def evaluate_dtu(
    pred_ply: str | os.PathLike,
    scan: int,
    gt_dir: str | os.PathLike,
    return_distances: bool = False,
) -> dict[str, float] | tuple[dict[str, float], CloudDistances]:
    """Evaluate a fused cloud on DTU scan ``scan`` with the official files under ``gt_dir``.

    Returns:
        ``evaluate_cloud``'s keys (accuracy, completeness, overall in mm, medians,
        precision/recall/fscore at 0.5, 1, 2, 4 mm in percent, counts) plus ``"scan"``.
    Raises:
        RaymvsError naming the missing or malformed file.
    """
    from ..io.ply import read_ply

    paths = dtu_paths(scan, gt_dir)
    for key in ("obs_mask", "plane", "stl"):
        if not paths[key].is_file():
            raise RaymvsError(
                f"{paths[key]}: DTU file not found (is --gt-dir the folder with "
                "ObsMask/ and Points/?)"
            )
    obs = read_obs_mask(paths["obs_mask"])
    plane = read_plane(paths["plane"])
    gt = read_ply(paths["stl"])["xyz"]
    pred = read_ply(pred_ply)["xyz"]
    if len(pred) == 0:
        raise RaymvsError(f"{pred_ply}: the point cloud is empty")
    result = evaluate_dtu_points(pred, gt, obs, plane, return_distances=return_distances)
    if return_distances:
        result[0]["scan"] = float(scan)
    else:
        result["scan"] = float(scan)
    return result
