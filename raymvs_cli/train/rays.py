"""Which reference rays the ray stage sees during training and validation, and where they start.

- Training: :func:`select_rays` draws ``rays_per_sample`` pixels with GT per sample, biased
  towards depth edges and towards pixels whose coarse depth is off by more than 2 intervals;
  :func:`teacher_centers` then centres a fraction of them on the GT depth instead of the coarse
  depth (a curriculum for the ray stage).
- Validation: :func:`validation_rays`, the same fixed random subset of pixels every time (so the
  per-pixel metrics are unbiased and comparable between epochs).

All random draws go through the caller's ``torch.Generator`` in a fixed order, so a resumed run
draws exactly the rays the uninterrupted one would have.
"""

from __future__ import annotations

import math

import torch

from ..core.geometry import pixel_grid
from ..models.config import ModelConfig
from ..models.cost_volume import hypothesis_interval

VALIDATION_SEED = 12345
"""Seed of the validation rays' permutation (the same rays for every epoch and run)."""


def pixel_rays(batch: int, height: int, width: int, device: torch.device) -> torch.Tensor:
    """Every pixel centre in row-major order, (B, H*W, 2) as (u, v) (flat index = v * W + u)."""
    uv = pixel_grid(height, width, device, torch.float32)
    return uv.reshape(1, -1, 2).expand(batch, -1, -1)


def ray_pixels(idx: torch.Tensor, width: int) -> torch.Tensor:
    """Flat pixel indices (B, R) -> their (u, v) pixel centres (B, R, 2), float32."""
    return torch.stack([idx % width, idx // width], -1).float()


def select_rays(
    gt: torch.Tensor,
    edges: torch.Tensor,
    coarse_full: torch.Tensor | None,
    interval: torch.Tensor,
    count: int,
    generator: torch.Generator,
    edge_weight: float = 4.0,
    hard_weight: float = 4.0,
) -> torch.Tensor:
    """Pick ``count`` flat pixel indices per sample among pixels with GT, biased to depth edges
    and to pixels whose coarse depth is more than 2 intervals off.

    Args: gt, edges (B, H, W); coarse_full (B, H, W) or None; interval (B,); generator: a
        CPU generator (the draw happens on the CPU, so a run gives the same rays on a GPU).
    Returns (B, count) on the device of ``gt``.
    """
    B = gt.shape[0]
    valid = (gt > 0).reshape(B, -1).float()
    w = 1.0 + edge_weight * edges.reshape(B, -1).float()
    if coarse_full is not None:
        hard = (coarse_full - gt).abs() > 2 * interval.reshape(B, 1, 1)
        w = w + hard_weight * hard.reshape(B, -1).float()
    w = w * valid
    # samples without any GT: uniform (their rays are masked in the loss anyway)
    empty = w.sum(1) <= 0
    w[empty] = 1.0
    n = w.shape[1]
    replace_ = count > int(valid.sum(1).min().item())
    # drawn on the generator's device (the CPU): the same rays on any training device
    picked = torch.multinomial(
        w.to(generator.device),
        min(count, n) if not replace_ else count,
        replace_,
        generator=generator,
    )
    return picked.to(w.device)


def validation_rays(
    batch: int, height: int, width: int, count: int, device: torch.device
) -> torch.Tensor:
    """The fixed validation subset: per sample the first ``count`` pixels of a permutation from
    a generator seeded with :data:`VALIDATION_SEED` (drawn afresh per call, so every call gives
    the same rays). Returns flat indices (B, min(count, H*W))."""
    g = torch.Generator().manual_seed(VALIDATION_SEED)
    idx = [torch.randperm(height * width, generator=g)[:count] for _ in range(batch)]
    return torch.stack(idx).to(device)


def teacher_centers(
    gt_rays: torch.Tensor,
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    model_cfg: ModelConfig,
    fraction: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """Per-ray sample centres for the ray stage: on a ``fraction`` of the rays with GT, the GT
    depth offset uniformly within +-0.9 delta (the sampled half range); NaN elsewhere (the ray
    stage then centres on the noisy coarse depth).

    Args: gt_rays (B, R) GT depth (0 = none); depth_min, depth_max (B,). Returns (B, R).
    Draws two (B, R) uniform tensors from ``generator`` (offset, then pick), on the CPU.
    """
    dev = gt_rays.device
    iv = hypothesis_interval(
        gt_rays.clamp(min=1e-6),
        depth_min,
        depth_max,
        model_cfg.num_depth,
        model_cfg.depth_spacing,
    )
    half = model_cfg.sample_half_range * iv
    offset = (torch.rand(gt_rays.shape, generator=generator) * 2 - 1).to(dev)
    center = gt_rays + 0.9 * half * offset
    pick = torch.rand(gt_rays.shape, generator=generator).to(dev)
    pick = (pick < fraction) & (gt_rays > 0)
    return torch.where(pick, center, torch.full_like(center, math.nan))
