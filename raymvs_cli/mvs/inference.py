"""Per-view depth inference: a pure function of (views' images and cameras, weights, device).

:func:`predict_depth` takes the reference (index 0) and its sources as arrays, runs RayMVSNet under
``torch.inference_mode()`` over the whole image (with the ray gate and stride of
:mod:`raymvs_cli.mvs.sparse_rays`), optionally refines its depth by the NCC search of
:mod:`raymvs_cli.mvs.ncc_refine`, and returns numpy maps. It holds no global state, so a
distributed engine (e.g. Ray) can call it per reference view on any worker.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from ..models.cost_volume import CostVolume, hypothesis_interval
from ..models.raymvsnet import RayMVSNet
from . import native_cost_volume as native
from .feature_cache import FeatureCache
from .ncc_refine import INTERVAL_PLANES, NccOptions, ncc_refine
from .sparse_rays import predict_full_image

OUTPUT_KEYS = {
    "depth": "depth",
    "confidence": "confidence",
    "depth_sdf": "depth_sdf",
    "coarse_depth": "coarse_depth_full",
    "coarse_confidence": "coarse_confidence_full",
    "ray_start": "ray_start",
    "ray_end": "ray_end",
    "sdf": "sdf",
    "depth_network": "depth_network",
    "ncc_score": "ncc_score",
    "ncc_refined": "ncc_refined",
    "depth_field": "depth_field",
    "depth_photo": "depth_photo",
    "photo_gate": "photo_gate",
    "photo_score": "photo_score",
}
"""Name in :func:`predict_depth`'s result -> key of the model's output."""


RAY_CHUNK = {"cpu": 1024, "cuda": 65536}
"""Rays per ray-stage chunk by device type: on the CPU a chunk's tensors stay in the cache; a GPU
needs large launches to be busy (65536 rays of 16 points and 5 views is ~1 GB of activations)."""


def inference_layout(model: RayMVSNet, device: torch.device) -> None:
    """Memory layout and kernels of the model for inference on ``device`` (not another
    function): on the CPU the 3D U-Net's convolutions run about 2x faster on channels-last
    (NDHWC) weights, which make them take and give channels-last volumes, and the cost volume
    is computed by the native kernel where one is at hand (:mod:`raymvs_cli.native`; it gives its
    volume channels-last). Idempotent."""
    if device.type == "cpu":
        model.unet3d.to(memory_format=torch.channels_last_3d)
        if type(model.cost_volume) is CostVolume and native.library(device) is not None:
            model.cost_volume = native.NativeCostVolume()


_CONVS = (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)
_NORMS = (nn.BatchNorm2d, nn.BatchNorm3d)


def fold_batch_norms(model: RayMVSNet) -> RayMVSNet:
    """A copy of ``model`` for inference (eval mode) in which every batch norm that follows a
    convolution in a ``Sequential`` is folded into it (the convolution's weights and bias
    scaled and shifted by the norm's running statistics; the norm becomes an identity): in eval
    mode the same function, to float rounding, one pass over each volume fewer (the 3D U-Net's
    full-resolution norms cost ~0.1 s of a 640x512 view on the CPU). ``model`` itself is not
    changed, so it can still be trained."""
    folded = copy.deepcopy(model).eval()
    with torch.no_grad():
        for seq in folded.modules():
            if not isinstance(seq, nn.Sequential):
                continue
            for i in range(len(seq) - 1):
                conv, norm = seq[i], seq[i + 1]
                if not (isinstance(conv, _CONVS) and isinstance(norm, _NORMS)) or conv.groups != 1:
                    continue
                scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
                transposed = isinstance(conv, (nn.ConvTranspose2d, nn.ConvTranspose3d))
                # output channels: dim 0 of a convolution's weight, dim 1 of a transposed one's
                shape = [1] * conv.weight.dim()
                shape[1 if transposed else 0] = -1
                conv.weight.mul_(scale.reshape(shape))
                bias = conv.bias if conv.bias is not None else torch.zeros_like(scale)
                conv.bias = nn.Parameter((bias - norm.running_mean) * scale + norm.bias)
                seq[i + 1] = nn.Identity()
    return folded


def _as_tensor(x: Any, dtype=torch.float32) -> torch.Tensor:
    return (
        x.to(dtype) if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x), dtype=dtype)
    )


def predict_depth(
    model: RayMVSNet,
    images: Any,
    K: Any,
    cam_from_world: Any,
    depth_min: float,
    depth_max: float,
    device: str | torch.device | None = None,
    ray_chunk: int | None = None,
    min_confidence: float = 0.0,
    ray_stride: int = 1,
    feature_cache: FeatureCache | None = None,
    ncc: NccOptions | dict[str, Any] | None = None,
    depth_spacing: str | None = None,
    use_photo: bool = True,
    num_depth: int | None = None,
) -> dict[str, np.ndarray]:
    """Depth of the reference view (index 0).

    Args:
        model: a RayMVSNet (put in eval mode here).
        images: (V, 3, H, W) float in [0, 1] (or uint8 (V, H, W, 3), converted).
        K: (V, 3, 3) in pixels of these images; cam_from_world: (V, 4, 4).
        depth_min, depth_max: depth range of the reference view.
        device: where to run (default: the model's device).
        ray_chunk, min_confidence, ray_stride, feature_cache: see
            :func:`raymvs_cli.mvs.sparse_rays.predict_full_image` (0 and 1: the ray stage on
            every pixel); ray_chunk None: :data:`RAY_CHUNK` of the device type.
        ncc: refine the network's depth by an NCC search along each ray
            (:mod:`raymvs_cli.mvs.ncc_refine`; an :class:`NccOptions` or its fields as a dict);
            None: the network's depth as it is.
        depth_spacing: spacing of the coarse depth planes, "depth" or "inverse" (None: as the
            weights were trained).
        use_photo: with weights that have the photo search (``ModelConfig.photo_search``),
            run it and its gate after the ray field; False: the network stops at the ray field
            (its depth is "depth", or "depth_network" with the NCC refinement, which then takes
            the search's place). Without the photo search no difference.
        num_depth: coarse depth planes (None: as the weights were trained). The NCC
            refinement's ranges are in intervals of
            :data:`~raymvs_cli.mvs.ncc_refine.INTERVAL_PLANES` planes whatever ``num_depth``.
    Returns numpy float32 maps (H, W): "depth", "confidence", "depth_sdf", "coarse_depth",
    "coarse_confidence", "ray_start", "ray_end", and "sdf" (K, H, W); with the NCC refinement
    also "depth_network" (the depth before refinement), "ncc_score" (best NCC) and
    "ncc_refined" (bool, where the refined depth was taken); with weights that have the photo
    search (``ModelConfig.photo_search``) "depth_field" (the ray field's own depth),
    "depth_photo", "photo_score" and "photo_gate" (models/photo_search.py).
    """
    model.eval()
    dev = torch.device(device) if device is not None else next(model.parameters()).device
    inference_layout(model, dev)
    if isinstance(images, np.ndarray) and images.dtype == np.uint8:
        images = images.transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    if ray_chunk is None:
        ray_chunk = RAY_CHUNK.get(dev.type, RAY_CHUNK["cuda"])
    host = _as_tensor(images)
    digests = None
    if feature_cache is not None and host.device.type == "cpu" and dev.type != "cpu":
        # hash the host copy: the cache then never copies images back from the GPU
        digests = [FeatureCache.digest(image) for image in host]
    imgs = host.to(dev)[None]
    Kt = _as_tensor(K).to(dev)[None]
    Tt = _as_tensor(cam_from_world).to(dev)[None]
    dmin = torch.tensor([float(depth_min)], device=dev)
    dmax = torch.tensor([float(depth_max)], device=dev)
    with torch.inference_mode():
        out = predict_full_image(
            model,
            imgs,
            Kt,
            Tt,
            dmin,
            dmax,
            ray_chunk=ray_chunk,
            min_confidence=min_confidence,
            ray_stride=ray_stride,
            feature_cache=feature_cache,
            depth_spacing=depth_spacing,
            image_digests=digests,
            use_photo=use_photo,
            num_depth=num_depth,
        )
        if ncc is not None:
            options = ncc
            if not isinstance(options, NccOptions):
                options = NccOptions(**options)
            depth = out["depth"].float()
            spacing = model.spacing(depth_spacing)
            interval = hypothesis_interval(depth, dmin, dmax, INTERVAL_PLANES, spacing)
            # every pixel, also those a confidence filter discards: other views' consistency
            # checks read their depth (skipping them cost 0.011 mm on a held-out scene)
            refined, accepted, score = ncc_refine(
                imgs[0], Kt[0], Tt[0], depth[0], interval[0], options
            )
            out["depth_network"] = out["depth"]
            out["depth"] = refined[None]
            out["ncc_score"] = score[None]
            out["ncc_refined"] = accepted[None]
    result = {}
    for name, key in OUTPUT_KEYS.items():
        if key in out:
            value = out[key][0]
            result[name] = (value if value.dtype == torch.bool else value.float()).cpu().numpy()
    return result
