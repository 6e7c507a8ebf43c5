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
   refinement of raymvs_cli/ncc_refine.py).

The learned field and the classical search then become one step: the ray stage sees, at every
sample, how well the photos agree there, and can place the zero crossing at the NCC peak where
the photos are textured and fall back on the learned features where they are not.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..geometry import relative_projection

_LUMA = (0.299, 0.587, 0.114)


def grey_images(images: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) in [0, 1] -> (..., 1, H, W) luma."""
    w = images.new_tensor(_LUMA).view(3, 1, 1)
    return (images * w).sum(-3, keepdim=True)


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
    r = torch.arange(-radius, radius + 1, device=uv.device, dtype=torch.float32)
    offsets = torch.stack(torch.meshgrid(r, r, indexing="xy"), -1).reshape(-1, 2)  # (P, 2)
    pix = uv.float()[:, :, None] + offsets  # (B, R, P, 2)
    scale = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)], device=uv.device)

    def sample(img: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """img (N, 1, H, W), xy (N, ..., 2) pixels -> (N, ...) bilinear, zeros outside."""
        grid = (xy * scale - 1).reshape(xy.shape[0], -1, 1, 2)
        out = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.reshape(xy.shape[:-1])

    g = grey.float()
    ref = sample(g[:, 0], pix)  # (B, R, P)
    ref = ref - ref.mean(-1, keepdim=True)
    ref_std = ref.square().mean(-1).sqrt()  # (B, R)

    Kd, Td = K.double(), cam_from_world.double()
    scores = []
    for s in range(1, V):
        A, b = relative_projection(Kd[:, 0], Td[:, 0], Kd[:, s], Td[:, s])
        A, b = A.float(), b.float()
        rays = torch.cat([pix, torch.ones_like(pix[..., :1])], -1) @ A.transpose(1, 2)[:, None]
        # (B, R, P, 3) per unit depth; at depth d: rays * d + b
        q = rays[:, None] * depths[:, :, :, None, None].float() + b[:, None, None, None]
        z = q[..., 2]
        xy = q[..., :2] / z.clamp(min=1e-6).unsqueeze(-1)  # (B, K, R, P, 2)
        inside = (z > 1e-6) & (xy[..., 0] >= 0) & (xy[..., 0] <= W - 1)
        inside &= (xy[..., 1] >= 0) & (xy[..., 1] <= H - 1)
        src = sample(g[:, s], xy)  # (B, K, R, P)
        src = src - src.mean(-1, keepdim=True)
        src_std = src.square().mean(-1).sqrt()
        cov = (src * ref[:, None]).mean(-1)
        ncc = cov / (src_std * ref_std[:, None]).clamp(min=1e-6)
        ok = inside.all(-1) & (src_std > 0.5 * min_std) & (ref_std[:, None] > min_std)
        scores.append(torch.where(ok, ncc.clamp(-1, 1), torch.full_like(ncc, -1.0)))
    stacked = torch.stack(scores, 0)  # (S, B, K, R)
    k = min(top, S)
    return (stacked.topk(k, 0).values.mean(0) if k < S else stacked.mean(0)).float()
