"""Depth-map filtering: photometric + geometric consistency (MVSNet, Yao et al. 2018, Sec. 4.2).

Steps for one reference view with depth ``d_ref`` (H, W):

1. Photometric: keep pixels whose network confidence >= ``conf_threshold``.
2. Geometric, per source s (all pixels at once):
   a. lift each reference pixel p at d_ref(p) to 3D and project it into s -> q, z_s;
   b. read the source depth d_s(q) (bilinear or nearest);
   c. lift q at d_s(q) back to 3D and project it into the reference -> p', depth d'(p);
   d. s agrees with p when |p' - p| < ``max_reproj_error`` px and
      |d'(p) - d_ref(p)| / d_ref(p) < ``max_rel_depth_diff``.
3. Keep p when it passes 1 and at least ``min(min_consistent, S)`` sources agree.
4. Averaged depth: the mean of d_ref(p) and the d'(p) of the agreeing sources.

The math works in the reference camera frame (relative transforms composed in float64, points
in float32), so large world coordinates lose no precision. Source depth maps may have other
sizes than the reference. Pure torch: :func:`filter_depth`; stage helper over the depth cache: :func:`filter_view`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from . import geometry
from .config import FilterConfig
from .types import View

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
    dtype = ref_depth.dtype
    eye = torch.eye(4, dtype=dtype)[None]
    K_r = ref_K.to(dtype)[None]
    K_s = src_K.to(dtype)[None]
    T = src_from_ref.to(dtype)[None]
    ref_from_src = torch.linalg.inv(src_from_ref.double()).to(dtype)[None]

    d_ref = torch.nan_to_num(ref_depth, nan=0.0, posinf=0.0, neginf=0.0)
    ref_valid = d_ref > 0
    # 2a: reference camera frame plays the role of "world"
    pts_ref = geometry.unproject_depth(d_ref[None], K_r, eye)  # (1, H, W, 3)
    uv_s, z_s = geometry.project_points(pts_ref, K_s, T)  # (1, H, W, 2), (1, H, W)
    # 2b: source depth (and its validity, to reject interpolation with invalid neighbours)
    d_src = torch.nan_to_num(src_depth.to(dtype), nan=0.0, posinf=0.0, neginf=0.0)
    src_valid = (d_src > 0).to(dtype)
    stacked = torch.stack([d_src, src_valid])[None]  # (1, 2, Hs, Ws)
    sampled = geometry.sample_image(stacked, uv_s, mode=sample_mode)[0]  # (2, H, W)
    d_s, v_s = sampled[0], sampled[1]
    valid = (
        ref_valid
        & (z_s[0] > geometry.EPS)
        & geometry.in_image(uv_s[0], Hs, Ws)
        & (v_s > 0.999)
        & (d_s > 0)
    )
    # 2c: lift q at d_s(q) in the source camera and project back into the reference
    uv1 = torch.cat([uv_s[0], torch.ones_like(uv_s[0][..., :1])], dim=-1)  # (H, W, 3)
    cam_s = (uv1 @ torch.linalg.inv(K_s[0]).T) * d_s[..., None]  # (H, W, 3)
    uv_back, z_back = geometry.project_points(cam_s[None], K_r, ref_from_src)
    grid = geometry.pixel_grid(H, W, ref_depth.device, dtype)
    err = torch.linalg.norm(uv_back[0] - grid, dim=-1)
    valid = valid & (z_back[0] > geometry.EPS)
    err = torch.where(valid, err, torch.full_like(err, float("inf")))
    reproj_depth = torch.where(valid, z_back[0], torch.zeros_like(err))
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
) -> dict[str, torch.Tensor]:
    """Photometric + geometric filter of one reference depth map (module steps 1-4).

    Args:
        ref_depth: (H, W) reference depth.
        ref_conf: (H, W) confidence in [0, 1], or None to skip the photometric test.
        ref_K: (3, 3); ref_cam_from_world: (4, 4).
        src_depths: S tensors (Hs, Ws), one per source (sizes may differ).
        src_Ks: S tensors (3, 3); src_cam_from_worlds: S tensors (4, 4).
        config: thresholds.
    Returns:
        dict with
        ``mask``: (H, W) bool, pixels kept;
        ``depth``: (H, W) averaged depth where kept, 0 elsewhere;
        ``num_consistent``: (H, W) int64, agreeing sources per pixel;
        ``photometric``: (H, W) bool; ``geometric``: (H, W) bool.
    """
    if ref_depth.dim() != 2:
        raise ValueError(f"ref_depth: expected (H, W), got {tuple(ref_depth.shape)}")
    S = len(src_depths)
    if not (len(src_Ks) == len(src_cam_from_worlds) == S):
        raise ValueError("filter_depth: need one K and one cam_from_world per source depth")
    ref_depth = ref_depth.float()
    H, W = ref_depth.shape
    d_ref = torch.nan_to_num(ref_depth, nan=0.0, posinf=0.0, neginf=0.0)
    photometric = d_ref > 0
    if ref_conf is not None:
        if ref_conf.shape != ref_depth.shape:
            raise ValueError(
                f"ref_conf: expected {tuple(ref_depth.shape)}, got {tuple(ref_conf.shape)}"
            )
        photometric = photometric & (ref_conf >= config.conf_threshold)

    T_ref_inv = torch.linalg.inv(ref_cam_from_world.double())
    count = torch.zeros(H, W, dtype=torch.int64)
    depth_sum = d_ref.clone()
    for src_depth, K_s, T_s in zip(src_depths, src_Ks, src_cam_from_worlds, strict=True):
        src_from_ref = T_s.double() @ T_ref_inv
        err, reproj_depth, valid = reproject_source(
            d_ref, ref_K.double(), src_depth, K_s.double(), src_from_ref, config.sample_mode
        )
        rel = (reproj_depth - d_ref).abs() / d_ref.clamp(min=1e-12)
        ok = valid & (err < config.max_reproj_error) & (rel < config.max_rel_depth_diff)
        count += ok
        depth_sum += torch.where(ok, reproj_depth, torch.zeros_like(reproj_depth))
    need = min(config.min_consistent, S)
    geometric = count >= need
    mask = photometric & geometric
    depth = torch.where(mask, depth_sum / (1 + count), torch.zeros_like(d_ref))
    return {
        "mask": mask,
        "depth": depth,
        "num_consistent": count,
        "photometric": photometric,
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
) -> FilteredView:
    """Filter reference view ``index`` against its sources (stage helper over the depth cache).

    Args:
        index: position of the reference view in ``depth_views``.
        depth_views: views at the resolution of their depth maps (``View.resized``).
        sources: indices of the source views.
        load_depth: ``i -> (depth (H, W), confidence (H, W) or None)`` float32 arrays.
        config: thresholds.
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
    )
    mask = out["mask"].numpy()
    kept = int(mask.sum())
    log.debug("filtered %s: kept %d of %d pixels", ref.name, kept, mask.size)
    return FilteredView(index, out["depth"].numpy(), mask, kept)


def mask_to_rgb(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W, 3) uint8, white where kept."""
    return np.repeat((np.asarray(mask, dtype=np.uint8) * 255)[..., None], 3, axis=2)
