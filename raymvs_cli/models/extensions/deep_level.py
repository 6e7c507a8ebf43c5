"""A third strided level for the 3D U-Net (not in the paper; MVSNet's regulariser goes as deep).

With ``ModelConfig.unet3d_levels = 3`` the U-Net of :mod:`raymvs_cli.models.cost_volume` gets
one more residual level at 1/8 of the volume's resolution, so that the coarse depth of a surface
without texture can come from farther around it.
"""

from __future__ import annotations

import torch
import torch.nn as nn


def conv3d_bn_relu(cin: int, cout: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    """3x3x3 (``kernel``) convolution, batch norm, ReLU (the 3D U-Net's building block)."""
    return nn.Sequential(
        nn.Conv3d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm3d(cout),
        nn.ReLU(inplace=True),
    )


class DeepLevel(nn.Module):
    """One more U-Net level below the deepest one: down (strided), one convolution, and back up
    to the level's size, added to it as a residual, x + up(conv(down(x))). The residual's last
    batch norm starts at zero scale, so that a network grown by this level computes exactly
    what it computed before (weights trained without it carry over) and learns from there.
    Any size: odd sizes halve up and are cropped back."""

    def __init__(self, channels: int):
        super().__init__()
        c = channels
        self.down = conv3d_bn_relu(c, 2 * c, stride=2)
        self.conv = conv3d_bn_relu(2 * c, 2 * c)
        self.up = nn.ConvTranspose3d(2 * c, c, 3, stride=2, padding=1, output_padding=1, bias=False)
        self.up_bn = nn.BatchNorm3d(c)
        nn.init.zeros_(self.up_bn.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        D, h, w = x.shape[-3:]
        y = self.up(self.conv(self.down(x)))[..., :D, :h, :w]
        return self.up_bn(y)
