"""RayMVSNet (Xi et al., CVPR 2022): learning ray-based 1D implicit fields for accurate MVS.

Steps (paper section 3), reference view at index 0 of V views:
1. FeatureUNet: per-view full-resolution features F^I and 1/4-resolution cost-volume features.
2. Coarse stage: variance cost volume over D planes -> UNet3D -> probability volume -> coarse depth,
   confidence and uncertainty; the regularised volume features F^V are kept.
3. Zero-crossing hypothesis sampling: K points on each full-resolution reference ray, uniformly in
   [d_c - delta, d_c + delta] around the (upsampled) coarse depth, delta in coarse intervals
   (plus Gaussian noise on d_c during training, section 4.4).
4. EpipolarTransformer over the views' F^I fetched at each point; point feature
   F_p = [mean(F^A), var(F^A), F^A_ref, F^V_p] (eq. 3).
5. RayField: LSTM along the ray, MLP_s -> normalised SDF per point, MLP_l -> zero crossing l;
   depth = start + l (end - start).
6. Not in the paper, with ``photo_search``: an NCC search of the photos along the ray around the
   coarse depth, and a learned gate on the ray feature c_K and the search's profile that blends
   the ray field's depth with the photometric one (models/photo_search.py).

Inputs are padded internally to a multiple of 16 pixels and outputs cropped back, so any image
size works. :meth:`RayMVSNet.forward` is the model as the paper describes it: the coarse stage on
the whole image and the ray stage on the rays it is given (all pixels by default). Inference
accelerations that change which rays run (the confidence gate, the ray stride and the
interpolation between strided rays, chunking) live in :mod:`raymvs_cli.mvs.sparse_rays`.
"""

from __future__ import annotations

import contextlib
import dataclasses

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..core.geometry import fetch_point_features, pixel_grid
from .config import DEPTH_SPACINGS, ModelConfig
from .cost_volume import (
    QUARTER,
    CostVolume,
    UNet3D,
    depth_hypotheses,
    depth_to_index,
    hypothesis_interval,
    quarter_intrinsics,
    regress_depth,
    sample_map,
)
from .epipolar_transformer import EpipolarTransformer, view_summary
from .extensions.photo_search import PhotoGate, blend_photo, photo_summary
from .extensions.ray_ncc import grey_images, ncc_point_features, pooled_grey
from .feature_unet import FeatureUNet
from .ray_field import RayField, normalized_positions, sdf_zero_crossing

PAD_MULTIPLE = 16


@dataclasses.dataclass(frozen=True)
class RayViews:
    """What the ray stage reads of the V views (reference first) of B batches.

    Attributes:
        full: (B, V, C, H, W) full-resolution features F^I.
        K, cam_from_world: (B, V, 3, 3) in pixels of the images, (B, V, 4, 4).
        depth_min, depth_max: (B,) the reference's depth range.
        grey: (B, V, 1, H, W) grey images ("grey" of :meth:`RayMVSNet.extract_features`),
            needed with ``use_ncc_feature`` and ``photo_search``.
        grey_pooled: the coarser grey images of ``ncc_scales`` by scale (the "grey/s" of
            ``extract_features``); a scale not given is pooled by the ray stage.
    """

    full: torch.Tensor
    K: torch.Tensor
    cam_from_world: torch.Tensor
    depth_min: torch.Tensor
    depth_max: torch.Tensor
    grey: torch.Tensor | None = None
    grey_pooled: dict[int, torch.Tensor] | None = None

    @classmethod
    def of_features(
        cls,
        feats: dict[str, torch.Tensor],
        K: torch.Tensor,
        cam_from_world: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
    ) -> RayViews:
        """The views of :meth:`RayMVSNet.extract_features`' output ``feats`` and cameras."""
        grey_pooled = {int(k[5:]): v for k, v in feats.items() if k.startswith("grey/")}
        return cls(
            feats["full"], K, cam_from_world, depth_min, depth_max, feats.get("grey"), grey_pooled
        )


class RayMVSNet(nn.Module):
    """The full network. See the module docstring for the steps and :meth:`forward` for I/O."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = cfg = config or ModelConfig()
        self.feature_net = FeatureUNet(
            cfg.unet_base_channels, cfg.image_channels, cfg.volume_feature_channels
        )
        self.cost_volume = CostVolume()
        self.unet3d = UNet3D(
            cfg.volume_feature_channels,
            cfg.volume_channels,
            cfg.unet3d_levels,
            cfg.unet3d_head_kernel,
        )
        if cfg.use_epipolar_transformer and cfg.use_image_feature:
            self.epipolar_transformer: EpipolarTransformer | None = EpipolarTransformer(
                cfg.image_channels, cfg.transformer_dim, cfg.transformer_ffn, cfg.transformer_layers
            )
            token_dim = cfg.transformer_dim
        else:
            self.epipolar_transformer = None
            token_dim = cfg.image_channels
        self.point_features = (
            (3 * token_dim if cfg.use_image_feature else 0)
            + (cfg.volume_channels if cfg.use_volume_feature else 0)
            + cfg.ncc_channels
        )
        self.ray_field = RayField(
            self.point_features,
            cfg.num_samples,
            cfg.lstm_hidden,
            cfg.mlp_hidden,
            cfg.ray_model,
            cfg.use_sdf_head,
        )
        self.photo_gate = PhotoGate(cfg.lstm_hidden, cfg.mlp_hidden) if cfg.photo_search else None

    @staticmethod
    def _geometry(x: torch.Tensor):
        """Context for geometric computations (plane-sweep warps and variance, ray points and
        their projections): float32 even under autocast, where bfloat16's 8-bit mantissa would
        move pixel coordinates by ~0.4 % and cancel the variance E[x^2] - E[x]^2."""
        if not torch.is_autocast_enabled(x.device.type):
            return contextlib.nullcontext()
        return torch.autocast(x.device.type, enabled=False)

    # ------------------------------------------------------------------ stages
    def extract_features(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        """images (B, V, 3, H, W), H and W multiples of 16 -> "full" (B, V, C, H, W), "quarter"
        (B, V, C_v, H/4, W/4), and with ``use_ncc_feature`` or ``photo_search`` "grey"
        (B, V, 1, H, W) and "grey/s" (B, V, 1, H/s, W/s) for the ``ncc_scales`` s > 1."""
        B, V = images.shape[:2]
        out = self.feature_net(images.flatten(0, 1))
        feats = {k: v.unflatten(0, (B, V)) for k, v in out.items()}
        if self.config.use_ncc_feature or self.config.photo_search:
            feats["grey"] = grey_images(images.float())
        for scale in self.config.ncc_scales if self.config.use_ncc_feature else ():
            if scale > 1:  # pooled once here, not for every chunk of rays
                feats[f"grey/{scale}"] = pooled_grey(feats["grey"], scale)
        return feats

    def spacing(self, depth_spacing: str | None = None) -> str:
        """The depth planes' spacing: ``depth_spacing`` ("depth" or "inverse", an inference-time
        choice: the cost volume and the ray stage work in units of the local plane interval,
        whatever the spacing) or, None, the config's (as trained)."""
        if depth_spacing is None:
            return self.config.depth_spacing
        if depth_spacing not in DEPTH_SPACINGS:
            raise ValueError(
                f"depth_spacing must be one of {DEPTH_SPACINGS}, got {depth_spacing!r}"
            )
        return depth_spacing

    def planes(self, num_depth: int | None = None) -> int:
        """D, the coarse stage's depth planes: ``num_depth`` (an inference-time choice: the 3D
        U-Net is convolutional along depth, and the ray stage and the photo search work in
        units of the planes' interval, whatever their number) or, None, the config's (as
        trained)."""
        if num_depth is None:
            return self.config.num_depth
        if num_depth < 4 or num_depth % 4:
            raise ValueError(f"num_depth must be a positive multiple of 4, got {num_depth}")
        return num_depth

    def coarse_stage(
        self,
        quarter: torch.Tensor,
        K: torch.Tensor,
        cam_from_world: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        depth_spacing: str | None = None,
        num_depth: int | None = None,
    ) -> dict[str, torch.Tensor]:
        """quarter (B, V, C, h, w); K (B, V, 3, 3) full-res; -> coarse maps "depth",
        "confidence", "std" (B, h, w), "prob" (B, D, h, w), "volume" = F^V (B, C_v, D, h, w),
        "hypotheses" (B, D); ``depth_spacing``: the planes' spacing (see :meth:`spacing`);
        ``num_depth``: D (None: the config's, as trained; see :meth:`planes`)."""
        D = self.planes(num_depth)
        hyp = depth_hypotheses(depth_min, depth_max, D, self.spacing(depth_spacing))
        with self._geometry(quarter):
            q = quarter.float()
            cost = self.cost_volume(q, quarter_intrinsics(K), cam_from_world, hyp.to(q.dtype))
        reg = self.unet3d(cost)
        # the confidence is the mass within the span of 4 trained planes, whatever D
        window = max(1.0, 4 * D / self.config.num_depth)
        out = regress_depth(reg["logits"], hyp, window)
        out["volume"] = reg["features"]
        out["hypotheses"] = hyp
        return out

    def ray_stage(
        self,
        views: RayViews,
        coarse: dict[str, torch.Tensor],
        uv: torch.Tensor,
        coarse_noise: float = 0.0,
        center: torch.Tensor | None = None,
        depth_spacing: str | None = None,
        photo: dict[str, torch.Tensor] | None = None,
        keep_ray_feature: bool = False,
        use_photo: bool = True,
    ) -> dict[str, torch.Tensor]:
        """Ray-based 1D implicit field for the reference rays through pixels ``uv``.

        Args:
            views: the views' features and cameras (:class:`RayViews`).
            coarse: output of :meth:`coarse_stage`.
            uv: (B, R, 2) reference pixel coordinates of the rays.
            coarse_noise: std of Gaussian noise added to the coarse depth, in coarse intervals.
            center: optional (B, R) sampling centres replacing the coarse depth where finite
                (training curriculum: centres near the GT depth, so the ray stage learns while
                the coarse stage is still poor).
            depth_spacing: the spacing ``coarse`` was computed with (see :meth:`spacing`).
            photo: with ``photo_search``, optionally the search's summary of these rays
                (``extensions.photo_search.profile_summary`` of the dense profile, as inference
                computes it for all pixels at once); None: computed here.
            keep_ray_feature: also return "ray_feature", c_K (B, R, C), for inference that
                fills in pixels between rays (models/sparse_rays.py).
            use_photo: False: stop at the ray field (step 5), as weights without the photo
                search; its depth is "depth".
        Returns (each (B, R) unless noted): "depth" (from l; with ``photo_search`` blended
        with the photometric depth), "depth_sdf" (zero crossing of the SDF), "l", "sdf"
        (B, R, K) or absent, "ray_start", "ray_end", "coarse_depth", "coarse_confidence",
        "interval", "confidence"; with ``photo_search`` also "depth_field" (the ray field's
        own depth), "depth_photo", "photo_score" and "photo_gate".
        """
        cfg = self.config
        full, K, cam_from_world = views.full, views.K, views.cam_from_world
        depth_min, depth_max, grey = views.depth_min, views.depth_max, views.grey
        B, V, C, H, W = full.shape
        R = uv.shape[1]
        Ks = cfg.num_samples
        maps = torch.stack([coarse["depth"], coarse["confidence"]], 1)
        d_c, conf_c = sample_map(maps.float(), uv.float()).unbind(1)  # (B, R)
        d_c = d_c.detach()
        d_coarse = d_c
        D = coarse["hypotheses"].shape[1]
        spacing = self.spacing(depth_spacing)
        interval = hypothesis_interval(d_c, depth_min, depth_max, D, spacing)
        if coarse_noise > 0:
            d_c = d_c + torch.randn_like(d_c) * coarse_noise * interval
        if center is not None:
            d_c = torch.where(torch.isfinite(center), center.to(d_c.dtype), d_c)
        delta = cfg.sample_half_range * interval
        start = torch.maximum(d_c - delta, 1e-3 * depth_min[:, None])
        end = start + 2 * delta
        x = normalized_positions(Ks, d_c)  # (1, K)
        # points are ordered (B, K, R): channels-first tensors below are (C, ..., N = B*K*R)
        depths = start.unsqueeze(1) + x.view(1, Ks, 1) * (end - start).unsqueeze(1)  # (B, K, R)

        # world points on the reference rays, and their features in each view (float32)
        with self._geometry(full):
            tokens, vmask = self._fetch_ray_features(full, K, cam_from_world, uv, depths)
        parts = []
        if tokens is not None:
            if self.epipolar_transformer is not None:
                tokens = self.epipolar_transformer(tokens, vmask)
            parts.append(view_summary(tokens, vmask))
        if cfg.use_volume_feature:
            vol = coarse["volume"]
            D, h, w = vol.shape[2:]
            zi = depth_to_index(depths, depth_min, depth_max, D, spacing)
            gx = 2 * (uv[..., 0] / QUARTER) / max(w - 1, 1) - 1
            gy = 2 * (uv[..., 1] / QUARTER) / max(h - 1, 1) - 1
            gz = 2 * zi / max(D - 1, 1) - 1
            grid = torch.stack(
                [gx.unsqueeze(1).expand_as(gz), gy.unsqueeze(1).expand_as(gz), gz], -1
            )  # (B, K, R, 3)
            with self._geometry(vol):
                vol = vol.float()
                fv = F.grid_sample(
                    vol,
                    grid.unsqueeze(1).to(vol.dtype),
                    mode="bilinear",
                    padding_mode="border",
                    align_corners=True,
                )  # (B, C_v, 1, K, R)
            parts.append(fv.squeeze(2).transpose(0, 1).reshape(fv.shape[1], -1))
        if cfg.use_ncc_feature:
            if grey is None:
                raise ValueError("use_ncc_feature: ray_stage needs the grey images")
            with self._geometry(full):
                parts += ncc_point_features(
                    cfg, grey, views.grey_pooled, K, cam_from_world, uv, depths
                )
        point_feat = torch.cat([p.to(parts[0].dtype) for p in parts], 0)  # (F, N)
        point_feat = point_feat.unflatten(1, (B, Ks, R)).transpose(1, 2).reshape(-1, Ks, B * R)

        field = self.ray_field(point_feat)
        l = field["l"].reshape(B, R)
        span = end - start
        out = {
            "l": l,
            "depth": start + l * span,
            "ray_start": start,
            "ray_end": end,
            "coarse_depth": d_coarse,
            "coarse_confidence": conf_c,
            "interval": interval,
        }
        if field["sdf"] is not None:
            sdf = field["sdf"].reshape(B, R, Ks)
            pos, found = sdf_zero_crossing(sdf.reshape(B * R, Ks), l.reshape(-1).detach())
            pos = pos.reshape(B, R)
            out["sdf"] = sdf
            out["depth_sdf"] = start + pos * span
            # agreement of the two heads, in units of the sample spacing
            gap = (pos - l).abs() * Ks
            agree = torch.exp(-0.5 * gap.square()) * found.reshape(B, R).float().clamp(min=0.25)
        else:
            out["depth_sdf"] = out["depth"]
            agree = torch.ones_like(l)
        out["confidence"] = conf_c.clamp(0, 1) * agree
        if self.photo_gate is not None and use_photo:
            if photo is None:
                if grey is None:
                    raise ValueError("photo_search: ray_stage needs the grey images")
                with self._geometry(full):
                    photo = photo_summary(
                        cfg, grey, K, cam_from_world, coarse, depth_min, depth_max, uv, spacing
                    )
            blend_photo(self.photo_gate, cfg, out, field["ray_feature"], photo, d_coarse, interval)
        if keep_ray_feature:
            out["ray_feature"] = field["ray_feature"].reshape(-1, B, R).permute(1, 2, 0)
        return out

    def _fetch_ray_features(
        self,
        full: torch.Tensor,
        K: torch.Tensor,
        cam_from_world: torch.Tensor,
        uv: torch.Tensor,
        depths: torch.Tensor,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The views' image features F^I at the points ``depths`` (B, K, R) on the reference
        rays through ``uv`` (B, R, 2): tokens (C, V, N = B*K*R) and the (V, N) validity mask,
        or (None, None) without image features."""
        if not self.config.use_image_feature:
            return None, None
        V, C = full.shape[1:3]
        T_ref = cam_from_world[:, 0]
        uv1 = torch.cat([uv, torch.ones_like(uv[..., :1])], -1)  # (B, R, 3)
        rays = uv1 @ torch.linalg.inv(K[:, 0]).transpose(1, 2)  # z = 1
        cam_pts = rays.unsqueeze(1) * depths.unsqueeze(-1)  # (B, K, R, 3)
        world_from_cam = torch.linalg.inv(T_ref)
        pts = (
            cam_pts @ world_from_cam[:, None, :3, :3].transpose(-1, -2)
            + world_from_cam[:, None, None, :3, 3]
        )
        feats, valid = [], []
        for v in range(V):
            f, m = fetch_point_features(
                full[:, v].float(), K[:, v], cam_from_world[:, v], pts, channels_last=False
            )
            feats.append(f)  # (B, C, K, R)
            valid.append(m)  # (B, K, R)
        tokens = torch.stack(feats, 2).permute(1, 2, 0, 3, 4).reshape(C, V, -1)  # (C, V, N)
        return tokens, torch.stack(valid, 0).reshape(V, -1)

    # ------------------------------------------------------------------ full forward
    @staticmethod
    def pad_images(images: torch.Tensor) -> torch.Tensor:
        """(B, V, 3, H, W) -> replicate-padded to multiples of 16 pixels (bottom and right)."""
        B, V, _, H, W = images.shape
        Hp = -(-H // PAD_MULTIPLE) * PAD_MULTIPLE
        Wp = -(-W // PAD_MULTIPLE) * PAD_MULTIPLE
        if (Hp, Wp) == (H, W):
            return images
        padded = F.pad(images.flatten(0, 1), (0, Wp - W, 0, Hp - H), mode="replicate")
        return padded.unflatten(0, (B, V))

    @staticmethod
    def coarse_maps(coarse: dict[str, torch.Tensor], H: int, W: int) -> dict[str, torch.Tensor]:
        """The coarse stage's maps cropped to an H x W image's 1/4-resolution grid:
        "coarse_depth", "coarse_confidence", "coarse_std" (B, ceil(H/4), ceil(W/4))."""
        hq, wq = -(-H // QUARTER), -(-W // QUARTER)
        return {f"coarse_{k}": coarse[k][:, :hq, :wq] for k in ("depth", "confidence", "std")}

    def forward(
        self,
        images: torch.Tensor,
        K: torch.Tensor,
        cam_from_world: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        rays: torch.Tensor | None = None,
        coarse_noise: float = 0.0,
        depth_spacing: str | None = None,
        num_depth: int | None = None,
    ) -> dict[str, torch.Tensor]:
        """Depth of the reference view (index 0).

        Args:
            images: (B, V, 3, H, W) in [0, 1]; K: (B, V, 3, 3) in pixels of these images;
            cam_from_world: (B, V, 4, 4); depth_min, depth_max: (B,).
            rays: optional (B, R) flat pixel indices (v * W + u) to evaluate; None: every pixel
                (in one pass: for large images use :mod:`raymvs_cli.mvs.sparse_rays`).
            coarse_noise: training noise on the coarse depth, in coarse intervals.
            depth_spacing: spacing of the depth planes, "depth" (uniform) or "inverse" (None:
                the config's, as trained).
            num_depth: number of depth planes (None: the config's, as trained).
        Returns:
            coarse maps at 1/4 resolution: "coarse_depth", "coarse_confidence", "coarse_std"
            (B, ceil(H/4), ceil(W/4)); and per ray (B, R) or, without ``rays``, per pixel
            (B, H, W): "depth", "depth_sdf", "confidence", "l", "ray_start", "ray_end",
            "interval", "coarse_depth_full", "coarse_confidence_full", and "sdf" ((B, R, K) or
            (B, K, H, W)).
        """
        B, V, _, H, W = images.shape
        if V < 2:
            raise ValueError(f"RayMVSNet needs a reference and at least one source view, got {V}")
        feats = self.extract_features(self.pad_images(images))
        spacing = self.spacing(depth_spacing)
        coarse = self.coarse_stage(
            feats["quarter"], K, cam_from_world, depth_min, depth_max, spacing, num_depth
        )
        out = self.coarse_maps(coarse, H, W)
        if rays is None:
            uv = pixel_grid(H, W, images.device, K.dtype).reshape(1, H * W, 2).expand(B, -1, -1)
        else:
            uv = torch.stack([rays % W, torch.div(rays, W, rounding_mode="floor")], -1).to(K.dtype)
        views = RayViews.of_features(feats, K, cam_from_world, depth_min, depth_max)
        ray_out = self.ray_stage(views, coarse, uv, coarse_noise, depth_spacing=spacing)
        ray_out["coarse_depth_full"] = ray_out.pop("coarse_depth")
        ray_out["coarse_confidence_full"] = ray_out.pop("coarse_confidence")
        if rays is None:
            ray_out = ray_maps(ray_out, H, W)
        out.update(ray_out)
        return out


def ray_maps(per_ray: dict[str, torch.Tensor], H: int, W: int) -> dict[str, torch.Tensor]:
    """Per-ray outputs of every pixel in row-major order, (B, H*W) and "sdf" (B, H*W, K), as
    maps (B, H, W) and "sdf" (B, K, H, W)."""
    out = {}
    for k, t in per_ray.items():
        B = t.shape[0]
        out[k] = t.reshape(B, H, W, -1).permute(0, 3, 1, 2) if k == "sdf" else t.reshape(B, H, W)
    return out
