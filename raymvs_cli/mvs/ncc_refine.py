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

import torch

from ..config import INTERVAL_PLANES, NccOptions  # noqa: F401 (the search's parameters)
from ..models.extensions.photo_search import (
    ncc_profile_dense,
    parabola_peak,
    source_rays,
)
from ..models.extensions.ray_ncc import grey_images


def _search_inputs(
    depth: torch.Tensor, interval: torch.Tensor, H: int, W: int, dev: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The depth as float32 on ``dev``, where it is valid (finite, > 0), the depth with 1 where
    it is not (so that every window can be warped), and the (H, W) interval map (0 where not
    finite)."""
    d0 = depth.float().to(dev)
    has_depth = torch.isfinite(d0) & (d0 > 0)
    d_safe = torch.where(has_depth, d0, torch.ones_like(d0))
    step_map = torch.broadcast_to(interval.float().to(dev), (H, W))
    step_map = torch.where(torch.isfinite(step_map), step_map, torch.zeros_like(step_map))
    return d0, has_depth, d_safe, step_map


def search_half_range(
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    depth: torch.Tensor,
    interval: torch.Tensor,
    options: NccOptions,
) -> torch.Tensor:
    """h(p) of the module docstring, (H, W) in coarse intervals: ``range_px`` over the pixels
    one interval moves p's projection in its most sensitive source, clamped to [``min_range``,
    ``half_range``]; ``half_range`` everywhere when ``range_px`` is 0. ``depth`` (H, W) finite
    and positive; ``interval`` (H, W)."""
    H, W = depth.shape
    dev = depth.device
    half = torch.full((H, W), float(options.half_range), device=dev)
    if options.range_px <= 0:
        return half
    rays, b = source_rays(K, cam_from_world, H, W, dev)
    q0 = rays * depth + b
    z0 = q0[:, 2:].clamp(min=1e-6)
    duv = (rays[:, :2] * z0 - q0[:, :2] * rays[:, 2:]) / z0.square()
    ppi = torch.hypot(duv[:, 0], duv[:, 1]).amax(0) * interval
    return (options.range_px / ppi.clamp(min=1e-6)).clamp(options.min_range, options.half_range)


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
    d0, has_depth, d_safe, step_map = _search_inputs(depth, interval, H, W, dev)
    # windows warp every pixel at its own depth, masked or not: the mask picks the pixels to
    # refine, it does not change their scores
    valid = has_depth if mask is None else has_depth & mask.to(dev)

    grey = grey_images(images.float())
    n = options.samples
    half = search_half_range(K, cam_from_world, d_safe, step_map, options)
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


def ncc_profile_at(
    images: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    depth: torch.Tensor,
    interval: torch.Tensor,
    pixel: tuple[int, int],
    options: NccOptions = NccOptions(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """The search of :func:`ncc_refine` at one pixel (u, v), for plots: the depths tried
    (``samples``,) and their aggregated NCC (-1 where nothing was comparable or the reference
    window is flat). Arguments as :func:`ncc_refine`; ``depth`` must be valid at the pixel."""
    V, _, H, W = images.shape
    u, v = pixel
    dev = images.device
    _, _, d_safe, step_map = _search_inputs(depth, interval, H, W, dev)
    half = search_half_range(K, cam_from_world, d_safe, step_map, options)
    valid = torch.zeros(H, W, dtype=torch.bool, device=dev)
    valid[v, u] = True
    o = options
    scores, _ = ncc_profile_dense(
        grey_images(images.float()), K, cam_from_world, d_safe, half * step_map, valid,
        o.samples, o.radius, o.top, o.min_std,
    )  # fmt: skip
    t = torch.linspace(-1.0, 1.0, o.samples, device=dev)
    return d_safe[v, u] + t * half[v, u] * step_map[v, u], scores[:, v, u]
