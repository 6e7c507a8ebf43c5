"""Photometric search along each ray, and the learned gate that uses it (not in the paper).

RayMVSNet's ray stage learns where the surface crosses each ray from features; the photos
themselves often say it more precisely. With ``ModelConfig.photo_search`` the network's depth is
one step that holds both:

1. **NCC profile** (parameter-free, the same on any domain). For each reference pixel p with the
   (upsampled) coarse depth d(p) and coarse interval i(p), ``n`` depths d(p) + t h i(p) are tried,
   t evenly spaced in [-1, 1], h = ``photo_half_range`` intervals. At each t every pixel q of p's
   (2r+1)^2 window is lifted to its own depth d(q) + t h i(q), so the window follows the coarse
   surface (shifted by t) instead of a fronto-parallel plane, and projected into each source; the
   score of a source is the normalised cross-correlation (NCC, invariant to gain and bias) of the
   grey levels of the reference window and the source pixels there; the score at t is the mean of
   the ``top`` best sources (occlusion-robust). A source that does not see p, or a flat window,
   scores -1.
2. **Summary** (:func:`profile_summary`): the best t with a parabola through its neighbours gives
   the photometric depth d_ncc; the peak score, how much it stands out from the rest of the
   profile, the profile's mean and curvature, whether the peak sits at an end of the search, and
   the reference window's texture say how far to believe it.
3. **Gate** (:class:`PhotoGate`): g = sigmoid(MLP([c_K, summary, (d_ncc - d_field) / (h i)])),
   with c_K the ray feature of the LSTM (eq. 4); the depth is d_field + g (d_ncc - d_field), d_field
   the ray field's own depth (eq. 6). The network thus learns when the photos are to be trusted
   (texture, a distinct peak, agreement with the learned field) and when its features are.

Two implementations of step 1 compute the same numbers: :func:`ncc_profile_rays` for a few
rays (training, any batch), and :func:`ncc_profile_dense` for every pixel of an image, which
warps whole source images per t and sums windows with separable box filters, in bands of rows
that stay in the CPU cache (inference; also the NCC refinement of raymvs_cli/mvs/ncc_refine.py);
on the CPU that loop runs in C where it can be compiled (:mod:`raymvs_cli.native`), in PyTorch
otherwise.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ...core.geometry import pixel_grid, relative_projection
from ...native import kernels as native
from ..cost_volume import hypothesis_interval, sample_map
from ..ray_field import mlp

BAND_ROWS = 64
"""Rows of the reference image scored at a time by :func:`ncc_profile_dense`: one band's warps
and window sums (about 3 MB at 640 px wide with 4 sources) stay in the CPU's cache, which makes
the search ~2x faster than whole-image passes. Each band is cropped to the columns of its pixels
to score (plus the windows' radius); bands with none are skipped."""

SUMMARY_FEATURES = 7
"""Channels of :func:`profile_summary`'s features."""


def _box(x: torch.Tensor, radius: int, inv_count: torch.Tensor) -> torch.Tensor:
    """Mean over the (2r+1)^2 window of (..., H, W), borders averaged over the pixels inside
    (``inv_count``: (H, W) 1 / pixels inside each window, :func:`_window_count`). Separable sums
    of shifted slices, added in a fixed order: exact to float32 rounding, the same on a band of
    rows as on the whole image for the band's inner rows, and on the CPU faster than avg_pool2d
    without padded pixels."""
    H, W = x.shape[-2:]
    p = F.pad(x, (radius, radius, radius, radius))
    return _window_sums(p, radius, slice(0, H), slice(0, W)).mul_(inv_count)


def _window_sums(
    p: torch.Tensor,
    radius: int,
    rows: slice,
    cols: slice,
    buffers: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Sums over the (2r+1)^2 windows of the pixels ``rows`` x ``cols`` of an image given
    zero-padded by r on every side (``p``: (..., H + 2r, W + 2r)): the separable sums of
    :func:`_box`, the vertical pass only over the rows asked for. ``buffers``: optional
    tensors of the horizontal pass's and the result's shapes to write into (a loop over many
    images of one size then allocates nothing)."""
    k = 2 * radius + 1
    x0, x1 = cols.start, cols.stop
    y0, y1 = rows.start, rows.stop
    h = y1 - y0
    sums_out, out_out = buffers if buffers is not None else (None, None)
    band = p[..., y0 : y1 + 2 * radius, :]
    sums = torch.add(band[..., x0:x1], band[..., x0 + 1 : x1 + 1], out=sums_out)
    for i in range(2, k):
        sums += band[..., x0 + i : x1 + i]
    out = torch.add(sums[..., :h, :], sums[..., 1 : h + 1, :], out=out_out)
    for i in range(2, k):
        out += sums[..., i : i + h, :]
    return out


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


def source_rays(
    K: torch.Tensor, cam_from_world: torch.Tensor, H: int, W: int, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each reference pixel lands in each source: source pixel ~ rays * d + b at depth d
    (homogeneous), rays (S, 3, H, W), b (S, 3, 1, 1); composed in float64, returned float32.
    K (V, 3, 3), cam_from_world (V, 4, 4), reference first."""
    S = K.shape[0] - 1
    Kd, Td = K.double().to(device), cam_from_world.double().to(device)
    A, b = relative_projection(Kd[:1].expand(S, 3, 3), Td[:1].expand(S, 4, 4), Kd[1:], Td[1:])
    A, b = A.float(), b.float().view(S, 3, 1, 1)
    uv = pixel_grid(H, W, device).permute(2, 0, 1)  # (2, H, W)
    pix = torch.cat([uv, torch.ones_like(uv[:1])])  # (3, H, W)
    return (A @ pix.reshape(3, H * W)).reshape(S, 3, H, W), b


def ncc_profile_dense(
    grey: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    depth: torch.Tensor,
    span: torch.Tensor,
    valid: torch.Tensor,
    samples: int,
    radius: int,
    top: int,
    min_std: float,
    scores_out: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """NCC profile of every pixel of the reference image (step 1 of the module docstring).

    Args:
        grey: (V, 1, H, W) grey images in [0, 1], reference first.
        K: (V, 3, 3) in their pixels; cam_from_world: (V, 4, 4).
        depth: (H, W) finite positive centre depth of each pixel (its windows' surface).
        span: (H, W) depth change from t = 0 to t = 1 at each pixel (h times its interval).
        valid: (H, W) bool, the pixels to score (the others score -1; the scores of the valid
            ones do not depend on it).
        samples: n, the depths tried; radius, top, min_std: window radius, sources averaged,
            flattest reference window scored.
        scores_out: optional (n, H, W) contiguous float32 tensor to write the scores into.
    Returns: scores (n, H, W) float32 at t = linspace(-1, 1, n), and the reference windows'
    standard deviation (H, W) (:func:`mask_flat` sets the flat windows' scores to -1).
    """
    V, _, H, W = grey.shape
    dev = grey.device
    ref, src = grey[:1].float(), grey[1:].float()  # (1, 1, H, W), (S, 1, H, W)
    S = V - 1
    r = radius
    inv_count = _window_count(H, W, r, dev).reciprocal()
    mean_r = _box(ref, r, inv_count)[0, 0]
    std_r = (_box(ref * ref, r, inv_count)[0, 0] - mean_r.square()).clamp(min=0).sqrt()

    rays, b = source_rays(K, cam_from_world, H, W, dev)
    # grid_sample's coordinates folded into the projection: x_grid = x_q / z_q - 1
    to_grid = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1), 1.0], device=dev)
    rays, b = rays * to_grid.view(1, 3, 1, 1), b * to_grid.view(1, 3, 1, 1)
    depth, span = depth.float(), span.float()

    offsets = torch.linspace(-1.0, 1.0, samples, device=dev)
    top = min(top, S)
    min_var = 0.25 * min_std**2
    if scores_out is None:
        scores = torch.full((samples, H, W), -1.0, device=dev)
    else:
        scores = scores_out.fill_(-1.0)
    lib = native.library(dev)
    if lib is not None:  # the same loop in C (native.py)
        native.ncc_profile(
            lib, scores, ref[0, 0], src[:, 0], rays, b.reshape(S, 3), depth, span, valid,
            inv_count, mean_r, std_r, offsets, r, top, min_var, BAND_ROWS,
        )  # fmt: skip
    else:
        _profile_in_cropped_bands(
            scores, src, ref, rays, b, depth, span, valid, inv_count, mean_r, std_r,
            offsets, r, top, min_var,
        )  # fmt: skip
    scores.masked_fill_(~valid.unsqueeze(0), -1.0)
    return scores, std_r


def _profile_in_cropped_bands(
    scores,
    src,
    ref,
    rays,
    b,
    depth,
    span,
    valid,
    inv_count,
    mean_r,
    std_r,
    offsets,
    r,
    top,
    min_var,
) -> None:
    """:func:`ncc_profile_dense`'s band loop in eager PyTorch: each band cropped to the columns
    of its pixels to score, every depth offset's arithmetic into buffers allocated once per band
    (the numbers of ``kernels/ncc_search.c``, to float rounding)."""
    S = src.shape[0]
    H, W = depth.shape
    dev = depth.device
    band = BAND_ROWS if dev.type == "cpu" else H  # a GPU wants few, large kernels
    for y0 in range(0, H, band):
        y1 = min(H, y0 + band)
        cols = valid[y0:y1].any(0).nonzero()
        if len(cols) == 0:
            continue
        # the band's rows and the columns of its pixels to score, with the windows' halo
        x0, x1 = int(cols[0]), int(cols[-1]) + 1
        ya, yb, xa, xb = max(0, y0 - r), min(H, y1 + r), max(0, x0 - r), min(W, x1 + r)
        iy, ix = slice(y0 - ya, y1 - ya), slice(x0 - xa, x1 - xa)  # the inner pixels
        h, w = yb - ya, xb - xa
        # projections at depth d + t * span: q = q0 + t dq (every pixel warped at its own
        # depth, so the windows follow the surface)
        box_rays = rays[..., ya:yb, xa:xb]
        q0 = box_rays * depth[ya:yb, xa:xb] + b
        dq = box_rays * span[ya:yb, xa:xb]
        q = torch.empty_like(q0)  # (S, 3, h, w)
        # the window sums' input, zero-padded by r: warped grey, its square, times the reference
        padded = torch.zeros(S, 3, h + 2 * r, w + 2 * r, device=dev)
        interior = padded[..., r : r + h, r : r + w]
        box_ref = ref[..., ya:yb, xa:xb]
        inv = inv_count[y0:y1, x0:x1]
        mr, sr = mean_r[y0:y1, x0:x1], std_r[y0:y1, x0:x1]
        hi, wi = y1 - y0, x1 - x0
        buffers = (q.new_empty(S, 3, hi + 2 * r, wi), q.new_empty(S, 3, hi, wi))
        for k, t in enumerate(offsets.tolist()):
            torch.add(q0, dq, alpha=t, out=q)
            z = q[:, 2]
            grid = (q[:, :2] / z.clamp(min=1e-6).unsqueeze(1)).sub_(1).permute(0, 2, 3, 1)
            warped = F.grid_sample(
                src, grid, mode="bilinear", padding_mode="zeros", align_corners=True
            )
            interior[:, :1].copy_(warped)
            torch.mul(warped, warped, out=interior[:, 1:2])
            torch.mul(warped, box_ref, out=interior[:, 2:])
            stats = _window_sums(padded, r, iy, ix, buffers).mul_(inv)
            mean_w = stats[:, 0]
            var_w = (stats[:, 1] - mean_w.square()).clamp_(min=0)
            cov = stats[:, 2].sub_(mean_w * mr)
            ncc = cov.div_((sr * var_w.sqrt()).clamp_(min=1e-6))
            g = grid[:, iy, ix]
            seen = (g[..., 0].abs() <= 1) & (g[..., 1].abs() <= 1) & (z[:, iy, ix] > 0)
            ncc = torch.where(seen & (var_w > min_var), ncc, -1.0)
            scores[k, y0:y1, x0:x1] = _mean_of_best(ncc, top)


def ncc_profile_rays(
    grey: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    uv: torch.Tensor,
    window_depth,
    samples: int,
    radius: int,
    top: int,
    min_std: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The NCC profile of :func:`ncc_profile_dense` for a few rays (the same numbers, to float
    rounding, at each ray's pixel).

    Args:
        grey: (B, V, 1, H, W); K (B, V, 3, 3); cam_from_world (B, V, 4, 4).
        uv: (B, R, 2) integer reference pixels.
        window_depth: callable (B, N, 2) pixels -> ((B, N) centre depth, (B, N) span), the
            dense maps of :func:`ncc_profile_dense` read at any pixels.
        samples, radius, top, min_std: as :func:`ncc_profile_dense`.
    Returns: scores (B, n, R) and the reference windows' standard deviation (B, R).
    """
    B, V, _, H, W = grey.shape
    S = V - 1
    R = uv.shape[1]
    dev = uv.device
    o = torch.arange(-radius, radius + 1, device=dev, dtype=torch.float32)
    offsets = torch.stack(torch.meshgrid(o, o, indexing="xy"), -1).reshape(-1, 2)  # (P, 2)
    P = offsets.shape[0]
    pix = uv.float()[:, :, None] + offsets  # (B, R, P, 2)
    inimg = (pix[..., 0] >= 0) & (pix[..., 0] <= W - 1) & (pix[..., 1] >= 0)
    inimg &= pix[..., 1] <= H - 1
    w = inimg.float()
    count = w.sum(-1)  # (B, R)
    scale = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)], device=dev)

    def sample(img: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """img (B, 1, H, W), xy (B, ..., 2) pixels -> (B, ...) bilinear, zeros outside."""
        grid = (xy * scale - 1).reshape(xy.shape[0], -1, 1, 2)
        out = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.reshape(xy.shape[:-1])

    g = grey.float()
    ref = sample(g[:, 0], pix) * w  # (B, R, P)
    mean_r = ref.sum(-1) / count
    std_r = (ref.square().sum(-1) / count - mean_r.square()).clamp(min=0).sqrt()
    d, span = window_depth(pix.reshape(B, R * P, 2))
    d, span = d.reshape(B, 1, R, P).float(), span.reshape(B, 1, R, P).float()
    t = torch.linspace(-1.0, 1.0, samples, device=dev).view(1, samples, 1, 1)
    depth_t = d + t * span  # (B, n, R, P)

    Kd, Td = K.double(), cam_from_world.double()
    pix1 = torch.cat([pix, torch.ones_like(pix[..., :1])], -1)  # (B, R, P, 3)
    centre = (radius * (2 * radius + 1) + radius) if P > 1 else 0  # index of offset (0, 0)
    min_var = 0.25 * min_std**2
    per_source = []
    for s in range(1, V):
        A, b = relative_projection(Kd[:, 0], Td[:, 0], Kd[:, s], Td[:, s])
        A, b = A.float(), b.float()
        rays = pix1 @ A.transpose(1, 2)[:, None]  # (B, R, P, 3) per unit depth
        q = rays[:, None] * depth_t.unsqueeze(-1) + b[:, None, None, None]  # (B, n, R, P, 3)
        z = q[..., 2]
        xy = q[..., :2] / z.clamp(min=1e-6).unsqueeze(-1)
        src = sample(g[:, s], xy) * w[:, None]  # (B, n, R, P)
        mean_w = src.sum(-1) / count[:, None]
        var_w = (src.square().sum(-1) / count[:, None] - mean_w.square()).clamp(min=0)
        cov = (src * ref[:, None]).sum(-1) / count[:, None] - mean_w * mean_r[:, None]
        ncc = cov / (std_r[:, None] * var_w.sqrt()).clamp(min=1e-6)
        c_xy, c_z = xy[..., centre, :], z[..., centre]
        gx, gy = c_xy[..., 0] * scale[0] - 1, c_xy[..., 1] * scale[1] - 1
        inside = (gx.abs() <= 1) & (gy.abs() <= 1) & (c_z > 0)
        per_source.append(torch.where(inside & (var_w > min_var), ncc, -1.0))
    return _mean_of_best(torch.stack(per_source, 0), min(top, S)), std_r  # (B, n, R), (B, R)


def mask_flat(scores: torch.Tensor, std_r: torch.Tensor, min_std: float) -> torch.Tensor:
    """Profiles (..., n, R) clamped to [-1, 1], and -1 where the reference window is flatter
    than ``min_std`` (its NCC is noise)."""
    flat = ~(std_r >= min_std)
    return scores.clamp(-1, 1).masked_fill(flat.unsqueeze(-2), -1.0)


def parabola_peak(scores: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Peak of profiles (..., n, R) over dim -2: best score (..., R), sub-sample position t in
    [-1, 1] (a parabola through the best sample and its neighbours), and the best index."""
    n = scores.shape[-2]
    best, kb = scores.max(-2)
    kc = kb.clamp(1, n - 2)
    c0 = scores.gather(-2, (kc - 1).unsqueeze(-2)).squeeze(-2)
    c1 = scores.gather(-2, kc.unsqueeze(-2)).squeeze(-2)
    c2 = scores.gather(-2, (kc + 1).unsqueeze(-2)).squeeze(-2)
    curvature = c0 - 2 * c1 + c2
    frac = torch.where(
        curvature < -1e-6, 0.5 * (c0 - c2) / curvature.clamp(max=-1e-6), torch.zeros_like(c1)
    ).clamp(-0.5, 0.5)
    t = -1.0 + (kc.float() + frac) * (2.0 / (n - 1))
    return best, t, kb


def profile_summary(scores: torch.Tensor, std_r: torch.Tensor) -> dict[str, torch.Tensor]:
    """Step 2 of the module docstring for profiles (B, n, R) and window deviations (B, R):
    "t" (B, R) the peak's position in [-1, 1], "score" (B, R) the peak score, and "features"
    (B, SUMMARY_FEATURES, R): peak score, its margin over the best score two or more samples
    away, the profile's mean, its curvature at the peak, peak at an end (0/1), log texture, |t|."""
    n = scores.shape[-2]
    best, t, kb = parabola_peak(scores)
    k = torch.arange(n, device=scores.device).view(1, n, 1)
    far = (k - kb.unsqueeze(1)).abs() >= 2
    second = torch.where(far, scores, torch.full_like(scores, -1.0)).amax(1)
    kc = kb.clamp(1, n - 2)
    c0 = scores.gather(1, (kc - 1).unsqueeze(1)).squeeze(1)
    c2 = scores.gather(1, (kc + 1).unsqueeze(1)).squeeze(1)
    curvature = (2 * best - c0 - c2).clamp(min=0)
    at_end = ((kb == 0) | (kb == n - 1)).float()
    texture = torch.log10(std_r.float().clamp(min=1e-3)) + 2  # 0 at std 0.01, 1 at 0.1
    feats = torch.stack(
        [best, best - second, scores.mean(1), curvature, at_end, texture, t.abs()], 1
    )
    return {"t": t, "score": best, "features": feats}


class PhotoGate(nn.Module):
    """Step 3 of the module docstring: forward(c_K (H, M), features (F_s + 1, M)) -> g (M,)."""

    def __init__(self, ray_feature: int, mlp_hidden: int = 32):
        super().__init__()
        self.mlp = mlp(ray_feature + SUMMARY_FEATURES + 1, mlp_hidden, 1, layers=3)

    def forward(self, ray_feature: torch.Tensor, summary: torch.Tensor) -> torch.Tensor:
        x = torch.cat([ray_feature.float(), summary.float()], 0).transpose(0, 1)  # (M, F)
        return torch.sigmoid(self.mlp(x)[:, 0])


# ---- the search and the gate inside RayMVSNet's ray stage (step 6 of models/raymvsnet.py) ----
def photo_windows(
    config,
    coarse: dict[str, torch.Tensor],
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    spacing: str,
):
    """The search's windows: a function of pixels (B, N, 2) -> their centre depth, the
    upsampled coarse depth, and the span of the search there, ``photo_half_range`` coarse
    intervals, each (B, N). ``config``: the model's ``ModelConfig``; ``coarse``: the coarse
    stage's output; ``spacing``: its planes' spacing."""
    D = coarse["hypotheses"].shape[1]
    depth_map = coarse["depth"].detach().float().unsqueeze(1)
    half = config.photo_half_range

    def window_depth(pix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = sample_map(depth_map, pix)[:, 0]
        return d, half * hypothesis_interval(d, depth_min, depth_max, D, spacing)

    return window_depth


def photo_summary(
    config,
    grey: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    coarse: dict[str, torch.Tensor],
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    uv: torch.Tensor,
    spacing: str,
) -> dict[str, torch.Tensor]:
    """The NCC search's summary (steps 1-2) for the rays through ``uv`` (B, R, 2): its windows
    follow the upsampled coarse depth map (:func:`photo_windows`)."""
    scores, std_r = ncc_profile_rays(
        grey,
        K,
        cam_from_world,
        uv,
        photo_windows(config, coarse, depth_min, depth_max, spacing),
        config.photo_samples,
        config.photo_radius,
        config.photo_top,
        config.photo_min_std,
    )
    return profile_summary(mask_flat(scores, std_r, config.photo_min_std), std_r)


def blend_photo(
    gate: PhotoGate,
    config,
    out: dict[str, torch.Tensor],
    ray_feature: torch.Tensor,
    photo: dict[str, torch.Tensor],
    d_coarse: torch.Tensor,
    interval: torch.Tensor,
) -> None:
    """Step 3: depth = d_field + g (d_photo - d_field), g from ``gate``; ``out`` (the ray
    stage's outputs, "depth" the ray field's) gains "depth_field", "depth_photo",
    "photo_score", "photo_gate" and the blended "depth"."""
    B, R = d_coarse.shape
    span = config.photo_half_range * interval
    d_field = out["depth"]
    d_photo = d_coarse + photo["t"].to(d_coarse.dtype) * span
    gap = ((d_photo - d_field) / span.clamp(min=1e-12)).clamp(-2, 2)
    summary = torch.cat([photo["features"].float(), gap.unsqueeze(1).float()], 1)
    g = gate(ray_feature, summary.permute(1, 0, 2).reshape(summary.shape[1], -1))
    g = g.reshape(B, R) * (photo["score"] > -1).to(g.dtype)  # nothing seen: the field
    out["depth_field"] = d_field
    out["depth_photo"] = d_photo
    out["photo_score"] = photo["score"]
    out["photo_gate"] = g
    out["depth"] = d_field + g * (d_photo - d_field)
