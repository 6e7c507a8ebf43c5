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

Layout: channels first, ``(C, V, N)`` for N points of V views. There are millions of points with
only ~5 tokens of 8 channels each, so the usual (N, V, C) layout spends its time in tiny batched
matmuls, softmaxes over 5 numbers and layer norms over 8; with the point axis innermost every
operation is one long vectorised pass and every linear layer one large matrix product (5x faster on
the CPU, same parameters and same results).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn


def linear_cf(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """nn.Linear applied to channels-first x (C_in, ...) -> (C_out, ...)."""
    flat = x.reshape(x.shape[0], -1)
    if layer.bias is None:
        y = layer.weight @ flat
    else:
        y = torch.addmm(layer.bias.unsqueeze(1), layer.weight, flat)
    return y.reshape(layer.out_features, *x.shape[1:])


def layer_norm_cf(norm: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    """nn.LayerNorm over the channel axis (dim 0) of channels-first x (C, ...)."""
    x = x.float()
    mean = x.mean(0, keepdim=True)
    xc = x - mean
    inv = torch.rsqrt(xc.square().mean(0, keepdim=True) + norm.eps)
    shape = (-1,) + (1,) * (x.dim() - 1)
    return xc * inv * norm.weight.view(shape) + norm.bias.view(shape)


def attention_cf(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_bias: torch.Tensor, batched: bool
) -> torch.Tensor:
    """Softmax(q k^T + bias) v over the view axis for channels-first (d, V, N) q, k, v (q already
    scaled) and a (V, N) additive key bias -> (d, V, N).

    ``batched=False`` (the CPU): accumulated one channel / one key view at a time, so no
    (d, V, V, N) temporary leaves the cache; ``batched=True`` (a GPU): two einsums, a few large
    kernels instead of ~2 d + V small ones. Same function (float rounding aside)."""
    V = q.shape[1]
    if batched:
        scores = torch.einsum("dvn,dwn->vwn", q, k) + key_bias.unsqueeze(0)
        return torch.einsum("vwn,dwn->dvn", torch.softmax(scores, dim=1), v)
    # scores[i, j, n] = <q_i, k_j> (query view i, key view j, point n)
    scores = key_bias.unsqueeze(0).expand(V, V, -1).clone()
    for c in range(q.shape[0]):
        scores.addcmul_(q[c].unsqueeze(1), k[c].unsqueeze(0))
    attn = torch.softmax(scores, dim=1)
    s = v[:, :1] * attn[:, 0].unsqueeze(0)  # (d, V, N) = sum_j attn[i, j] v_j
    for j in range(1, V):
        s.addcmul_(v[:, j : j + 1], attn[:, j].unsqueeze(0))
    return s


class EpipolarAttentionLayer(nn.Module):
    """Self-attention across views + AddNorm + feed-forward + AddNorm. Tokens (d, V, N)."""

    def __init__(self, dim: int, ffn: int):
        super().__init__()
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn), nn.ReLU(inplace=True), nn.Linear(ffn, dim))
        self.norm2 = nn.LayerNorm(dim)
        self.scale = 1.0 / math.sqrt(dim)

    def forward(self, x: torch.Tensor, key_bias: torch.Tensor) -> torch.Tensor:
        """x: (d, V, N); key_bias: (V, N) additive (0 valid, -1e4 invalid) over the keys."""
        d = x.shape[0]
        q, k, v = linear_cf(self.qkv, x).unflatten(0, (3, d)).float().unbind(0)
        s = attention_cf(q * self.scale, k, v, key_bias, batched=x.device.type != "cpu")
        x = layer_norm_cf(self.norm1, x + linear_cf(self.out, s))
        h = torch.relu(linear_cf(self.ffn[0], x))
        return layer_norm_cf(self.norm2, x + linear_cf(self.ffn[2], h))


class EpipolarTransformer(nn.Module):
    """forward(tokens (C, V, N), valid (V, N) bool, reference at view 0) -> F^A (d, V, N)."""

    def __init__(self, in_channels: int = 8, dim: int = 8, ffn: int = 16, layers: int = 4):
        super().__init__()
        self.embed = nn.Linear(in_channels, dim)
        self.ref_embedding = nn.Parameter(torch.zeros(dim))
        self.layers = nn.ModuleList(EpipolarAttentionLayer(dim, ffn) for _ in range(layers))
        self.dim = dim

    def forward(self, tokens: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        x = linear_cf(self.embed, tokens).float()
        x = torch.cat([x[:, :1] + self.ref_embedding.view(-1, 1, 1), x[:, 1:]], dim=1)
        keys = valid.clone()
        keys[0] = True  # the reference always sees its own ray
        key_bias = torch.zeros(keys.shape, dtype=x.dtype, device=x.device)
        key_bias = key_bias.masked_fill(~keys, -1e4)
        for layer in self.layers:
            x = layer(x, key_bias)
        return x


def masked_view_statistics(
    tokens: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance over the valid views (the reference always counts).

    tokens (d, V, N), valid (V, N) -> (d, N), (d, N).
    """
    m = valid.to(tokens.dtype)
    m = torch.cat([torch.ones_like(m[:1]), m[1:]], dim=0).unsqueeze(0)  # (1, V, N)
    count = m.sum(1)
    mean = (tokens * m).sum(1) / count
    var = ((tokens - mean.unsqueeze(1)).square() * m).sum(1) / count
    return mean, var


def view_summary(tokens: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """[mean, variance, reference token] over the views (eq. 3): (d, V, N) -> (3d, N)."""
    mean, var = masked_view_statistics(tokens, valid)
    return torch.cat([mean, var, tokens[:, 0]], dim=0)
