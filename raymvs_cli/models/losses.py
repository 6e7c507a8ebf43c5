"""Multi-task losses of RayMVSNet (paper eq. 7-9) plus an end-to-end coarse depth loss.

L = w_s L_s + w_l L_l + w_sl L_sl + w_c L_coarse + w_p L_photo
- L_s: sum over the K samples of the L1 error of the normalised SDF. Ground truth, with
  x_k = (k + 1/2) / K and p = (d_gt - start) / (end - start): s_k = (x_k - p) / max_k |x_k - p|,
  positive beyond the surface.
- L_l: L1 error of the zero-crossing position l, only on rays whose GT depth lies inside the sampled
  range (p in [0, 1]); the other rays keep L_s.
- L_sl: the paper penalises, with a 0/1 indicator, the two samples around the predicted l having
  SDFs of the same sign. The indicator has no gradient, so we use the differentiable hinge
  relu(s_a * s_b), which is zero exactly when the indicator is zero and grows with the violation.
- L_coarse: the authors froze a separately trained coarse network; we train the coarse stage end to
  end with a smooth-L1 loss on the coarse depth in units of the coarse hypothesis interval.
- L_photo (with ``photo_search``, models/photo_search.py): a robust error of the gated depth,
  log(1 + |d - d_gt| / (c i)), i the coarse interval, c = ``photo_scale``, which teaches the
  gate when to take the photometric depth. Its gradient falls off as 1 / error, so rays where
  one of the two depths is precise dominate (an L1 loss weighs the rays where both are far off
  as much and learned to average the two, which is precise nowhere).
Rays / pixels without GT depth (gt <= 0) are masked out everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..core.settings import Settings
from .ray_field import normalized_positions


@dataclass(frozen=True)
class LossWeights(Settings):
    """Weights of the loss terms (paper: w_s, w_l, w_sl = 0.1, 0.8, 0.1)."""

    sdf: float = 0.1
    """w_s: normalised-SDF L1, summed over the K samples."""
    position: float = 0.8
    """w_l: zero-crossing position L1."""
    relational: float = 0.1
    """w_sl: sign-consistency hinge around the predicted zero crossing."""
    coarse: float = 0.2
    """Weight of the coarse depth loss (smooth L1 in coarse intervals); not in the paper."""
    photo: float = 1.0
    """Weight of the gated depth's robust error (``photo_search`` only)."""
    photo_scale: float = 0.1
    """c of L_photo, in coarse intervals (0.1: about 1.4 mm on the benchmark scenes)."""


def gt_position(gt_depth: torch.Tensor, start: torch.Tensor, end: torch.Tensor) -> torch.Tensor:
    """GT zero-crossing position p = (d_gt - start) / (end - start) on each ray (...,)."""
    return (gt_depth - start) / (end - start).clamp(min=1e-12)


def sdf_ground_truth(
    gt_depth: torch.Tensor, start: torch.Tensor, end: torch.Tensor, K: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised GT SDF of the K samples and the GT position.

    Args: gt_depth, start, end: (...,). Returns s_gt (..., K) in [-1, 1] and p (...,).
    """
    p = gt_position(gt_depth, start, end)
    x = normalized_positions(K, p).reshape((1,) * p.dim() + (K,))
    s = x - p.unsqueeze(-1)
    s = s / s.abs().amax(-1, keepdim=True).clamp(min=1e-6)
    return s, p


def raymvsnet_loss(
    out: dict[str, torch.Tensor],
    gt_ray_depth: torch.Tensor,
    gt_coarse_depth: torch.Tensor,
    coarse_interval: torch.Tensor,
    weights: LossWeights | None = None,
) -> dict[str, torch.Tensor]:
    """Loss terms for a batch.

    Args:
        out: model output evaluated on rays (``rays=`` given): "l", "ray_start", "ray_end",
            optional "sdf" (B, R, K: absent without the SDF head, then the SDF terms are 0);
            with "depth_field" (photo_search) also "depth" and "interval" (B, R);
            and "coarse_depth" (B, h, w).
        gt_ray_depth: (B, R) GT depth of the rays (0 = none).
        gt_coarse_depth: (B, h, w) GT depth at the 1/4-resolution pixel centres (0 = none).
        coarse_interval: (B,) or (B, h, w) hypothesis interval for the coarse loss.
    Returns: dict with "total" and each term ("sdf", "position", "relational", "coarse",
    "photo").
    """
    w = weights or LossWeights()
    zero = out["l"].new_zeros(())
    valid = gt_ray_depth > 0
    start, end = out["ray_start"], out["ray_end"]
    l = out["l"]
    terms: dict[str, torch.Tensor] = {}
    sdf = out.get("sdf")
    p = gt_position(gt_ray_depth, start, end)
    in_range = valid & (p >= 0) & (p <= 1)
    n_valid = valid.sum().clamp(min=1)
    if sdf is not None:  # K, the samples per ray, is the SDF head's output width
        K = sdf.shape[-1]
        s_gt, _ = sdf_ground_truth(gt_ray_depth, start, end, K)
        terms["sdf"] = ((sdf - s_gt).abs().sum(-1) * valid).sum() / n_valid
        idx = (l.detach() * K - 0.5).floor().long().clamp(0, K - 2)
        s_a = sdf.gather(-1, idx.unsqueeze(-1)).squeeze(-1)
        s_b = sdf.gather(-1, (idx + 1).unsqueeze(-1)).squeeze(-1)
        terms["relational"] = (F.relu(s_a * s_b) * valid).sum() / n_valid
    else:
        terms["sdf"] = zero
        terms["relational"] = zero
    terms["position"] = ((l - p.clamp(0, 1)).abs() * in_range).sum() / in_range.sum().clamp(min=1)
    cvalid = gt_coarse_depth > 0
    interval = coarse_interval
    if interval.dim() == 1:
        interval = interval.reshape(-1, 1, 1)
    err = (out["coarse_depth"] - gt_coarse_depth) / interval
    terms["coarse"] = (
        F.smooth_l1_loss(err, torch.zeros_like(err), reduction="none") * cvalid
    ).sum()
    terms["coarse"] = terms["coarse"] / cvalid.sum().clamp(min=1)
    terms["photo"] = zero
    if "depth_field" in out:  # the gated depth of photo_search
        scale = w.photo_scale * out["interval"].clamp(min=1e-12)
        err_p = torch.log1p((out["depth"] - gt_ray_depth).abs() / scale)
        terms["photo"] = (err_p * valid).sum() / n_valid
    terms["total"] = (
        w.sdf * terms["sdf"]
        + w.position * terms["position"]
        + w.relational * terms["relational"]
        + w.coarse * terms["coarse"]
        + w.photo * terms["photo"]
    )
    terms["in_range"] = in_range.float().sum() / n_valid
    return terms
