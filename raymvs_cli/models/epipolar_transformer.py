"""EpipolarTransformer: attention-aware cross-view feature correlation (paper section 3.2).

Steps, for every hypothesised point p on a reference ray:
1. Project p into every view and fetch its 2D feature F^I_{i,p} bilinearly
   (geometry.fetch_point_features); views where p is behind the camera or outside the image
   are masked.
2. Tokens = views: X = Concat(F^I_{1,p}, ..., F^I_{N,p}), embedded to the token width, with a
   learned embedding marking the reference token.
3. Four layers of S = Softmax(Q K^T / sqrt(d)) V, Z = AddNorm(X, S) = LayerNorm(X + S), a
   feed-forward layer and a second AddNorm (eq. 1-2). Masked views are excluded as keys.
4. Output F^A_p (one token per view), summarised as [mean(F^A), variance(F^A), F^A_ref] over valid
   views (eq. 3); the caller appends the volume feature F^V_p.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn


class EpipolarAttentionLayer(nn.Module):
    """Self-attention across views + AddNorm + feed-forward + AddNorm. Tokens (N, V, d)."""

    def __init__(self, dim: int, ffn: int):
        super().__init__()
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn), nn.ReLU(inplace=True), nn.Linear(ffn, dim))
        self.norm2 = nn.LayerNorm(dim)
        self.scale = 1.0 / math.sqrt(dim)

    def forward(self, x: torch.Tensor, key_bias: torch.Tensor) -> torch.Tensor:
        """x: (N, V, d); key_bias: (N, 1, V) additive (0 valid, -inf-like invalid)."""
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        attn = torch.baddbmm(key_bias, q, k.transpose(1, 2), alpha=self.scale)
        s = torch.bmm(torch.softmax(attn, dim=-1), v)
        x = self.norm1(x + self.out(s))
        return self.norm2(x + self.ffn(x))


class EpipolarTransformer(nn.Module):
    """forward(tokens (N, V, C), valid (N, V) bool, reference at index 0) -> F^A (N, V, d)."""

    def __init__(self, in_channels: int = 8, dim: int = 16, ffn: int = 32, layers: int = 4):
        super().__init__()
        self.embed = nn.Linear(in_channels, dim)
        self.ref_embedding = nn.Parameter(torch.zeros(dim))
        self.layers = nn.ModuleList(EpipolarAttentionLayer(dim, ffn) for _ in range(layers))
        self.dim = dim

    def forward(self, tokens: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        x = self.embed(tokens)
        x = torch.cat([x[:, :1] + self.ref_embedding, x[:, 1:]], dim=1)
        valid = valid.clone()
        valid[:, 0] = True  # the reference always sees its own ray
        key_bias = torch.zeros(valid.shape, dtype=x.dtype, device=x.device)
        key_bias = key_bias.masked_fill(~valid, -1e4).unsqueeze(1)
        for layer in self.layers:
            x = layer(x, key_bias)
        return x


def masked_view_statistics(
    tokens: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance over the valid views. tokens (N, V, d), valid (N, V) -> (N, d), (N, d)."""
    m = valid.to(tokens.dtype).unsqueeze(-1)
    m = torch.cat([torch.ones_like(m[:, :1]), m[:, 1:]], dim=1)
    count = m.sum(1)
    mean = (tokens * m).sum(1) / count
    var = ((tokens - mean.unsqueeze(1)).square() * m).sum(1) / count
    return mean, var


def plain_statistics(tokens: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Ablation 'w/o epipolar transformer': [mean, variance, reference] of the raw features."""
    mean, var = masked_view_statistics(tokens, valid)
    return torch.cat([mean, var, tokens[:, 0]], dim=-1)
