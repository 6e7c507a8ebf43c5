"""Coarse stage: variance cost volume, UNet3D regularisation, soft-argmax depth (paper section 3.1).

Steps:
1. Depth hypotheses: D fronto-parallel planes over [depth_min, depth_max], uniform in depth or in
   inverse depth (``spacing``; reconstruct uses inverse depth at inference).
2. CostVolume: warp every view's 1/4-resolution features onto the planes of the reference
   (homography warp, geometry.homography_warp) and take their variance across views, counting only
   views whose warp lands inside the image.
3. UNet3D (an encoder of 3 convolutions, two of them strided, a decoder of 2 transposed
   convolutions with skip connections and a last convolution; optionally one level deeper)
   regularises the volume into F^V
   (kept for trilinear fetching by the ray stage) and one logit per voxel; softmax over depth
   gives the probability volume.
4. Coarse depth = soft-argmax; confidence = probability mass of the 4 hypotheses around it (MVSNet);
   uncertainty = standard deviation of the depth distribution.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..core.geometry import homography_warp
from .extensions.deep_level import DeepLevel, conv3d_bn_relu

QUARTER = 4
"""The coarse stage works at 1/4 of the image resolution."""


def quarter_intrinsics(K: torch.Tensor) -> torch.Tensor:
    """K (..., 3, 3) of the full image -> K of the 1/4 feature map (pixel i <-> full pixel 4i)."""
    S = torch.diag(K.new_tensor([1.0 / QUARTER, 1.0 / QUARTER, 1.0]))
    return S @ K


def sample_map(maps: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of 1/4-res maps (B, C, h, w) at full-res pixels uv (B, R, 2) -> (B, C, R).

    Border padding: full-res pixels beyond the last coarse centre take the edge value.
    """
    B, C, h, w = maps.shape
    x = uv[..., 0] / QUARTER
    y = uv[..., 1] / QUARTER
    grid = torch.stack([2 * x / max(w - 1, 1) - 1, 2 * y / max(h - 1, 1) - 1], -1)
    out = F.grid_sample(
        maps,
        grid.unsqueeze(1).to(maps.dtype),
        mode="bilinear",
        padding_mode="border",
        align_corners=True,
    )
    return out.squeeze(2)


def depth_hypotheses(
    depth_min: torch.Tensor, depth_max: torch.Tensor, num: int, spacing: str = "depth"
) -> torch.Tensor:
    """(B,), (B,) -> (B, D) plane depths, increasing."""
    t = torch.linspace(0.0, 1.0, num, device=depth_min.device, dtype=depth_min.dtype)
    dmin, dmax = depth_min[:, None], depth_max[:, None]
    if spacing == "inverse":
        return 1.0 / (1.0 / dmin + t * (1.0 / dmax - 1.0 / dmin))
    return dmin + t * (dmax - dmin)


def depth_to_index(
    depth: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor, num: int, spacing: str
) -> torch.Tensor:
    """Continuous hypothesis index in [0, D-1] of depths (B, ...) (inverse of depth_hypotheses)."""
    shape = (-1,) + (1,) * (depth.dim() - 1)
    dmin, dmax = depth_min.reshape(shape), depth_max.reshape(shape)
    if spacing == "inverse":
        t = (1.0 / depth.clamp(min=1e-12) - 1.0 / dmin) / (1.0 / dmax - 1.0 / dmin)
    else:
        t = (depth - dmin) / (dmax - dmin)
    return t * (num - 1)


def hypothesis_interval(
    depth: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor, num: int, spacing: str
) -> torch.Tensor:
    """Local spacing of the coarse hypotheses at ``depth`` (B, ...), in scene units."""
    shape = (-1,) + (1,) * (depth.dim() - 1)
    dmin, dmax = depth_min.reshape(shape), depth_max.reshape(shape)
    if spacing == "inverse":
        return depth.square() * (1.0 / dmin - 1.0 / dmax) / (num - 1)
    return ((dmax - dmin) / (num - 1)).expand_as(depth)


PLANES_PER_CHUNK = 4
"""Depth planes of a 160x128 volume computed at a time on the CPU (scaled by the volume's size):
the warps of all sources of 4 planes (21 MB with 4 sources of 16 channels) stay in the CPU's
cache, which is faster than larger chunks (benchmarks/RESULTS.md, the entry "a cheaper cost
volume and folded batch norms")."""


class CostVolume(nn.Module):
    """Variance of the views' warped features over the reference's depth planes.

    forward(features (B, V, C, h, w), K (B, V, 3, 3) in feature pixels, cam_from_world (B, V, 4, 4),
    hypotheses (B, D)) -> (B, C, D, h, w); reference view at index 0.
    """

    def forward(
        self,
        features: torch.Tensor,
        K: torch.Tensor,
        cam_from_world: torch.Tensor,
        hypotheses: torch.Tensor,
    ) -> torch.Tensor:
        B, V, C, h, w = features.shape
        D = hypotheses.shape[1]
        out = torch.empty(B, C, D, h, w, device=features.device, dtype=features.dtype)
        # a few planes at a time, so that the warps and running sums of a chunk stay in the
        # CPU's cache (the whole volume is ~60 MB at 640x512); per plane the same arithmetic
        step = max(1, PLANES_PER_CHUNK * 160 * 128 // (h * w)) if features.is_cpu else D
        for d0 in range(0, D, step):
            d1 = min(D, d0 + step)
            self._variance(features, K, cam_from_world, hypotheses[:, d0:d1], out[:, :, d0:d1])
        return out

    @staticmethod
    def _variance(features, K, cam_from_world, hypotheses, out: torch.Tensor) -> None:
        """The variance over the views at ``hypotheses`` (B, d), written into ``out``
        (B, C, d, h, w), which holds the running sum of squares meanwhile: the volume is
        memory-bound, so every pass over it counts. All sources are warped in one call."""
        B, V, C, h, w = features.shape
        S = V - 1
        if S == 0:  # the reference alone: no spread
            out.zero_()
            return
        ref = features[:, 0].unsqueeze(2)  # (B, C, 1, h, w), the same on every plane
        warped, valid = homography_warp(  # (B*S, C, d, h, w); 0 outside the source
            features[:, 1:].flatten(0, 1),
            K[:, 1:].flatten(0, 1),
            cam_from_world[:, 1:].flatten(0, 1),
            K[:, :1].expand(B, S, 3, 3).flatten(0, 1),
            cam_from_world[:, :1].expand(B, S, 4, 4).flatten(0, 1),
            hypotheses.repeat_interleave(S, 0),
            ref_size=(h, w),
            zero_invalid=True,
        )
        warped = warped.unflatten(0, (B, S))
        count = valid.unflatten(0, (B, S)).sum(1, keepdim=True).to(warped.dtype).add_(1.0)
        first = warped[:, 0]
        if torch.is_grad_enabled() and features.requires_grad:  # autograd takes no out=
            out.copy_(torch.addcmul(ref.square(), first, first))
        else:
            torch.addcmul(ref.square(), first, first, out=out)
        total = first + ref
        for v in range(1, S):
            out.addcmul_(warped[:, v], warped[:, v])
            total.add_(warped[:, v])
        mean = total.div_(count)
        out.div_(count).addcmul_(mean, mean, value=-1.0).clamp_(min=0.0)


def deconv3d_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=False),
        nn.BatchNorm3d(cout),
        nn.ReLU(inplace=True),
    )


class UNet3D(nn.Module):
    """3D U-Net (paper section 3.4): conv0, conv1 and conv2 (strided) down, deconv2 and deconv1
    (transposed) up with skip connections, out_conv at full resolution, then the logits.

    Input (B, C, D, h, w) with D, h, w divisible by 4. Output dict: "features" = F^V
    (B, C_v, D, h, w) and "logits" (B, D, h, w). ``levels=3`` (not in the paper; MVSNet's
    regulariser goes as deep) adds a residual level at 1/8 of the volume's resolution
    (:class:`DeepLevel`) for wider context on surfaces without texture.
    """

    RENAMED = {"deconv0.": "out_conv."}
    """Other names of these parameters that weights files may carry (weights_recipe/campaign's
starting weights do) -> the names here; loaded transparently."""

    def __init__(
        self, in_channels: int = 16, channels: int = 8, levels: int = 2, head_kernel: int = 3
    ):
        super().__init__()
        if levels not in (2, 3):
            raise ValueError(f"UNet3D: levels must be 2 or 3, got {levels}")
        if head_kernel not in (1, 3):
            raise ValueError(f"UNet3D: head_kernel must be 1 or 3, got {head_kernel}")
        c = channels
        self.conv0 = conv3d_bn_relu(in_channels, c)
        self.conv1 = conv3d_bn_relu(c, 2 * c, stride=2)
        self.conv2 = conv3d_bn_relu(2 * c, 4 * c, stride=2)
        self.level3 = DeepLevel(4 * c) if levels == 3 else None
        self.deconv2 = deconv3d_bn_relu(4 * c, 2 * c)
        self.deconv1 = deconv3d_bn_relu(2 * c, c)
        k = head_kernel
        self.out_conv = conv3d_bn_relu(c, c, kernel=k)
        self.logits = nn.Conv3d(c, 1, k, padding=k // 2)
        self._register_load_state_dict_pre_hook(self._rename_old_keys)

    def _rename_old_keys(self, state_dict, prefix, *args) -> None:
        for key in [k for k in state_dict if k.startswith(prefix)]:
            for old, new in self.RENAMED.items():
                if key[len(prefix) :].startswith(old):
                    state_dict[prefix + new + key[len(prefix + old) :]] = state_dict.pop(key)

    def forward(self, volume: torch.Tensor) -> dict[str, torch.Tensor]:
        x0 = self.conv0(volume)
        x1 = self.conv1(x0)
        x2 = self.conv2(x1)
        if self.level3 is not None:
            x2 = x2 + self.level3(x2)
        y1 = self.deconv2(x2) + x1
        y0 = self.deconv1(y1) + x0
        feat = self.out_conv(y0)
        return {"features": feat, "logits": self.logits(feat).squeeze(1)}


def regress_depth(
    logits: torch.Tensor, hypotheses: torch.Tensor, window: float = 4
) -> dict[str, torch.Tensor]:
    """Soft-argmax over depth.

    Args:
        logits: (B, D, h, w); hypotheses: (B, D).
        window: planes whose probability mass is the confidence (4, as in MVSNet; another
            number when the planes are finer or coarser than the network was trained with, so
            that the confidence keeps measuring the mass within the same depth span). An
            integer window is MVSNet's set of planes; a fractional one the same span's
            continuous extension (each plane counted by the share of it inside the span).
    Returns: "prob" (B, D, h, w), "depth", "confidence" (mass of the ``window`` hypotheses
    around the expected index), "std" (standard deviation), each (B, h, w).
    """
    if not window >= 1:
        raise ValueError(f"regress_depth: window must be >= 1, got {window}")
    B, D, h, w = logits.shape
    prob = torch.softmax(logits.float(), dim=1)
    hyp = hypotheses.float().reshape(B, D, 1, 1)
    depth = (prob * hyp).sum(1)
    var = (prob * (hyp - depth.unsqueeze(1)).square()).sum(1)
    idx = (prob * torch.arange(D, device=prob.device, dtype=prob.dtype).reshape(1, D, 1, 1)).sum(1)
    start = idx.floor().long().clamp(0, D - 1)
    if float(window).is_integer():
        # mass of hypotheses floor(idx) - (window/2 - 1) .. floor(idx) + window/2 (with 4
        # planes floor(idx)-1 .. floor(idx)+2, as in MVSNet)
        win = int(window)
        below = (win - 1) // 2
        padded = F.pad(prob, (0, 0, 0, 0, below, win - 1 - below)).unsqueeze(1)
        mass = win * F.avg_pool3d(padded, (win, 1, 1), 1).squeeze(1)
        confidence = mass.gather(1, start.unsqueeze(1)).squeeze(1)
    else:
        confidence = _span_mass(prob, start.float() + 1.0, float(window))
    return {"prob": prob, "depth": depth, "confidence": confidence, "std": var.clamp(min=0).sqrt()}


def _span_mass(prob: torch.Tensor, centre: torch.Tensor, width: float) -> torch.Tensor:
    """Probability mass (B, h, w) in the span ``centre`` +- ``width`` / 2 of the plane axis,
    plane j covering [j, j + 1) and its mass spread evenly over it (MVSNet's window of an even
    number of planes around floor(idx) is the span centred at floor(idx) + 1)."""
    D = prob.shape[1]
    cum = F.pad(prob.cumsum(1), (0, 0, 0, 0, 1, 0))  # (B, D + 1, h, w): mass below plane k

    def below(x: torch.Tensor) -> torch.Tensor:
        x = x.clamp(0, D)
        k = x.floor().long().clamp(max=D - 1)
        frac = (x - k.float()).unsqueeze(1)
        k = k.unsqueeze(1)
        return (cum.gather(1, k) + frac * prob.gather(1, k)).squeeze(1)

    return below(centre + 0.5 * width) - below(centre - 0.5 * width)
