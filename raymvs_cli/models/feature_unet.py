"""FeatureUNet: the shared 2D U-Net image feature extractor (RayMVSNet paper, section 3.1).

Steps:
1. Standardise each image per channel (robust to exposure and white-balance changes between views).
2. Encoder: 6 conv layers (strides 1, 2, 1, 2, 1, 2) -> 1/8 resolution.
3. Decoder: 6 layers (3 transposed convs x2 with skip connections, each followed by a conv).
4. Outputs the full-resolution features F^I (8 channels, no BN/ReLU on the last layer) used by the
   epipolar transformer, and a 1/4-resolution map used to build the coarse cost volume.

Alignment: a stride-2 3x3 conv with padding 1 puts output pixel i at input pixel 2i, so the
1/4-resolution pixel i sits at full-resolution pixel 4i (K_quarter = diag(1/4, 1/4, 1) K).
"""

from __future__ import annotations

import torch
import torch.nn as nn


def conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def deconv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose2d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def standardize_images(images: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """(N, 3, H, W) in [0, 1] -> zero mean, unit variance per image and channel."""
    mean = images.mean(dim=(2, 3), keepdim=True)
    std = images.std(dim=(2, 3), keepdim=True)
    return (images - mean) / (std + eps)


class FeatureUNet(nn.Module):
    """2D U-Net shared by all views.

    Input: images (N, 3, H, W) in [0, 1] with H, W divisible by 8.
    Output: dict with "full" (N, C_img, H, W) = F^I and "quarter" (N, C_vol, H/4, W/4).
    """

    def __init__(self, base: int = 16, image_channels: int = 8, volume_channels: int = 16):
        super().__init__()
        c0, c1, c2, c3 = base // 2, base, base * 2, base * 4
        self.conv0 = conv_bn_relu(3, c0)  # 1
        self.conv1 = conv_bn_relu(c0, c1, stride=2)  # 1/2
        self.conv2 = conv_bn_relu(c1, c1)
        self.conv3 = conv_bn_relu(c1, c2, stride=2)  # 1/4
        self.conv4 = conv_bn_relu(c2, c2)
        self.conv5 = conv_bn_relu(c2, c3, stride=2)  # 1/8
        self.deconv1 = deconv_bn_relu(c3, c2)  # -> 1/4
        self.fuse1 = conv_bn_relu(2 * c2, c2)
        self.deconv2 = deconv_bn_relu(c2, c1)  # -> 1/2
        self.fuse2 = conv_bn_relu(2 * c1, c1)
        self.deconv3 = deconv_bn_relu(c1, c0)  # -> 1
        self.out_full = nn.Conv2d(2 * c0, image_channels, 3, padding=1)  # last layer: no BN/ReLU
        self.out_quarter = nn.Conv2d(c2, volume_channels, 1)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        x = standardize_images(images)
        e0 = self.conv0(x)
        e2 = self.conv2(self.conv1(e0))
        e4 = self.conv4(self.conv3(e2))
        e5 = self.conv5(e4)
        d1 = self.fuse1(torch.cat([self.deconv1(e5), e4], dim=1))
        d2 = self.fuse2(torch.cat([self.deconv2(d1), e2], dim=1))
        full = self.out_full(torch.cat([self.deconv3(d2), e0], dim=1))
        return {"full": full, "quarter": self.out_quarter(d1)}
