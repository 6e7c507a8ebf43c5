"""RayField: the ray-based 1D implicit field (paper section 3.3).

Steps, for every reference ray with K hypothesised points in order of increasing depth:
1. Ray model: an LSTM (hidden 50, eq. 4, c_0 = h_0 = 0) reads the point features F_k
   sequentially; its final cell state c_K is the ray feature. Ablations (Table 3): a
   transformer over the K points, or average / max pooling.
2. MLP_s([c_K, F_k, k/K]) -> normalised SDF s_k in [-1, 1] per point (eq. 5), positive beyond the
   surface.
3. MLP_l(c_K) -> zero-crossing position l in [0, 1] on the normalised ray (eq. 6); the depth is
   start + l (end - start).

Layout: point features are channels first, (F, K, M) for M rays of K points (see
epipolar_transformer.py for why). The LSTM is written out (one input projection for all points,
then K recurrent matmuls over all rays): on the CPU this is several times faster than nn.LSTM for
millions of short sequences. The first layer of MLP_s is split by input block, so its c_K part is
computed once per ray instead of once per point (same function, K times less work).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .epipolar_transformer import linear_cf


def mlp(cin: int, hidden: int, cout: int, layers: int = 4) -> nn.Sequential:
    """A `layers`-layer MLP with ReLU between layers (paper: 4 fully-connected layers)."""
    mods: list[nn.Module] = []
    c = cin
    for _ in range(layers - 1):
        mods += [nn.Linear(c, hidden), nn.ReLU(inplace=True)]
        c = hidden
    mods.append(nn.Linear(c, cout))
    return nn.Sequential(*mods)


class RayLSTM(nn.Module):
    """LSTM of eq. 4. forward(x (F, K, M)) -> c_K (H, M)."""

    def __init__(self, in_features: int, hidden: int = 50):
        super().__init__()
        self.hidden = hidden
        self.input_proj = nn.Linear(in_features, 4 * hidden)
        self.recurrent = nn.Linear(hidden, 4 * hidden, bias=False)
        with torch.no_grad():  # forget-gate bias 1: the usual LSTM initialisation
            self.input_proj.bias[hidden : 2 * hidden].fill_(1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, K, M = x.shape
        H = self.hidden
        gates_x = linear_cf(self.input_proj, x).float()  # (4H, K, M)
        h = gates_x.new_zeros(H, M)
        c = gates_x.new_zeros(H, M)
        w = self.recurrent.weight
        for k in range(K):
            g = gates_x[:, k] + w @ h
            z_u, z_f, z, z_o = g.float().split(H, dim=0)
            c = torch.sigmoid(z_f) * c + torch.sigmoid(z_u) * torch.tanh(z)
            h = torch.sigmoid(z_o) * torch.tanh(c)
        return c


class RayTransformer(nn.Module):
    """Ablation 'Ray with Transformer': self-attention over the K points, mean-pooled."""

    def __init__(self, in_features: int, hidden: int = 50, samples: int = 16):
        super().__init__()
        self.proj = nn.Linear(in_features, 32)
        self.pos = nn.Parameter(torch.zeros(samples, 32))
        layer = nn.TransformerEncoderLayer(32, 2, 64, dropout=0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, 2, enable_nested_tensor=False)
        self.out = nn.Linear(32, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.encoder(self.proj(x) + self.pos[: x.shape[1]])
        return self.out(y.mean(1))


class RayPool(nn.Module):
    """Ablations 'Ray with average / max pooling'."""

    def __init__(self, in_features: int, hidden: int = 50, mode: str = "avg"):
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(inplace=True))
        self.mode = mode

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.proj(x)
        return y.mean(1) if self.mode == "avg" else y.amax(1)


def mlp_cf(
    layers: nn.Sequential, x: torch.Tensor | None, first: torch.Tensor | None = None
) -> torch.Tensor:
    """Run an :func:`mlp` on channels-first x; ``first`` optionally replaces the first layer's
    output (pre-activation)."""
    mods = list(layers)
    h = linear_cf(mods[0], x) if first is None else first
    for mod in mods[1:]:
        h = torch.relu(h) if isinstance(mod, nn.ReLU) else linear_cf(mod, h)
    return h


class RayField(nn.Module):
    """forward(point_features (F, K, M)) -> {"sdf": (M, K) | None, "l": (M,), "ray_feature":
    c_K (H, M)}."""

    def __init__(
        self,
        in_features: int,
        samples: int = 16,
        hidden: int = 50,
        mlp_hidden: int = 32,
        ray_model: str = "lstm",
        sdf_head: bool = True,
    ):
        super().__init__()
        if ray_model == "lstm":
            self.ray_model: nn.Module = RayLSTM(in_features, hidden)
        elif ray_model == "transformer":
            self.ray_model = RayTransformer(in_features, hidden, samples)
        elif ray_model in ("avgpool", "maxpool"):
            self.ray_model = RayPool(in_features, hidden, ray_model[:3])
        else:
            raise ValueError(f"unknown ray_model {ray_model!r}")
        self.mlp_l = mlp(hidden, mlp_hidden, 1)
        self.mlp_s = mlp(hidden + in_features + 1, mlp_hidden, 1) if sdf_head else None
        self.samples = samples

    def forward(self, point_features: torch.Tensor) -> dict[str, torch.Tensor | None]:
        F_, K, M = point_features.shape
        if isinstance(self.ray_model, RayLSTM):
            c_K = self.ray_model(point_features)  # (H, M)
        else:  # ablations work on (M, K, F)
            c_K = self.ray_model(point_features.permute(2, 1, 0)).transpose(0, 1)
        l = torch.sigmoid(mlp_cf(self.mlp_l, c_K)[0].float())
        sdf = None
        if self.mlp_s is not None:
            # first layer of MLP_s([c_K, F_k, x_k]) split by input block
            first: nn.Linear = self.mlp_s[0]
            H = c_K.shape[0]
            w_c, w_f, w_x = first.weight.split([H, F_, 1], dim=1)
            x = normalized_positions(K, c_K)[0]  # (K,)
            per_ray = torch.addmm(first.bias.unsqueeze(1), w_c, c_K)  # (h, M)
            per_point = (w_f @ point_features.reshape(F_, K * M)).reshape(-1, K, M)
            pre = per_point + per_ray.unsqueeze(1) + w_x.view(-1, 1, 1) * x.view(1, K, 1)
            sdf = torch.tanh(mlp_cf(self.mlp_s, None, first=pre)[0].float()).transpose(0, 1)
        return {"sdf": sdf, "l": l, "ray_feature": c_K}


def normalized_positions(K: int, like: torch.Tensor) -> torch.Tensor:
    """(1, K) normalised positions x_k of the samples on the ray, (k + 1/2) / K for k = 0..K-1.

    The paper writes k/K; cell centres keep the samples symmetric around the coarse depth.
    """
    k = torch.arange(K, device=like.device, dtype=like.dtype)
    return ((k + 0.5) / K).unsqueeze(0)


def sdf_zero_crossing(
    sdf: torch.Tensor, fallback: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised position of the first negative-to-positive crossing of the predicted SDF.

    Args:
        sdf: (N, K) normalised SDF at positions (k + 1/2) / K.
        fallback: (N,) position used where the SDF does not cross zero.
    Returns: position (N,) in [0, 1] and a bool (N,) telling where a crossing was found.
    """
    N, K = sdf.shape
    x = normalized_positions(K, sdf)
    a, b = sdf[:, :-1], sdf[:, 1:]
    crossing = (a < 0) & (b >= 0)
    found = crossing.any(1)
    first = crossing.float().argmax(1)
    sa = a.gather(1, first[:, None]).squeeze(1)
    sb = b.gather(1, first[:, None]).squeeze(1)
    t = (-sa / (sb - sa).clamp(min=1e-6)).clamp(0, 1)
    pos = x[0, first] + t / K
    return torch.where(found, pos, fallback), found
