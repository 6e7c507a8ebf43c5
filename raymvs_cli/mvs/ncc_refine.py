"""NCC refinement of the network's depth: a normalised cross-correlation search along each ray.

The network's final depth is precise to a fraction of a coarse interval; on textured surfaces the
photos themselves pin it down further. For every reference pixel p with depth d(p), ``samples``
depths d(p) + o * interval(p) are tried, o evenly spaced in [-h(p), +h(p)] coarse intervals
(scale-free). The half-range h(p) is set in pixels: ``range_px`` over the distance one interval
moves p's projection in its most sensitive source, clamped to [``min_range``, ``half_range``]
(``range_px = 0``: h = ``half_range`` everywhere), so every pixel searches about the same stretch
of its epipolar lines in the same pixel steps, however wide its view's depth range. At each
offset the whole source image is warped into the reference through the per-pixel depths
d + o * interval, so a window follows the surface the network predicted (shifted by o) rather
than a fronto-parallel plane; the score of a source is the normalised cross-correlation (NCC,
invariant to gain and bias) of the grey-level windows of radius ``radius`` around p, and the
score of the offset the mean of the ``top`` best sources (occlusion-robust, as in COLMAP's and
Gipuma's photo-consistency). A parabola through the best offset and its two neighbours gives the
sub-sample peak.

A pixel takes the refined depth only when the peak is inside the searched range (not at its
ends), its score is at least ``min_score`` and its reference window has texture (standard
deviation >= ``min_std`` of the grey range); every other pixel keeps its depth. The geometric
consistency filter downstream then sees depths that agree across views to a fraction of a
pixel, as the photos allow.

Pure torch (CPU or GPU) on the arrays :func:`raymvs_cli.mvs.inference.predict_depth` already
holds: a function of (images, cameras, depth), like the depth stage itself.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from ..models.extensions.photo_search import (
    ncc_profile_dense,
    parabola_peak,
    source_rays,
)
from ..models.extensions.ray_ncc import grey_images

NCC_FROM = ("network", "field")
"""Where the depth stage's NCC refinement starts (``raymvs_cli.mvs.inference.predict_depth``'s
``ncc_from``): the network's final depth, or its ray field's depth (before the photo gate)."""

INTERVAL_PLANES = 48
"""The depth stage's refinement measures its ranges (``NccOptions.half_range``, ``min_range``) in
intervals of this many planes over the view's depth range, spaced as the network's coarse planes:
the planes of the weights its defaults were tuned with. With weights or settings of more planes
the search then reaches as far in depth as before."""


@dataclass(frozen=True)
class NccOptions:
    """Parameters of :func:`ncc_refine` (see the module docstring)."""

    half_range: float = 6.0
    """Search depth d +- half_range coarse intervals (with ``range_px``: at most so many)."""
    samples: int = 33
    """Depths tried per pixel (odd: the network's depth is one of them); 33 over +-32 px is a
    step of 2 px in the most sensitive source."""
    radius: int = 3
    """NCC window radius in pixels (7x7 at 3)."""
    top: int = 2
    """Mean of this many best-scoring sources per depth (occlusions lose the others)."""
    min_score: float = 0.1
    """A peak scoring lower keeps the network's depth."""
    min_std: float = 0.01
    """Reference windows flatter than this (grey levels in [0, 1]) keep the network's depth."""
    range_px: float = 32.0
    """When > 0, each pixel searches +- this many pixels of epipolar shift in its most sensitive
    source: its half-range, in coarse intervals, is ``range_px`` over the pixels one interval
    moves the projection there, clamped to [``min_range``, ``half_range``]; 0: a fixed
    +- ``half_range`` intervals everywhere."""
    min_range: float = 2.0
    """Smallest half-range (coarse intervals) with ``range_px``: the network's own error is in
    intervals, so at high resolution (many pixels per interval) the search still covers it."""

    def __post_init__(self) -> None:
        if self.samples < 3 or self.samples % 2 == 0:
            raise ValueError(f"NccOptions.samples must be odd and >= 3, got {self.samples}")
        if not self.half_range > 0:
            raise ValueError(f"NccOptions.half_range must be positive, got {self.half_range}")
        if self.radius < 1:
            raise ValueError(f"NccOptions.radius must be >= 1, got {self.radius}")
        if self.top < 1:
            raise ValueError(f"NccOptions.top must be >= 1, got {self.top}")
        if self.range_px < 0:
            raise ValueError(f"NccOptions.range_px must be >= 0, got {self.range_px}")
        if self.range_px > 0 and not 0 < self.min_range <= self.half_range:
            raise ValueError(
                f"NccOptions.min_range must be in (0, half_range], got {self.min_range}"
            )
        if not -1.0 <= self.min_score < 1.0:
            raise ValueError(f"NccOptions.min_score must be in [-1, 1), got {self.min_score}")

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def ncc_refine(
    images: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    depth: torch.Tensor,
    interval: torch.Tensor,
    options: NccOptions = NccOptions(),
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Refine the reference depth (view 0) by an NCC search along each ray.

    Args:
        images: (V, 3, H, W) float in [0, 1], reference first; all the same size.
        K: (V, 3, 3) intrinsics in pixels of these images; cam_from_world: (V, 4, 4).
        depth: (H, W) reference depth (non-finite or <= 0: left alone).
        interval: (H, W) (or broadcastable) coarse interval at each pixel, scene units.
        options: search parameters.
        mask: optional (H, W) bool, pixels to refine (default: all with a valid depth); the
            others keep their depth and score -1, and rows of the image with none are not
            searched at all (the result at the masked pixels does not depend on the mask).
    Returns:
        depth: (H, W) float32, refined where accepted, the input elsewhere.
        accepted: (H, W) bool.
        score: (H, W) float32 best aggregated NCC (-1 where nothing was comparable).
    """
    V, _, H, W = images.shape
    if V < 2:
        raise ValueError("NCC refinement needs at least one source view")
    dev = images.device
    d0 = depth.float().to(dev)
    has_depth = torch.isfinite(d0) & (d0 > 0)
    # windows warp every pixel at its own depth, masked or not: the mask picks the pixels to
    # refine, it does not change their scores
    d_safe = torch.where(has_depth, d0, torch.ones_like(d0))
    valid = has_depth if mask is None else has_depth & mask.to(dev)
    step_map = torch.broadcast_to(interval.float().to(dev), (H, W))
    step_map = torch.where(torch.isfinite(step_map), step_map, torch.zeros_like(step_map))

    grey = grey_images(images.float())
    n = options.samples
    half = torch.full((H, W), float(options.half_range), device=dev)
    if options.range_px > 0:
        # pixels one coarse interval moves the projection, in the most sensitive source
        rays, b = source_rays(K, cam_from_world, H, W, dev)
        q0 = rays * d_safe + b
        z0 = q0[:, 2:].clamp(min=1e-6)
        duv = (rays[:, :2] * z0 - q0[:, :2] * rays[:, 2:]) / z0.square()
        ppi = torch.hypot(duv[:, 0], duv[:, 1]).amax(0) * step_map
        half = (options.range_px / ppi.clamp(min=1e-6)).clamp(options.min_range, options.half_range)
    span = half * step_map  # depth change from offset -1 to 0 (or 0 to +1)
    o = options
    scores, std_r = ncc_profile_dense(
        grey, K, cam_from_world, d_safe, span, valid, n, o.radius, o.top, o.min_std
    )

    best, t, kb = (x.reshape(H, W) for x in parabola_peak(scores.reshape(n, H * W)))
    offset = t * half
    accepted = (
        valid
        & (kb > 0)
        & (kb < n - 1)
        & (best >= options.min_score)
        & (std_r >= options.min_std)
        & (step_map > 0)
    )
    out = torch.where(accepted, d_safe + offset * step_map, d0)
    best = torch.where(valid, best, torch.full_like(best, -1.0))
    return out, accepted, best
