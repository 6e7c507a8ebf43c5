"""Photo-consistency of the ray samples: an extension of RayMVSNet's point features.

Not in the paper. With ``ModelConfig.use_ncc_feature`` each of the K samples on a reference ray
also gets the normalised cross-correlation (NCC) of the photos there, one parameter-free channel
appended to F_p (eq. 3), the same on any domain:

1. The (2r+1)^2 reference pixels around p are lifted to the sample's depth d_k (a
   fronto-parallel window in the reference camera) and projected into each source view.
2. The grey levels there are read bilinearly; the NCC of the reference window and each source
   window (invariant to gain and bias) is in [-1, 1]; a source that does not see the window, or a
   flat window, scores -1.
3. The sample's score is the mean of the ``top`` best sources (occlusion-robust, as the NCC
   refinement of raymvs_cli/mvs/ncc_refine.py).

The learned field and the classical search then become one step: the ray stage sees, at every
sample, how well the photos agree there, and can place the zero crossing at the NCC peak where
the photos are textured and fall back on the learned features where they are not.

``ModelConfig.ncc_scales`` adds the same score on coarser images (:func:`at_scale`: the grey
images averaged over s x s pixels), one channel per scale: the window then covers s^2 times the
area, so that a surface whose shading changes too slowly to match in a 5x5 window at full
resolution (a smooth gradient, a plain part) is matched with its surroundings or its outline.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ...core.geometry import relative_projection
from ...native import kernels as native

_LUMA = (0.299, 0.587, 0.114)


def grey_images(images: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) in [0, 1] -> (..., 1, H, W) luma."""
    w = images.new_tensor(_LUMA).view(3, 1, 1)
    return (images * w).sum(-3, keepdim=True)


def pooled_grey(grey: torch.Tensor, scale: int) -> torch.Tensor:
    """(..., 1, H, W) grey images -> (..., 1, H / scale, W / scale), each pixel the mean of a
    ``scale`` x ``scale`` block (H and W multiples of ``scale``)."""
    H, W = grey.shape[-2:]
    if H % scale or W % scale:
        raise ValueError(f"ray_ncc: {H}x{W} images do not divide into {scale}x{scale} blocks")
    flat = grey.reshape(-1, 1, H, W).float()
    return F.avg_pool2d(flat, scale).reshape(*grey.shape[:-2], H // scale, W // scale)


def at_scale(
    grey: torch.Tensor,
    K: torch.Tensor,
    uv: torch.Tensor,
    scale: int,
    pooled: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Grey images, intrinsics and reference pixels at 1/``scale`` of the resolution
    (:func:`pooled_grey`, or ``pooled`` where it is at hand), so that a full-resolution x maps
    to (x + 0.5) / scale - 0.5."""
    if scale == 1:
        return grey, K, uv
    if pooled is None:
        pooled = pooled_grey(grey, scale)
    Ks = K.clone()
    Ks[..., :2, :] = K[..., :2, :] / scale
    Ks[..., :2, 2] += 0.5 / scale - 0.5
    return pooled, Ks, (uv.float() + 0.5) / scale - 0.5


def ray_ncc(
    grey: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    uv: torch.Tensor,
    depths: torch.Tensor,
    radius: int = 2,
    top: int = 2,
    min_std: float = 0.01,
) -> torch.Tensor:
    """NCC of the reference window at each ray sample (see the module docstring).

    Args:
        grey: (B, V, 1, H, W) grey images in [0, 1], reference at index 0; K (B, V, 3, 3) in
            their pixels; cam_from_world (B, V, 4, 4).
        uv: (B, R, 2) reference pixels of the rays; depths: (B, K, R) sample depths.
        radius: window radius in pixels; top: sources averaged.
    Returns: (B, K, R) float32 scores in [-1, 1].
    """
    B, V, _, H, W = grey.shape
    S = V - 1
    Ks, R = depths.shape[1:]
    n = 2 * radius + 1
    r = torch.arange(-radius, radius + 1, device=uv.device, dtype=torch.float32)
    offsets = torch.stack(torch.meshgrid(r, r, indexing="xy"), -1).reshape(-1, 2)  # (P, 2)
    P = n * n
    pix = uv.float()[:, :, None] + offsets  # (B, R, P, 2)
    # grid_sample's coordinates: x_grid = x * sx - 1 = (sx q_x - q_z) / q_z for a projection q
    sx, sy = 2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)
    to_grid = torch.tensor(
        [[sx, 0.0, -1.0], [0.0, sy, -1.0], [0.0, 0.0, 1.0]], dtype=torch.float64, device=uv.device
    )

    def sample(img: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """img (N, 1, H, W), grid (N, ..., 2) in grid coordinates -> (N, ...) bilinear, zeros
        outside."""
        flat = grid.reshape(grid.shape[0], -1, 1, 2)
        out = F.grid_sample(img, flat, mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.reshape(grid.shape[:-1])

    g = grey.float()
    ref = sample(g[:, 0], pix * pix.new_tensor([sx, sy]) - 1)  # (B, R, P)
    ref = ref - ref.mean(-1, keepdim=True)
    ref_std = ref.square().mean(-1).sqrt()  # (B, R)

    Kd, Td = K.double(), cam_from_world.double()
    hom = torch.cat([pix, torch.ones_like(pix[..., :1])], -1)
    d = depths.float()[:, :, :, None, None]
    # the window's corners: q_z is affine over the window and the window's image is the convex
    # hull of its corners' images, so the window is seen whole where its corners are
    corners = torch.tensor([0, n - 1, P - n, P - 1], device=uv.device)
    projections = []  # (A, b) of each source, grid_sample's coordinates folded in
    for s in range(1, V):
        A, b = relative_projection(Kd[:, 0], Td[:, 0], Kd[:, s], Td[:, s])
        projections.append(((to_grid @ A).float(), (b @ to_grid.T).float()))
    lib = native.library(uv.device)
    if lib is not None and not (torch.is_grad_enabled() and depths.requires_grad):
        # (B, S, 3, 3), (B, S, 3)
        A, b = (torch.stack(x, 1) for x in zip(*projections, strict=True))
        args = (corners.tolist(), top, min_std)
        return torch.stack(
            [
                native.ray_ncc(
                    lib,
                    g[i, 1:, 0],
                    A[i],
                    b[i],
                    pix[i],
                    depths[i].float().contiguous(),
                    ref[i],
                    ref_std[i],
                    *args,
                )
                for i in range(B)
            ]
        )
    scores = []
    for s, (A, b) in enumerate(projections, 1):
        rays = hom @ A.transpose(1, 2)[:, None]  # (B, R, P, 3) per unit depth
        q = rays[:, None] * d + b[:, None, None, None]  # (B, K, R, P, 3) at depth d
        grid = q[..., :2] / q[..., 2:].clamp(min=1e-6)
        q_c, grid_c = q[:, :, :, corners], grid[:, :, :, corners]
        inside = (q_c[..., 2] > 1e-6).all(-1) & (grid_c.abs() <= 1).flatten(-2).all(-1)
        src = sample(g[:, s], grid)  # (B, K, R, P)
        mean = src.mean(-1)
        src_std = (src.square().mean(-1) - mean.square()).clamp(min=0).sqrt()
        cov = (src * ref[:, None]).mean(-1)  # the reference window has zero mean
        ncc = cov / (src_std * ref_std[:, None]).clamp(min=1e-6)
        ok = inside & (src_std > 0.5 * min_std) & (ref_std[:, None] > min_std)
        scores.append(torch.where(ok, ncc.clamp(-1, 1), torch.full_like(ncc, -1.0)))
    stacked = torch.stack(scores, 0)  # (S, B, K, R)
    k = min(top, S)
    return (stacked.topk(k, 0).values.mean(0) if k < S else stacked.mean(0)).float()


def ncc_point_features(
    config,
    grey: torch.Tensor,
    grey_pooled: dict[int, torch.Tensor] | None,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    uv: torch.Tensor,
    depths: torch.Tensor,
) -> list[torch.Tensor]:
    """The NCC point-feature channels of the ray stage's samples, one per scale of
    ``config.ncc_scales``: each (1, N), points ordered (B, K, R) as ``depths`` (B, K, R) on the
    rays through ``uv`` (B, R, 2). ``grey_pooled``: the coarser grey images by scale (a scale
    not given is pooled here)."""
    channels = []
    for scale in config.ncc_scales:
        pooled = (grey_pooled or {}).get(scale)
        g_s, K_s, uv_s = at_scale(grey, K, uv, scale, pooled)
        ncc = ray_ncc(g_s, K_s, cam_from_world, uv_s, depths, config.ncc_radius)
        channels.append(ncc.reshape(1, -1))
    return channels
