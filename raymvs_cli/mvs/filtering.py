"""Depth-map filtering: confidence + geometric consistency (MVSNet, Yao et al. 2018, Sec. 4.2).

Steps for one reference view with depth ``d_ref`` (H, W):

1. Confidence: keep pixels whose network confidence >= ``conf_threshold`` (MVSNet calls this the
   photometric filter).
2. Geometric, per source s (all pixels at once):
   a. lift each reference pixel p at d_ref(p) to 3D and project it into s -> q, z_s;
   b. read the source depth d_s(q) (bilinear or nearest);
   c. lift q at d_s(q) back to 3D and project it into the reference -> p', depth d'(p);
   d. s agrees with p when |p' - p| < ``max_reproj_error`` px and
      |d'(p) - d_ref(p)| / d_ref(p) < ``max_rel_depth_diff``.
3. Keep p when it passes 1 and at least ``min(min_consistent, S)`` sources agree (at least
   one: without sources nothing is kept), or at least ``min(tight_consistent, that number)``
   agree within ``tight_factor`` times both thresholds (dynamic consistency: fewer views
   suffice when they agree more closely; ``tight_consistent = 0`` turns it off). The
   pipeline checks with more views than the depth sources and asks ``min(min_consistent,
   number of depth sources)``: on a sparse ring, where a view has two real neighbours, a third
   checking view that barely overlaps does not make three agreeing views necessary.
4. Averaged depth: the mean of d_ref(p) and the d'(p) of the sources agreeing under 2d.

The math works in the reference camera frame (relative transforms composed in float64, points
in float32), so large world coordinates lose no precision. Source depth maps may have other
sizes than the reference. Pure torch: :func:`filter_depth`; stage helper over the depth
cache: :func:`filter_view`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..config import FilterConfig
from ..core import geometry
from ..core.types import View

log = logging.getLogger(__name__)


def _as64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def reproject_source(
    ref_depth: torch.Tensor,
    ref_K: torch.Tensor,
    src_depth: torch.Tensor,
    src_K: torch.Tensor,
    src_from_ref: torch.Tensor,
    sample_mode: str = "bilinear",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reference pixels -> source -> back to the reference (steps 2a-2c).

    Args:
        ref_depth: (H, W) reference depth (<= 0 or non-finite = invalid).
        ref_K: (3, 3) reference intrinsics.
        src_depth: (Hs, Ws) source depth (<= 0 or non-finite = invalid).
        src_K: (3, 3) source intrinsics.
        src_from_ref: (4, 4) reference camera -> source camera.
        sample_mode: "bilinear" (only where all four neighbours are valid) or "nearest".
    Returns:
        reproj_err: (H, W) |p' - p| in reference pixels (inf where invalid).
        reproj_depth: (H, W) depth d' of the round trip in the reference camera (0 if invalid).
        valid: (H, W) bool, the round trip is defined (in front of both, inside the source,
            source depth valid).
    """
    H, W = ref_depth.shape
    Hs, Ws = src_depth.shape
    dtype = torch.float32
    # Homogeneous maps composed in float64 (pinhole K: last row [0, 0, 1]):
    #   source pixel  ~ A [u, v, 1] d + b          A = K_s R K_r^-1, b = K_s t
    #   back in ref   ~ B [u_s, v_s, 1] d_s + c    B = K_r R^T K_s^-1, c = -K_r R^T t
    # Full-size temporaries are few and updated in place: at 640x512 the cost is dominated by
    # allocating and touching memory, not by arithmetic.
    K_r, K_s, T = ref_K.double(), src_K.double(), src_from_ref.double()
    R, t = T[:3, :3], T[:3, 3]
    A = K_s @ R @ torch.linalg.inv(K_r)
    b = (K_s @ t).tolist()
    B = (K_r @ R.T @ torch.linalg.inv(K_s)).tolist()
    c = (-(K_r @ R.T @ t)).tolist()
    dev = ref_depth.device
    u = torch.arange(W, device=dev, dtype=torch.float64)
    v = torch.arange(H, device=dev, dtype=torch.float64)

    def grid_affine(row: int) -> torch.Tensor:
        # A[row] . [u, v, 1] over the pixel grid as a broadcast sum of a row and a column
        return (A[row, 0] * u)[None, :].float() + (A[row, 1] * v + A[row, 2])[:, None].float()

    d = torch.nan_to_num(ref_depth.to(dtype), nan=0.0, posinf=0.0, neginf=0.0)
    # 2a: project the reference pixels into the source
    z_s = grid_affine(2).mul_(d).add_(b[2])
    safe_z = z_s.clamp(min=geometry.EPS)
    u_s = grid_affine(0).mul_(d).add_(b[0]).div_(safe_z)
    v_s = grid_affine(1).mul_(d).add_(b[1]).div_(safe_z)
    # 2b: source depth and validity at (u_s, v_s); bilinear weights on an invalid (or outside)
    # neighbour make the validity < 1, so interpolation never blends with missing depth
    d_src = torch.nan_to_num(src_depth.to(dtype), nan=0.0, posinf=0.0, neginf=0.0)
    stacked = torch.stack([d_src, (d_src > 0).to(dtype)])[None]  # (1, 2, Hs, Ws)
    grid = torch.stack(
        [u_s * (2.0 / max(Ws - 1, 1)) - 1.0, v_s * (2.0 / max(Hs - 1, 1)) - 1.0], dim=-1
    )[None]
    sampled = F.grid_sample(
        stacked, grid, mode=sample_mode, padding_mode="zeros", align_corners=True
    )[0]
    d_s, v_ok = sampled[0], sampled[1]
    # 2c: lift (u_s, v_s) at d_s in the source camera, project back into the reference
    z_r = (u_s * B[2][0]).add_(v_s, alpha=B[2][1]).add_(B[2][2]).mul_(d_s).add_(c[2])
    safe_zr = z_r.clamp(min=geometry.EPS)
    du = (u_s * B[0][0]).add_(v_s, alpha=B[0][1]).add_(B[0][2]).mul_(d_s).add_(c[0])
    du = du.div_(safe_zr).sub_(u.float()[None, :])
    dv = (u_s * B[1][0]).add_(v_s, alpha=B[1][1]).add_(B[1][2]).mul_(d_s).add_(c[1])
    dv = dv.div_(safe_zr).sub_(v.float()[:, None])
    err = du.square_().add_(dv.square_()).sqrt_()
    valid = (v_ok > 0.999).logical_and_(d > 0)
    valid.logical_and_(z_s > geometry.EPS).logical_and_(z_r > geometry.EPS)
    err = err.masked_fill_(~valid, float("inf"))
    reproj_depth = z_r.masked_fill_(~valid, 0.0)
    return err, reproj_depth, valid


def filter_depth(
    ref_depth: torch.Tensor,
    ref_conf: torch.Tensor | None,
    ref_K: torch.Tensor,
    ref_cam_from_world: torch.Tensor,
    src_depths: Sequence[torch.Tensor],
    src_Ks: Sequence[torch.Tensor],
    src_cam_from_worlds: Sequence[torch.Tensor],
    config: FilterConfig,
    required: int | None = None,
) -> dict[str, torch.Tensor]:
    """Photometric + geometric filter of one reference depth map (module steps 1-4).

    Args:
        ref_depth: (H, W) reference depth.
        ref_conf: (H, W) confidence in [0, 1], or None to skip the confidence test.
        ref_K: (3, 3); ref_cam_from_world: (4, 4).
        src_depths: S tensors (Hs, Ws), one per source (sizes may differ).
        src_Ks: S tensors (3, 3); src_cam_from_worlds: S tensors (4, 4).
        config: thresholds.
        required: agreeing sources a pixel needs (default ``min(config.min_consistent, S)``;
            the pipeline passes the count of the view's depth sources instead of S, so that
            extra checking views can confirm a pixel but never raise the bar).
    Returns:
        dict with
        ``mask``: (H, W) bool, pixels kept;
        ``depth``: (H, W) averaged depth where kept, 0 elsewhere;
        ``num_consistent``: (H, W) int64, agreeing sources per pixel;
        ``num_tight``: (H, W) int64, sources agreeing within the tight thresholds;
        ``confident``: (H, W) bool; ``geometric``: (H, W) bool.
    """
    if ref_depth.dim() != 2:
        raise ValueError(f"ref_depth: expected (H, W), got {tuple(ref_depth.shape)}")
    S = len(src_depths)
    if not (len(src_Ks) == len(src_cam_from_worlds) == S):
        raise ValueError("filter_depth: need one K and one cam_from_world per source depth")
    ref_depth = ref_depth.float()
    H, W = ref_depth.shape
    d_ref = torch.nan_to_num(ref_depth, nan=0.0, posinf=0.0, neginf=0.0)
    confident = d_ref > 0
    if ref_conf is not None:
        if ref_conf.shape != ref_depth.shape:
            raise ValueError(
                f"ref_conf: expected {tuple(ref_depth.shape)}, got {tuple(ref_conf.shape)}"
            )
        confident = confident & (ref_conf >= config.conf_threshold)

    T_ref_inv = torch.linalg.inv(ref_cam_from_world.double())
    count = torch.zeros(H, W, dtype=torch.int64)
    count_tight = torch.zeros(H, W, dtype=torch.int64)
    depth_sum = d_ref.clone()
    tol = d_ref * config.max_rel_depth_diff  # (H, W) depth tolerance
    tight_err = config.tight_factor * config.max_reproj_error
    tight_tol = tol * config.tight_factor
    for src_depth, K_s, T_s in zip(src_depths, src_Ks, src_cam_from_worlds, strict=True):
        src_from_ref = T_s.double() @ T_ref_inv
        err, reproj_depth, _ = reproject_source(
            d_ref, ref_K.double(), src_depth, K_s.double(), src_from_ref, config.sample_mode
        )
        # invalid pixels have err = inf and fail the first test
        diff = (reproj_depth - d_ref).abs_()
        ok = (err < config.max_reproj_error).logical_and_(diff < tol)
        count += ok
        if config.tight_consistent:
            count_tight += (err < tight_err).logical_and_(diff < tight_tol)
        depth_sum += reproj_depth.masked_fill_(~ok, 0.0)
    need = min(config.min_consistent, S) if required is None else required
    need = max(1, need)  # no source: nothing is verified
    geometric = count >= need
    if config.tight_consistent:
        geometric |= count_tight >= min(config.tight_consistent, need)
    mask = confident & geometric
    depth = torch.where(mask, depth_sum / (1 + count), torch.zeros_like(d_ref))
    return {
        "mask": mask,
        "depth": depth,
        "num_consistent": count,
        "num_tight": count_tight,
        "confident": confident,
        "geometric": geometric,
    }


@dataclass
class FilteredView:
    """Result of filtering one view (what fusion needs).

    Attributes:
        index: position of the reference view.
        depth: (H, W) float32 averaged depth, 0 where not kept.
        mask: (H, W) bool.
        kept: number of kept pixels.
    """

    index: int
    depth: np.ndarray
    mask: np.ndarray
    kept: int


def filter_view(
    index: int,
    depth_views: Sequence[View],
    sources: Sequence[int],
    load_depth: Callable[[int], tuple[np.ndarray, np.ndarray | None]],
    config: FilterConfig,
    required: int | None = None,
) -> FilteredView:
    """Filter reference view ``index`` against its sources (stage helper over the depth cache).

    Args:
        index: position of the reference view in ``depth_views``.
        depth_views: views at the resolution of their depth maps (``View.resized``).
        sources: indices of the source views.
        load_depth: ``i -> (depth (H, W), confidence (H, W) or None)`` float32 arrays.
        config: thresholds.
        required: agreeing sources a pixel needs (see :func:`filter_depth`).
    """
    ref = depth_views[index]
    depth, conf = load_depth(index)
    srcs = list(sources)
    out = filter_depth(
        torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)),
        None if conf is None else torch.from_numpy(np.ascontiguousarray(conf, dtype=np.float32)),
        _as64(ref.K),
        _as64(ref.cam_from_world),
        [torch.from_numpy(np.ascontiguousarray(load_depth(j)[0], np.float32)) for j in srcs],
        [_as64(depth_views[j].K) for j in srcs],
        [_as64(depth_views[j].cam_from_world) for j in srcs],
        config,
        required,
    )
    mask = out["mask"].numpy()
    kept = int(mask.sum())
    log.debug("filtered %s: kept %d of %d pixels", ref.name, kept, mask.size)
    return FilteredView(index, out["depth"].numpy(), mask, kept)


def mask_to_rgb(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W, 3) uint8, white where kept."""
    return np.repeat((np.asarray(mask, dtype=np.uint8) * 255)[..., None], 3, axis=2)
