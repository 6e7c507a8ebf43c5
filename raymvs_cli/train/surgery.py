"""Weight surgery for training: start a larger model from a smaller one's weights, a model with
fewer epipolar-transformer layers from a deeper one's, or drop point-feature channels a trained
model does not use.

A model grown by parts that are not in the weights (the photo gate, the 3D U-Net's deeper level,
more NCC point-feature channels) computes exactly what the smaller model computed, as long as
the new parts start neutral (zero columns, a zero-scaled residual), and training continues from
there. The inverse, :func:`without_ncc_scales`, removes channels whose weights training left near
zero, so the shipped model does not pay for them.
"""

from __future__ import annotations

import dataclasses

import torch

from ..models.raymvsnet import RayMVSNet

MLP_S_INPUT = "ray_field.mlp_s.0.weight"
"""MLP_s reads [c_K, F_p, x_k]; every other layer that reads point features reads F_p first."""


def load_with_new_parts(
    model: RayMVSNet, state: dict[str, torch.Tensor], new: tuple[str, ...]
) -> None:
    """Load the weights of a smaller model into ``model``: every tensor of ``state`` must fit,
    and the parameters ``model`` has beyond them (names starting with one of ``new``, e.g.
    ``"photo_gate."`` or ``"unet3d.level3."``) keep their initial values.

    Raises:
        ValueError: a tensor of another shape, an unexpected key, or a missing one not in ``new``.
    """
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # a tensor of another shape
        raise ValueError(
            f"load_with_new_parts: {str(exc).splitlines()[-1].strip()} (does not fit)"
        ) from None
    bad = unexpected or [k for k in missing if not k.startswith(new)]
    if bad:
        raise ValueError(f"load_with_new_parts: {bad[0]} does not fit")


def load_grown(
    model: RayMVSNet, state: dict[str, torch.Tensor], new: tuple[str, ...] = (), ncc_from: int = 0
) -> None:
    """Load the weights of a smaller model into ``model`` so that it then computes exactly what
    the other did: the parameters named in ``new`` keep their initial values
    (:func:`load_with_new_parts`), and where ``state`` had ``ncc_from`` NCC channels and
    ``model`` has more (``ModelConfig.ncc_scales``), the layers reading point features get zero
    columns for the new ones."""
    m = model.config.ncc_channels - ncc_from
    if m < 0:
        raise ValueError(f"load_grown: the weights have {ncc_from} NCC channels, this model fewer")
    grown = dict(state)
    own = model.state_dict()
    for key, value in state.items():
        target = own.get(key)
        if target is None or target.shape == value.shape:
            continue
        if value.dim() != 2 or target.shape != (value.shape[0], value.shape[1] + m):
            raise ValueError(f"load_grown: {key} {tuple(value.shape)} does not fit")
        # the NCC channels are the last point features
        at = value.shape[1] - 1 if key == MLP_S_INPUT else value.shape[1]
        zero = value.new_zeros(value.shape[0], m)
        grown[key] = torch.cat([value[:, :at], zero, value[:, at:]], 1)
    load_with_new_parts(model, grown, new)


def first_transformer_layers(state: dict[str, torch.Tensor], keep: int) -> dict[str, torch.Tensor]:
    """``state`` without the epipolar transformer's layers from ``keep`` on: a model with
    ``transformer_layers = keep`` starts from the first ``keep`` layers of a deeper one (the
    embedding and every other part unchanged). Training then adapts the ray stage to the
    shallower attention; unlike the grown parts above, the start does not compute the same."""
    if keep < 1:
        raise ValueError(f"first_transformer_layers: keep must be >= 1, got {keep}")
    prefix = "epipolar_transformer.layers."
    out = {}
    for key, value in state.items():
        if key.startswith(prefix) and int(key[len(prefix) :].split(".", 1)[0]) >= keep:
            continue
        out[key] = value
    return out


def lighter_coarse_stage(
    state: dict[str, torch.Tensor], volume_features: int, head_kernel: int
) -> dict[str, torch.Tensor]:
    """``state`` for a cheaper coarse stage: the cost volume on ``volume_features`` of the
    trained 1/4-resolution feature channels (those the 3D U-Net's first convolution weighs
    most: the feature head's rows and that convolution's input columns kept, so the U-Net sees
    a subset of what it saw), and with ``head_kernel = 1`` the U-Net's two last convolutions as
    1x1x1 ones whose weights are the sums of the 3x3x3 taps (the same output where the decoder's
    features are locally constant). Unlike the grown parts above the start does not compute
    the same; training adapts the rest to it."""
    out = dict(state)
    conv0 = state["unet3d.conv0.0.weight"]  # (C_v, C_in, 3, 3, 3)
    if volume_features < conv0.shape[1]:
        weight = conv0.square().sum((0, 2, 3, 4))
        keep = torch.sort(torch.argsort(weight, descending=True)[:volume_features]).values
        out["unet3d.conv0.0.weight"] = conv0[:, keep].clone()
        for key in ("feature_net.out_quarter.weight", "feature_net.out_quarter.bias"):
            out[key] = state[key][keep].clone()
    elif volume_features > conv0.shape[1]:
        raise ValueError(f"lighter_coarse_stage: {conv0.shape[1]} volume features, not more")
    if head_kernel == 1:
        for key in ("unet3d.out_conv.0.weight", "unet3d.logits.weight"):
            w = state[key]
            if w.shape[-1] == 3:
                out[key] = w.sum((2, 3, 4), keepdim=True)
    return out


def without_ncc_scales(model: RayMVSNet, scales: tuple[int, ...]) -> RayMVSNet:
    """A copy of ``model`` without the NCC point-feature channels of ``scales`` (the inverse of
    :func:`load_grown`): the layers that read point features lose those channels' input
    columns, so the copy computes what ``model`` computes with those channels' weights set to
    zero. For a channel training left unused (weights near zero) the same depths, without its
    cost."""
    cfg = model.config
    drop = [i for i, s in enumerate(cfg.ncc_scales) if s in scales]
    if not cfg.use_ncc_feature or len(drop) != len(set(scales)):
        raise ValueError(f"without_ncc_scales: {scales} not among {cfg.ncc_scales}")
    kept = tuple(s for s in cfg.ncc_scales if s not in scales)
    config = dataclasses.replace(cfg, ncc_scales=kept or (1,), use_ncc_feature=bool(kept))
    pruned = RayMVSNet(config)
    own = pruned.state_dict()
    first = model.point_features - cfg.ncc_channels  # the NCC channels are the last ones
    state = {}
    for key, value in model.state_dict().items():
        if own[key].shape != value.shape:  # reads point features: [F_p] or [c_K, F_p, x_k]
            at = first + (cfg.lstm_hidden if key == MLP_S_INPUT else 0)
            cols = [c for c in range(value.shape[1]) if c - at not in drop]
            value = value[:, cols]
        state[key] = value.clone()
    pruned.load_state_dict(state)
    return pruned.train(model.training)
