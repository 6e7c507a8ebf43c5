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

Pure torch (CPU or GPU) on the arrays :func:`raymvs_cli.inference.predict_depth` already
holds: a function of (images, cameras, depth), like the depth stage itself.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F

from .geometry import pixel_grid, relative_projection
from .models.ray_ncc import grey_images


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


BAND_ROWS = 64
"""Rows of the reference image scored at a time: one band's warps and window sums (about 3 MB at
640 px wide with 4 sources) stay in the CPU's cache, which makes the search ~2x faster than
whole-image passes. Each band is cropped to the columns of its pixels to refine (plus the
windows' radius); bands with none are skipped."""


def _box(x: torch.Tensor, radius: int, inv_count: torch.Tensor) -> torch.Tensor:
    """Mean over the (2r+1)^2 window of (..., H, W), borders averaged over the pixels inside
    (``inv_count``: (H, W) 1 / pixels inside each window, :func:`_window_count`). Separable sums
    of shifted slices, added in a fixed order: exact to float32 rounding, the same on a band of
    rows as on the whole image for the band's inner rows, and on the CPU faster than avg_pool2d
    without padded pixels."""
    H, W = x.shape[-2:]
    k = 2 * radius + 1
    p = F.pad(x, (radius, radius, radius, radius))
    rows = p[..., :W] + p[..., 1 : W + 1]
    for i in range(2, k):
        rows += p[..., i : i + W]
    out = rows[..., :H, :] + rows[..., 1 : H + 1, :]
    for i in range(2, k):
        out += rows[..., i : i + H, :]
    return out.mul_(inv_count)


def _mean_of_best(x: torch.Tensor, top: int) -> torch.Tensor:
    """Mean of the ``top`` largest of (S, ...) over dim 0 (the same numbers as ``topk``; for the
    default top 2 a running max / second max, several times faster than ``topk`` over a short
    first axis)."""
    S = x.shape[0]
    if top >= S:
        return x.mean(0)
    if top != 2:
        return x.topk(top, 0).values.mean(0)
    first, second = torch.maximum(x[0], x[1]), torch.minimum(x[0], x[1])
    for j in range(2, S):
        second = torch.maximum(second, torch.minimum(first, x[j]))
        first = torch.maximum(first, x[j])
    return (first + second) * 0.5


def _window_count(H: int, W: int, radius: int, device: torch.device) -> torch.Tensor:
    """(H, W) number of image pixels in each pixel's (2r+1)^2 window."""
    ys = torch.arange(H, device=device)
    xs = torch.arange(W, device=device)
    ny = (ys + radius).clamp(max=H - 1) - (ys - radius).clamp(min=0) + 1
    nx = (xs + radius).clamp(max=W - 1) - (xs - radius).clamp(min=0) + 1
    return (ny[:, None] * nx[None, :]).float()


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
    ref, src = grey[:1], grey[1:]  # (1, 1, H, W), (S, 1, H, W)
    S = src.shape[0]
    r = options.radius
    inv_count = _window_count(H, W, r, dev).reciprocal()
    mean_r = _box(ref, r, inv_count)[0, 0]
    std_r = (_box(ref * ref, r, inv_count)[0, 0] - mean_r.square()).clamp(min=0).sqrt()

    # source pixel ~ A [u, v, 1] d + b, composed in float64
    Kd, Td = K.double().to(dev), cam_from_world.double().to(dev)
    A, b = relative_projection(Kd[:1].expand(S, 3, 3), Td[:1].expand(S, 4, 4), Kd[1:], Td[1:])
    A, b = A.float(), b.float().view(S, 3, 1, 1)
    uv = pixel_grid(H, W, dev).permute(2, 0, 1)  # (2, H, W)
    pix = torch.cat([uv, torch.ones_like(uv[:1])])  # (3, H, W)
    rays = (A @ pix.reshape(3, H * W)).reshape(S, 3, H, W)
    scale = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)], device=dev)

    n = options.samples
    half = torch.full((H, W), float(options.half_range), device=dev)
    if options.range_px > 0:
        # pixels one coarse interval moves the projection, in the most sensitive source
        q0 = rays * d_safe + b
        z0 = q0[:, 2:].clamp(min=1e-6)
        duv = (rays[:, :2] * z0 - q0[:, :2] * rays[:, 2:]) / z0.square()
        ppi = torch.hypot(duv[:, 0], duv[:, 1]).amax(0) * step_map
        half = (options.range_px / ppi.clamp(min=1e-6)).clamp(options.min_range, options.half_range)
    offsets = torch.linspace(-1.0, 1.0, n, device=dev).tolist()
    span = half * step_map  # depth change from offset -1 to 0 (or 0 to +1)
    top = min(options.top, S)
    min_var = 0.25 * options.min_std**2

    scores = torch.full((n, H, W), -1.0, device=dev)
    band = BAND_ROWS if dev.type == "cpu" else H  # a GPU wants few, large kernels
    for y0 in range(0, H, band):
        y1 = min(H, y0 + band)
        cols = valid[y0:y1].any(0).nonzero()
        if len(cols) == 0:
            continue
        # the band's rows and the columns of its pixels to refine, with the windows' halo
        x0, x1 = int(cols[0]), int(cols[-1]) + 1
        ya, yb, xa, xb = max(0, y0 - r), min(H, y1 + r), max(0, x0 - r), min(W, x1 + r)
        inner = (slice(y0 - ya, y1 - ya), slice(x0 - xa, x1 - xa))
        box_ref, box_rays = ref[..., ya:yb, xa:xb], rays[..., ya:yb, xa:xb]
        box_inv = inv_count[ya:yb, xa:xb]
        box_d, box_span = d_safe[ya:yb, xa:xb], span[ya:yb, xa:xb]
        mr, sr = mean_r[y0:y1, x0:x1], std_r[y0:y1, x0:x1]
        for k, t in enumerate(offsets):
            # every pixel warped at its own depth d + t * span: the windows follow the surface
            # the network predicted
            q = box_rays * (box_d + t * box_span) + b  # (S, 3, h, w)
            z = q[:, 2]
            grid = (q[:, :2] / z.clamp(min=1e-6).unsqueeze(1)).permute(0, 2, 3, 1) * scale - 1
            warped = F.grid_sample(
                src, grid, mode="bilinear", padding_mode="zeros", align_corners=True
            )
            g = grid[:, inner[0], inner[1]]
            inside = (
                (g[..., 0].abs() <= 1) & (g[..., 1].abs() <= 1) & (z[:, inner[0], inner[1]] > 0)
            )
            stats = _box(torch.cat([warped, warped.square(), warped * box_ref], 1), r, box_inv)
            stats = stats[:, :, inner[0], inner[1]]
            mean_w = stats[:, 0]
            var_w = (stats[:, 1] - mean_w.square()).clamp(min=0)
            cov = stats[:, 2] - mean_w * mr
            ncc = cov / (sr * var_w.sqrt()).clamp(min=1e-6)
            ncc = torch.where(inside & (var_w > min_var), ncc, -1.0)
            scores[k, y0:y1, x0:x1] = _mean_of_best(ncc, top)

    best, kb = scores.max(0)
    kc = kb.clamp(1, n - 2)
    c0 = scores.gather(0, (kc - 1)[None])[0]
    c1 = scores.gather(0, kc[None])[0]
    c2 = scores.gather(0, (kc + 1)[None])[0]
    curvature = c0 - 2 * c1 + c2
    frac = torch.where(
        curvature < -1e-6, 0.5 * (c0 - c2) / curvature.clamp(max=-1e-6), torch.zeros_like(c1)
    ).clamp(-0.5, 0.5)
    offset = (-1.0 + (kc.float() + frac) * (2.0 / (n - 1))) * half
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
