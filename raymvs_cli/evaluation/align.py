"""Similarity alignment of an estimated reconstruction to ground truth via camera centres.

SfM reconstructs up to an unknown similarity; to score its fused cloud against GT in GT
coordinates, estimate ``x_gt = s R x_est + t`` from corresponding camera centres (Umeyama,
"Least-squares estimation of transformation parameters between two point patterns", PAMI 1991)
and apply it to the cloud.

The centres fix the frame only as well as SfM placed them: an error every camera shares (a
principal point held at the image centre tilts them all alike) rotates the whole cloud, which
the centres do not see. :func:`raymvs_cli.evaluation.icp.align_to_gt` refines this similarity
by scaled ICP of the cloud against the GT cloud; ``raymvs evaluate cloud --align-cams`` and
``benchmarks/bench_quality.py`` do so by default.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core.errors import RaymvsError


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """Least-squares similarity ``dst ~ s R src + t``.

    Args:
        src, dst: (N, 3) corresponding points, N >= 3 and not collinear.
        with_scale: estimate ``s`` (otherwise ``s = 1``, a rigid transform).
    Returns:
        (4, 4) float64 matrix ``[[s R, t], [0, 1]]``.
    Raises:
        ValueError for mismatched shapes, fewer than 3 points or a degenerate configuration.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama: need two (N, 3) arrays, got {src.shape} and {dst.shape}")
    n = len(src)
    if n < 3:
        raise ValueError(f"umeyama: need at least 3 correspondences, got {n}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs**2).sum() / n)
    cov = xd.T @ xs / n  # (3, 3) = E[(d - mu_d)(s - mu_s)^T]
    U, D, Vt = np.linalg.svd(cov)
    if var_s <= 0 or D[1] <= 1e-12 * max(D[0], 1e-300):
        raise ValueError("umeyama: points are coincident or collinear, similarity is undefined")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = t
    return T


def decompose_similarity(T: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R (3, 3), t (3,)) of a 4x4 similarity ``[[s R, t], [0, 1]]``."""
    A = np.asarray(T, dtype=np.float64)[:3, :3]
    s = float(np.cbrt(np.linalg.det(A)))
    return s, A / s, np.asarray(T, dtype=np.float64)[:3, 3].copy()


def apply_similarity(xyz: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(N, 3) points mapped by the 4x4 similarity ``T`` (same dtype as float input, else f64)."""
    pts = np.asarray(xyz)
    dtype = pts.dtype if np.issubdtype(pts.dtype, np.floating) else np.float64
    T = np.asarray(T, dtype=np.float64)
    out = pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return out.astype(dtype, copy=False)


def transform_normals(normals: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(N, 3) normals rotated by the rotation part of ``T`` (scale removed)."""
    _, R, _ = decompose_similarity(T)
    n = np.asarray(normals)
    return (n.astype(np.float64) @ R.T).astype(n.dtype if n.dtype.kind == "f" else np.float64)


def _cam_files(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        raise RaymvsError(f"{folder}: cams folder not found")
    files = {p.name: p for p in sorted(folder.glob("*_cam.txt"))}
    if not files:
        files = {p.name: p for p in sorted(folder.glob("*.txt")) if p.name != "pair.txt"}
    if not files:
        raise RaymvsError(f"{folder}: no MVSNet camera files (*_cam.txt)")
    return files


def camera_centres(folder: str | os.PathLike) -> dict[str, np.ndarray]:
    """``{file name: (3,) camera centre}`` for the MVSNet cam files in ``folder``."""
    from ..io.mvsnet import read_cam

    out = {}
    for name, path in _cam_files(Path(folder)).items():
        T = read_cam(path).cam_from_world
        out[name] = -T[:3, :3].T @ T[:3, 3]
    return out


def align_cams(
    est_dir: str | os.PathLike, gt_dir: str | os.PathLike, with_scale: bool = True
) -> tuple[np.ndarray, dict[str, float]]:
    """Similarity mapping the estimated cameras' frame onto the GT cameras' frame.

    Cameras are matched by file name (``00000012_cam.txt`` in both folders).

    Returns:
        (4x4 similarity ``gt_from_est``, info ``{"n_cams", "scale", "rms", "max"}`` where rms/max
        are the residual centre distances after alignment, in GT units).
    Raises:
        RaymvsError when fewer than 3 cameras match or they are degenerate.
    """
    est = camera_centres(est_dir)
    gt = camera_centres(gt_dir)
    names = sorted(set(est) & set(gt))
    if len(names) < 3:
        raise RaymvsError(
            f"{est_dir}: only {len(names)} camera file name(s) also in {gt_dir}, need at least 3"
        )
    src = np.stack([est[n] for n in names])
    dst = np.stack([gt[n] for n in names])
    try:
        T = umeyama(src, dst, with_scale=with_scale)
    except ValueError as exc:
        raise RaymvsError(f"{est_dir}: cannot align cameras to {gt_dir} ({exc})") from None
    res = np.linalg.norm(apply_similarity(src, T) - dst, axis=1)
    info = {
        "n_cams": float(len(names)),
        "scale": decompose_similarity(T)[0],
        "rms": float(np.sqrt(np.mean(res**2))),
        "max": float(res.max()),
    }
    return T, info
