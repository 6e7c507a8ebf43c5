"""The cost volume computed by the native kernel for inference on the CPU
(:func:`raymvs_cli.native.cost_volume`), a drop-in for :class:`~.models.cost_volume.CostVolume`.

It lives here, above the models and the native kernels both: the native package is below the
models (their extensions call it) and knows nothing of them. ``library`` is the native one,
re-exported for :func:`.inference.inference_layout`, which checks it before it swaps this
module's class in.
"""

from __future__ import annotations

import torch

from ..core.geometry import relative_projection
from ..models.cost_volume import CostVolume
from ..native import cost_volume, library

__all__ = ["NativeCostVolume", "library"]


class NativeCostVolume(CostVolume):
    """:class:`~.cost_volume.CostVolume` computed by the native kernel where it can be (the
    CPU, no gradients, at least one source, the library at hand), by the PyTorch code
    otherwise: the same function (no parameters), swapped in for inference by
    ``inference.inference_layout``. Its volume is channels-last in memory, as the CPU's 3D U-Net
    takes it."""

    def forward(self, features, K, cam_from_world, hypotheses):
        lib = library(features.device)
        if lib is None or torch.is_grad_enabled() or features.shape[1] < 2:
            return super().forward(features, K, cam_from_world, hypotheses)
        B, V, C, h, w = features.shape
        S = V - 1
        D = hypotheses.shape[1]
        out = torch.empty(B, D, h, w, C)  # (B, C, D, h, w) channels-last
        feats = features.float()
        for i in range(B):
            A, b = relative_projection(
                K[i, :1].expand(S, 3, 3),
                cam_from_world[i, :1].expand(S, 4, 4),
                K[i, 1:],
                cam_from_world[i, 1:],
            )
            cost_volume(
                lib,
                feats[i, 0],
                feats[i, 1:],
                A.float().contiguous(),
                b.float().contiguous(),
                hypotheses[i].float().contiguous(),
                out[i],
            )
        return out.permute(0, 4, 1, 2, 3)
