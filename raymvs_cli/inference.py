"""Per-view depth inference: a pure function of (views' images and cameras, weights, device).

:func:`predict_depth` takes the reference (index 0) and its sources as arrays, runs RayMVSNet under
``torch.inference_mode()`` and returns numpy maps. It holds no global state, so a distributed engine
(e.g. Ray) can call it per reference view on any worker.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from .models.cost_volume import hypothesis_interval
from .models.feature_cache import FeatureCache
from .models.raymvsnet import RayMVSNet
from .photometric import RefineOptions, refine_depth


def _as_tensor(x: Any, dtype=torch.float32) -> torch.Tensor:
    return (
        x.to(dtype) if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x), dtype=dtype)
    )


def planes_for_range(
    depth_min: float,
    depth_max: float,
    trained: int,
    max_rel_interval: float | None,
    max_planes: int,
) -> int:
    """Coarse depth planes for a depth range: enough that one interval is at most
    ``max_rel_interval`` times the range's geometric-mean depth (scale-free), never fewer than
    the ``trained`` number nor more than ``max_planes``, in multiples of 8. None: ``trained``."""
    if max_rel_interval is None:
        return int(trained)
    lo, hi = float(depth_min), float(depth_max)
    need = (hi - lo) / (max_rel_interval * math.sqrt(lo * hi)) + 1.0
    planes = 8 * math.ceil(need / 8)
    return int(min(max(planes, trained), max(max_planes, trained)))


def predict_depth(
    model: RayMVSNet,
    images: Any,
    K: Any,
    cam_from_world: Any,
    depth_min: float,
    depth_max: float,
    device: str | torch.device | None = None,
    ray_chunk: int = 1024,
    bf16: bool = False,
    min_confidence: float = 0.0,
    ray_stride: int = 1,
    num_depth: int | None = None,
    max_rel_interval: float | None = None,
    max_num_depth: int = 96,
    feature_cache: FeatureCache | None = None,
    photo_refine: RefineOptions | dict[str, Any] | None = None,
    depth_spacing: str | None = None,
) -> dict[str, np.ndarray]:
    """Depth of the reference view (index 0).

    Args:
        model: a RayMVSNet (put in eval mode here).
        images: (V, 3, H, W) float in [0, 1] (or uint8 (V, H, W, 3), converted).
        K: (V, 3, 3) in pixels of these images; cam_from_world: (V, 4, 4).
        depth_min, depth_max: depth range of the reference view.
        device: where to run (default: the model's device).
        ray_chunk: rays per chunk of the ray stage (bounds memory).
        bf16: bfloat16 autocast (faster on GPUs; on the CPU it is slower for this network).
        min_confidence: pixels whose coarse confidence is below this skip the ray stage and keep
            the coarse depth (see RayMVSNet.forward); 0 refines every pixel.
        ray_stride: ray stage on every ray_stride-th pixel and row only, the correction
            interpolated in between (see RayMVSNet.forward); 1 refines every pixel.
        num_depth: depth planes of the coarse volume (None: as trained; see RayMVSNet.forward).
        max_rel_interval, max_num_depth: without ``num_depth``, choose the planes from the depth
            range (:func:`planes_for_range`); None keeps the trained number.
        feature_cache: a :class:`~raymvs_cli.models.feature_cache.FeatureCache` shared between
            calls: an image seen before (as reference or source) reuses its 2D U-Net features.
            A memo keyed by the pixels: the result does not depend on it.
        photo_refine: refine the network's depth by an NCC search along each ray
            (:mod:`raymvs_cli.photometric`; a :class:`RefineOptions` or its fields as a dict);
            None: the network's depth as it is.
        depth_spacing: spacing of the coarse depth planes, "depth", "inverse" or "log" (None: as
            the weights were trained; see RayMVSNet.forward).
    Returns numpy float32 maps (H, W): "depth", "confidence", "depth_sdf", "coarse_depth",
    "coarse_confidence", "ray_start", "ray_end", and "sdf" (K, H, W); with ``photo_refine``
    also "depth_network" (the depth before refinement), "photo_score" (best NCC) and
    "photo_refined" (bool, where the refined depth was taken).
    """
    model.eval()
    dev = torch.device(device) if device is not None else next(model.parameters()).device
    if isinstance(images, np.ndarray) and images.dtype == np.uint8:
        images = images.transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    imgs = _as_tensor(images).to(dev)[None]
    Kt = _as_tensor(K).to(dev)[None]
    Tt = _as_tensor(cam_from_world).to(dev)[None]
    if num_depth is None and max_rel_interval is not None:
        trained = model.config.num_depth
        num_depth = planes_for_range(depth_min, depth_max, trained, max_rel_interval, max_num_depth)
    dmin = torch.tensor([float(depth_min)], device=dev)
    dmax = torch.tensor([float(depth_max)], device=dev)
    with torch.inference_mode(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
        out = model(
            imgs,
            Kt,
            Tt,
            dmin,
            dmax,
            ray_chunk=ray_chunk,
            min_confidence=min_confidence,
            ray_stride=ray_stride,
            num_depth=num_depth,
            feature_cache=feature_cache,
            depth_spacing=depth_spacing,
        )
    if photo_refine is not None:  # float32, outside autocast
        if not isinstance(photo_refine, RefineOptions):
            photo_refine = RefineOptions(**photo_refine)
        planes = num_depth or model.config.num_depth
        depth = out["depth"].float()
        spacing = model.spacing(depth_spacing)
        interval = hypothesis_interval(depth, dmin, dmax, planes, spacing)
        with torch.inference_mode():
            refined, accepted, score = refine_depth(
                imgs[0], Kt[0], Tt[0], depth[0], interval[0], photo_refine
            )
        out["depth_network"] = out["depth"]
        out["depth"] = refined[None]
        out["photo_score"] = score[None]
        out["photo_refined"] = accepted[None]
    keys = {
        "depth": "depth",
        "confidence": "confidence",
        "depth_sdf": "depth_sdf",
        "coarse_depth": "coarse_depth_full",
        "coarse_confidence": "coarse_confidence_full",
        "ray_start": "ray_start",
        "ray_end": "ray_end",
        "sdf": "sdf",
        "depth_network": "depth_network",
        "photo_score": "photo_score",
    }
    result = {}
    for name, key in keys.items():
        if key in out:
            result[name] = out[key][0].float().cpu().numpy()
    if "photo_refined" in out:
        result["photo_refined"] = out["photo_refined"][0].cpu().numpy()
    return result
