"""Inference over a whole image with fewer rays: confidence gate, ray stride, chunks.

Not part of the paper's model (:class:`~raymvs_cli.models.raymvsnet.RayMVSNet`): these choose
which reference rays the ray stage runs on, and fill in the others, so that a full-resolution
depth map costs a fraction of the ray stage:

1. Confidence gate: pixels whose (upsampled) coarse confidence is below ``min_confidence`` keep
   the coarse depth and confidence. The ray stage's confidence never exceeds the coarse one, so a
   confidence filter at a threshold >= ``min_confidence`` discards exactly the pixels it would
   have discarded with the ray stage run everywhere.
2. Ray stride: the ray stage runs on every ``ray_stride``-th pixel of every ``ray_stride``-th row;
   the other pixels that pass the gate take the coarse depth plus the bilinearly interpolated
   correction (final - coarse depth) of their refined neighbours, and the coarse confidence times
   the interpolated ratio final / coarse confidence (<= 1, so the gate's guarantee holds).
3. Chunks: the rays run ``ray_chunk`` at a time, so memory stays bounded at any resolution.
4. With ``photo_search``, the NCC profiles of all the rays come from whole-image warps and box
   filters (:func:`pixel_photo_summary`), the same numbers as the per-ray search of the model.

With ``min_confidence = 0`` and ``ray_stride = 1`` the result equals ``RayMVSNet.forward`` on
every pixel (to float rounding of the chunked matmuls).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..core.geometry import pixel_grid
from ..models.cost_volume import hypothesis_interval, sample_map
from ..models.extensions.photo_search import (
    blend_photo,
    mask_flat,
    ncc_profile_dense,
    photo_windows,
    profile_summary,
)
from ..models.raymvsnet import RayMVSNet, RayViews, ray_maps
from .feature_cache import FeatureCache, extract_per_view


def predict_full_image(
    model: RayMVSNet,
    images: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    ray_chunk: int = 1024,
    min_confidence: float = 0.0,
    ray_stride: int = 1,
    feature_cache: FeatureCache | None = None,
    depth_spacing: str | None = None,
    image_digests: list[str] | None = None,
    use_photo: bool = True,
    num_depth: int | None = None,
) -> dict[str, torch.Tensor]:
    """``model``'s depth of the reference view (index 0) at every pixel, with fewer rays.

    Args:
        model, images, K, cam_from_world, depth_min, depth_max, depth_spacing, num_depth: as
            ``RayMVSNet.forward`` (images (B, V, 3, H, W)).
        ray_chunk: rays per chunk of the ray stage (memory bound; ~1000 keeps the working set
            in the CPU cache).
        min_confidence: coarse confidence below which a pixel skips the ray stage (module
            docstring, step 1); its "l", "sdf", "ray_start", "ray_end" are NaN.
        ray_stride: ray stage on every ``ray_stride``-th pixel and row only (step 2); the
            interpolated pixels have NaN "l", "sdf", "ray_start", "ray_end".
        feature_cache: reuse the 2D U-Net features of images seen in earlier calls (a
            reconstruction passes each image ~5 times, as reference and as source); a memo
            keyed by the pixels: with or without it, each image's features are computed alone,
            so the result is the same bit for bit.
        image_digests: with ``feature_cache``, the views' identities for it (see
            ``FeatureCache.features``); None: digests of the padded images.
        use_photo: False: with weights that have the photo search, skip it (and its gate): the
            depth is the ray field's (``RayMVSNet.ray_stage``'s ``use_photo``).
    Returns: the keys of ``RayMVSNet.forward`` without ``rays``, as maps (B, H, W).
    """
    if ray_stride < 1:
        raise ValueError(f"ray_stride must be >= 1, got {ray_stride}")
    B, V, _, H, W = images.shape
    if V < 2:
        raise ValueError(f"RayMVSNet needs a reference and at least one source view, got {V}")
    padded = model.pad_images(images)
    if feature_cache is None:
        feats = extract_per_view(model, padded)  # the cache's values, whatever the batch
    else:
        feats = feature_cache.features(model, padded, image_digests)
    spacing = model.spacing(depth_spacing)
    coarse = model.coarse_stage(
        feats["quarter"], K, cam_from_world, depth_min, depth_max, spacing, num_depth
    )
    out = model.coarse_maps(coarse, H, W)

    uv_all = pixel_grid(H, W, images.device, K.dtype).reshape(1, H * W, 2).expand(B, -1, -1)
    todo = coarse_full = None
    if min_confidence > 0 or ray_stride > 1:
        maps = torch.stack([coarse["depth"], coarse["confidence"]], 1).float()
        coarse_full = sample_map(maps, uv_all.float())  # (B, 2, H*W)
        gate = (coarse_full[:, 1] >= min_confidence).any(0)  # (H*W,), union over the batch
        keep = gate
        if ray_stride > 1:
            grid = torch.zeros(H, W, dtype=torch.bool, device=gate.device)
            grid[::ray_stride, ::ray_stride] = True
            keep = gate & grid.reshape(-1)
        todo = keep.nonzero().squeeze(1)
        uv_all = uv_all[:, todo]
    photo = None
    use_photo = use_photo and model.config.photo_search
    if use_photo:  # every pixel's search that a ray stage or its fill reads
        photo = pixel_photo_summary(
            model, feats["grey"], K, cam_from_world, coarse, depth_min, depth_max, spacing, H, W,
            None if todo is None else gate,
        )  # fmt: skip
    fill_gate = use_photo and ray_stride > 1
    views = RayViews.of_features(feats, K, cam_from_world, depth_min, depth_max)
    chunks: dict[str, list[torch.Tensor]] = {}
    for s in range(0, uv_all.shape[1], ray_chunk):
        part_photo = None
        if photo is not None:
            at = slice(s, s + ray_chunk)
            rows = todo[at] if todo is not None else torch.arange(H * W)[at]
            part_photo = {k: v[..., rows.to(v.device)] for k, v in photo.items()}
        part = model.ray_stage(
            views,
            coarse,
            uv_all[:, s : s + ray_chunk],
            depth_spacing=spacing,
            photo=part_photo,
            keep_ray_feature=fill_gate,
            use_photo=use_photo,
        )
        for k, v in part.items():
            chunks.setdefault(k, []).append(v)
    results = {k: torch.cat(v, 1) for k, v in chunks.items()} if chunks else {}
    ray_feature = results.pop("ray_feature", None)
    if todo is not None:
        D = coarse["hypotheses"].shape[1]
        results = scatter_refined(
            model, results, todo, coarse_full, depth_min, depth_max, D, spacing, use_photo
        )
        if ray_stride > 1:
            results = interpolate_refined(results, keep, gate, ray_stride, H, W)
        if fill_gate and ray_feature is not None:
            results = gate_filled_pixels(model, results, ray_feature, todo, keep, gate,
                                         ray_stride, H, W, photo)  # fmt: skip
    results["coarse_depth_full"] = results.pop("coarse_depth")
    results["coarse_confidence_full"] = results.pop("coarse_confidence")
    out.update(ray_maps(results, H, W))
    return out


def pixel_photo_summary(
    model: RayMVSNet,
    grey: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    coarse: dict[str, torch.Tensor],
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    spacing: str,
    H: int,
    W: int,
    wanted: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """``photo_search.photo_summary`` of every pixel of the H x W image, from whole-image warps
    of the padded images grey (B, V, 1, Hp, Wp) (:func:`ncc_profile_dense`): "t", "score" (B, H*W),
    "features" (B, F, H*W) in row-major order; ``wanted`` (H*W,) bool: only these pixels are
    searched (the others score -1)."""
    cfg = model.config
    B, _, _, Hp, Wp = grey.shape
    dev = grey.device
    uv = pixel_grid(Hp, Wp, dev, torch.float32).reshape(1, Hp * Wp, 2).expand(B, -1, -1)
    d, span = photo_windows(model.config, coarse, depth_min, depth_max, spacing)(uv)  # (B, Hp*Wp)
    pixels = torch.arange(H * W, device=dev)
    at = (pixels // W) * Wp + pixels % W  # the padded image's flat index of each pixel
    valid = torch.ones(Hp * Wp, dtype=torch.bool, device=dev)
    if wanted is not None:
        valid = torch.zeros_like(valid)
        valid[at[wanted.to(dev)]] = True
    parts = []
    for b in range(B):
        scores, std_r = ncc_profile_dense(
            grey[b],
            K[b],
            cam_from_world[b],
            d[b].reshape(Hp, Wp),
            span[b].reshape(Hp, Wp),
            valid.reshape(Hp, Wp),
            cfg.photo_samples,
            cfg.photo_radius,
            cfg.photo_top,
            cfg.photo_min_std,
        )
        scores, std_r = scores.reshape(1, -1, Hp * Wp)[..., at], std_r.reshape(1, -1)[:, at]
        parts.append(profile_summary(mask_flat(scores, std_r, cfg.photo_min_std), std_r))
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def gate_filled_pixels(
    model: RayMVSNet,
    res: dict[str, torch.Tensor],
    ray_feature: torch.Tensor,
    todo: torch.Tensor,
    refined: torch.Tensor,
    gate: torch.Tensor,
    stride: int,
    H: int,
    W: int,
    photo: dict[str, torch.Tensor],
) -> dict[str, torch.Tensor]:
    """With ``photo_search`` and a ray stride: the pixels that :func:`interpolate_refined`
    filled get the photo gate too, from their own search (``photo``, (B, ..., H*W)) and the
    ray feature c_K interpolated (bilinearly, as the depth correction) from the refined grid
    pixels ``todo`` (``ray_feature`` (B, len(todo), C)); their field depth is the interpolated
    one. Pixels without a refined neighbour keep the coarse values."""
    B, _, C = ray_feature.shape
    Hg, Wg = -(-H // stride), -(-W // stride)
    feat = ray_feature.new_zeros(B, C + 1, H * W)
    feat[:, 0, todo] = 1.0
    feat[:, 1:, todo] = ray_feature.transpose(1, 2).float()
    grid = feat.reshape(B, C + 1, H, W)[:, :, ::stride, ::stride]
    size = ((Hg - 1) * stride + 1, (Wg - 1) * stride + 1)
    up = F.interpolate(grid, size=size, mode="bilinear", align_corners=True)
    up = F.pad(up, (0, max(0, W - size[1]), 0, max(0, H - size[0])), mode="replicate")
    up = up[:, :, :H, :W].reshape(B, C + 1, H * W)
    fill = (gate & ~refined & (up[:, 0] > 1e-6).all(0)).nonzero().squeeze(1)
    if len(fill) == 0:
        return res
    c_k = up[:, 1:, fill] / up[:, :1, fill]  # (B, C, M)
    d_field = res["depth_field"][:, fill].float()
    part = {"depth": d_field}
    blend_photo(
        model.photo_gate,
        model.config,
        part,
        c_k.permute(1, 0, 2).reshape(C, -1),
        {k: v[..., fill] for k, v in photo.items()},
        res["coarse_depth"][:, fill].float(),
        res["interval"][:, fill].float(),
    )
    out = dict(res)
    for key in ("depth", "depth_field", "depth_photo", "photo_score", "photo_gate"):
        out[key] = res[key].clone()
        out[key][:, fill] = part[key].to(out[key].dtype)
    return out


def interpolate_refined(
    res: dict[str, torch.Tensor],
    refined: torch.Tensor,
    gate: torch.Tensor,
    stride: int,
    H: int,
    W: int,
) -> dict[str, torch.Tensor]:
    """Spread the ray stage's correction from the refined grid pixels (``refined``, (H*W,)
    bool) to the other pixels that pass the confidence ``gate`` (H*W,): depth = coarse +
    bilinear interpolation of the refined neighbours' (depth - coarse), likewise
    ``depth_sdf``; confidence = coarse confidence x the interpolated ratio final / coarse
    confidence (<= 1, so the gate's guarantee still holds). Pixels with no refined
    neighbour keep the coarse values. ``res``: per-pixel outputs (B, H*W)."""
    B = res["depth"].shape[0]
    Hg, Wg = -(-H // stride), -(-W // stride)
    coarse = res["coarse_depth"].float()
    conf_c = res["coarse_confidence"].float()
    ratio = torch.where(
        conf_c > 0, res["confidence"].float() / conf_c.clamp(min=1e-12), torch.ones_like(conf_c)
    ).clamp(0, 1)
    keys = ["depth", "depth_sdf", *(["depth_field"] if "depth_field" in res else [])]
    fields = [*(res[k].float() - coarse for k in keys), ratio]
    n = len(fields) + 1
    w = refined.to(coarse.dtype).expand(B, -1)
    stack = torch.stack([w, *[torch.nan_to_num(f) * w for f in fields]], 1)  # (B, n, H*W)
    stack = stack.reshape(B, n, H, W)[:, :, ::stride, ::stride]  # (B, n, Hg, Wg)
    size = ((Hg - 1) * stride + 1, (Wg - 1) * stride + 1)
    up = F.interpolate(stack, size=size, mode="bilinear", align_corners=True)
    up = F.pad(up, (0, max(0, W - size[1]), 0, max(0, H - size[0])), mode="replicate")
    up = up[:, :, :H, :W].reshape(B, n, H * W)
    den = up[:, 0]
    fill = (gate & ~refined)[None] & (den > 1e-6)  # (B, H*W)
    den = den.clamp(min=1e-6)
    out = dict(res)
    for key, num, base in (
        *((k, up[:, 1 + i], coarse) for i, k in enumerate(keys)),
        ("confidence", up[:, n - 1], conf_c),
    ):
        value = base + num / den if key != "confidence" else base * (num / den).clamp(0, 1)
        out[key] = torch.where(fill, value.to(res[key].dtype), res[key])
    return out


def scatter_refined(
    model: RayMVSNet,
    refined: dict[str, torch.Tensor],
    todo: torch.Tensor,
    coarse_full: torch.Tensor,
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    num_depth: int,
    spacing: str,
    use_photo: bool = True,
) -> dict[str, torch.Tensor]:
    """Full-image ray-stage outputs (B, H*W[, K]) from those of the refined pixels ``todo``:
    the others keep the coarse depth and confidence ``coarse_full`` (B, 2, H*W) and NaN ray
    outputs; ``num_depth`` planes with ``spacing`` set their interval; ``use_photo``: the
    outputs include the photo search's."""
    cfg = model.config
    B, _, HW = coarse_full.shape
    d_c, conf_c = coarse_full.unbind(1)
    base = {
        "depth": d_c,
        "depth_sdf": d_c,
        "coarse_depth": d_c,
        "coarse_confidence": conf_c,
        "confidence": conf_c.clamp(0, 1),
        "interval": hypothesis_interval(
            d_c, depth_min.float(), depth_max.float(), num_depth, spacing
        ),
    }
    nan = d_c.new_full((B, HW), float("nan"))
    base.update(l=nan, ray_start=nan, ray_end=nan)
    if cfg.use_sdf_head:
        base["sdf"] = d_c.new_full((B, HW, cfg.num_samples), float("nan"))
    if cfg.photo_search and use_photo:
        base.update(depth_field=d_c, depth_photo=nan, photo_score=nan, photo_gate=nan)
    out = {k: v.clone() for k, v in base.items()}
    for k, v in refined.items():
        out[k] = out[k].to(v.dtype)
        out[k][:, todo] = v
    return out
