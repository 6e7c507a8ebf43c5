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

Inputs are padded internally to a multiple of 16 pixels and outputs cropped back, so any image
size works. The ray stage runs in chunks of rays so memory stays bounded at any resolution.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..geometry import fetch_point_features, pixel_grid
from .config import DEPTH_SPACINGS, ModelConfig
from .cost_volume import (
    CostVolume,
    UNet3D,
    depth_hypotheses,
    depth_to_index,
    hypothesis_interval,
    regress_depth,
)
from .epipolar_transformer import EpipolarTransformer, view_summary
from .feature_cache import FeatureCache
from .feature_unet import FeatureUNet
from .ray_field import RayField, normalized_positions, sdf_zero_crossing

PAD_MULTIPLE = 16
QUARTER = 4


def quarter_intrinsics(K: torch.Tensor) -> torch.Tensor:
    """K (..., 3, 3) of the full image -> K of the 1/4 feature map (pixel i <-> full pixel 4i)."""
    S = torch.diag(K.new_tensor([1.0 / QUARTER, 1.0 / QUARTER, 1.0]))
    return S @ K


def sample_map(maps: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of 1/4-res maps (B, C, h, w) at full-res pixels uv (B, R, 2) -> (B, C, R).

    Border padding: full-res pixels beyond the last coarse centre take the edge value.
    """
    B, C, h, w = maps.shape
    x = uv[..., 0] / QUARTER
    y = uv[..., 1] / QUARTER
    grid = torch.stack([2 * x / max(w - 1, 1) - 1, 2 * y / max(h - 1, 1) - 1], -1)
    out = F.grid_sample(
        maps,
        grid.unsqueeze(1).to(maps.dtype),
        mode="bilinear",
        padding_mode="border",
        align_corners=True,
    )
    return out.squeeze(2)


class RayMVSNet(nn.Module):
    """The full network. See the module docstring for the steps and :meth:`forward` for I/O."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = cfg = config or ModelConfig()
        self.feature_net = FeatureUNet(
            cfg.unet_base_channels, cfg.image_channels, cfg.volume_feature_channels
        )
        self.cost_volume = CostVolume()
        self.unet3d = UNet3D(cfg.volume_feature_channels, cfg.volume_channels)
        if cfg.use_epipolar_transformer and cfg.use_image_feature:
            self.epipolar_transformer: EpipolarTransformer | None = EpipolarTransformer(
                cfg.image_channels, cfg.transformer_dim, cfg.transformer_ffn, cfg.transformer_layers
            )
            token_dim = cfg.transformer_dim
        else:
            self.epipolar_transformer = None
            token_dim = cfg.image_channels
        self.point_features = (3 * token_dim if cfg.use_image_feature else 0) + (
            cfg.volume_channels if cfg.use_volume_feature else 0
        )
        self.ray_field = RayField(
            self.point_features,
            cfg.num_samples,
            cfg.lstm_hidden,
            cfg.mlp_hidden,
            cfg.ray_model,
            cfg.use_sdf_head,
        )
        self.geometry_autocast = False
        """True: under autocast, the plane-sweep warps and variance, the ray points and their
        projections run in the autocast dtype too. bfloat16 has 8 bits of mantissa: world points
        and pixel coordinates lose ~0.4 % (1-2 px at 320 px, a fifth of a coarse interval), and
        the variance E[x^2] - E[x]^2 cancels. False (default): that geometry runs in float32,
        as it does without autocast (CPU inference), and only the networks' layers use bf16.
        True reproduces training runs made before this switch existed (the shipped phase 1)."""

    def _geometry(self, x: torch.Tensor):
        """Context for geometric computations: float32 even under autocast (see above)."""
        if self.geometry_autocast or not torch.is_autocast_enabled(x.device.type):
            return contextlib.nullcontext()
        return torch.autocast(x.device.type, enabled=False)

    def _geo(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` as the geometric computations take it (float32 unless geometry_autocast)."""
        return x if self.geometry_autocast else x.float()

    # ------------------------------------------------------------------ stages
    def extract_features(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        """images (B, V, 3, H, W), H and W multiples of 16 -> "full" (B, V, C, H, W), "quarter"
        (B, V, C_v, H/4, W/4)."""
        B, V = images.shape[:2]
        out = self.feature_net(images.flatten(0, 1))
        return {k: v.unflatten(0, (B, V)) for k, v in out.items()}

    def spacing(self, depth_spacing: str | None = None) -> str:
        """The depth planes' spacing: ``depth_spacing`` (one of DEPTH_SPACINGS, an inference-time
        override: the cost volume and the ray stage work in units of the local plane interval,
        whatever the spacing) or, None, the config's (as trained)."""
        if depth_spacing is None:
            return self.config.depth_spacing
        if depth_spacing not in DEPTH_SPACINGS:
            raise ValueError(
                f"depth_spacing must be one of {DEPTH_SPACINGS}, got {depth_spacing!r}"
            )
        return depth_spacing

    def coarse_stage(
        self,
        quarter: torch.Tensor,
        K: torch.Tensor,
        cam_from_world: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        num_depth: int | None = None,
        depth_spacing: str | None = None,
    ) -> dict[str, torch.Tensor]:
        """quarter (B, V, C, h, w); K (B, V, 3, 3) full-res; -> coarse maps (B, h, w), "prob"
        (B, D, h, w), "volume" = F^V (B, C_v, D, h, w), "hypotheses" (B, D). ``num_depth``
        overrides the config's number of depth planes D (inference only: the 3D U-Net is
        convolutional in depth, and the ray stage reads D from "hypotheses"); likewise
        ``depth_spacing`` the planes' spacing (see :meth:`spacing`)."""
        cfg = self.config
        D = cfg.num_depth if num_depth is None else int(num_depth)
        if D < 4 or D % 4:
            raise ValueError(f"num_depth must be a positive multiple of 4, got {D}")
        hyp = depth_hypotheses(depth_min, depth_max, D, self.spacing(depth_spacing))
        with self._geometry(quarter):
            q = self._geo(quarter)
            cost = self.cost_volume(q, quarter_intrinsics(K), cam_from_world, hyp.to(q.dtype))
        reg = self.unet3d(cost)
        out = regress_depth(reg["logits"], hyp)
        out["volume"] = reg["features"]
        out["hypotheses"] = hyp
        return out

    def ray_stage(
        self,
        full: torch.Tensor,
        K: torch.Tensor,
        cam_from_world: torch.Tensor,
        coarse: dict[str, torch.Tensor],
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        uv: torch.Tensor,
        coarse_noise: float = 0.0,
        center: torch.Tensor | None = None,
        depth_spacing: str | None = None,
    ) -> dict[str, torch.Tensor]:
        """Ray-based 1D implicit field for the reference rays through pixels ``uv``.

        Args:
            full: (B, V, C, H, W) full-resolution features F^I.
            K, cam_from_world: (B, V, 3, 3), (B, V, 4, 4).
            coarse: output of :meth:`coarse_stage`.
            depth_min, depth_max: (B,).
            uv: (B, R, 2) reference pixel coordinates of the rays.
            coarse_noise: std of Gaussian noise added to the coarse depth, in coarse intervals.
            center: optional (B, R) sampling centres replacing the coarse depth where finite
                (training curriculum: centres near the GT depth, so the ray stage learns while
                the coarse stage is still poor).
            depth_spacing: the spacing ``coarse`` was computed with (see :meth:`spacing`).
        Returns (each (B, R) unless noted): "depth" (from l), "depth_sdf" (zero crossing of the
        SDF), "l", "sdf" (B, R, K) or absent, "ray_start", "ray_end", "coarse_depth",
        "coarse_confidence", "interval", "confidence".
        """
        cfg = self.config
        B, V, C, H, W = full.shape
        R = uv.shape[1]
        Ks = cfg.num_samples
        maps = torch.stack([coarse["depth"], coarse["confidence"], coarse["std"]], 1)
        d_c, conf_c, std_c = sample_map(maps.float(), uv.float()).unbind(1)  # (B, R)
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
        if cfg.uncertainty_widening > 0:
            delta = torch.maximum(delta, cfg.uncertainty_widening * std_c.detach())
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
                vol = self._geo(vol)
                fv = F.grid_sample(
                    vol,
                    grid.unsqueeze(1).to(vol.dtype),
                    mode="bilinear",
                    padding_mode="border",
                    align_corners=True,
                )  # (B, C_v, 1, K, R)
            parts.append(fv.squeeze(2).transpose(0, 1).reshape(fv.shape[1], -1))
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
                self._geo(full[:, v]), K[:, v], cam_from_world[:, v], pts, channels_last=False
            )
            feats.append(f)  # (B, C, K, R)
            valid.append(m)  # (B, K, R)
        tokens = torch.stack(feats, 2).permute(1, 2, 0, 3, 4).reshape(C, V, -1)  # (C, V, N)
        return tokens, torch.stack(valid, 0).reshape(V, -1)

    # ------------------------------------------------------------------ full forward
    def forward(
        self,
        images: torch.Tensor,
        K: torch.Tensor,
        cam_from_world: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        rays: torch.Tensor | None = None,
        coarse_noise: float = 0.0,
        ray_chunk: int = 1024,
        min_confidence: float = 0.0,
        ray_stride: int = 1,
        num_depth: int | None = None,
        feature_cache: FeatureCache | None = None,
        depth_spacing: str | None = None,
    ) -> dict[str, torch.Tensor]:
        """Depth of the reference view (index 0).

        Args:
            images: (B, V, 3, H, W) in [0, 1]; K: (B, V, 3, 3) in pixels of these images;
            cam_from_world: (B, V, 4, 4); depth_min, depth_max: (B,).
            rays: optional (B, R) flat pixel indices (v * W + u) to evaluate instead of every pixel.
            coarse_noise: training noise on the coarse depth, in coarse intervals.
            ray_chunk: rays per chunk of the ray stage (memory bound; ~1000 keeps the working set
                in the CPU cache).
            min_confidence: full-image mode only: pixels whose coarse confidence is below this skip
                the ray stage and keep the coarse depth, with confidence = coarse confidence and
                NaN "l", "sdf", "ray_start", "ray_end". The final confidence never exceeds the
                coarse one, so a photometric filter at a threshold >= this value discards exactly
                the same pixels as with the full ray stage.
            ray_stride: full-image mode only: run the ray stage on every ``ray_stride``-th pixel
                of every ``ray_stride``-th row (1/stride^2 of the rays) and give the other pixels
                the coarse depth plus the bilinearly interpolated ray-stage correction of their
                refined neighbours (and the coarse confidence times their interpolated agreement
                factor; NaN "l", "sdf", ...). A speed / detail trade-off (reconstruct uses 2).
            num_depth: depth planes of the coarse volume (None: the config's, as trained); more
                planes make the coarse intervals, and the ray stage's sampling range with them,
                finer.
            feature_cache: reuse the 2D U-Net features of images seen in earlier calls (a
                reconstruction passes each image ~5 times, as reference and as source).
            depth_spacing: spacing of the depth planes, "depth" (uniform), "inverse" or "log"
                (None: the config's, as trained); an inference-time choice like ``num_depth``.
        Returns:
            coarse maps at 1/4 resolution: "coarse_depth", "coarse_confidence", "coarse_std"
            (B, ceil(H/4), ceil(W/4)); and per ray (B, R) or per pixel (B, H, W): "depth",
            "depth_sdf", "confidence", "l", "ray_start", "ray_end", "coarse_depth_full",
            "coarse_confidence_full", and "sdf" ((B, R, K) or (B, K, H, W)).
        """
        B, V, _, H, W = images.shape
        if V < 2:
            raise ValueError(f"RayMVSNet needs a reference and at least one source view, got {V}")
        Hp = -(-H // PAD_MULTIPLE) * PAD_MULTIPLE
        Wp = -(-W // PAD_MULTIPLE) * PAD_MULTIPLE
        if (Hp, Wp) != (H, W):
            images = F.pad(images.flatten(0, 1), (0, Wp - W, 0, Hp - H), mode="replicate")
            images = images.unflatten(0, (B, V))
        if feature_cache is None:
            feats = self.extract_features(images)
        else:
            feats = feature_cache.features(self, images)
        spacing = self.spacing(depth_spacing)
        coarse = self.coarse_stage(
            feats["quarter"], K, cam_from_world, depth_min, depth_max, num_depth, spacing
        )
        hq, wq = -(-H // QUARTER), -(-W // QUARTER)
        out = {
            "coarse_depth": coarse["depth"][:, :hq, :wq],
            "coarse_confidence": coarse["confidence"][:, :hq, :wq],
            "coarse_std": coarse["std"][:, :hq, :wq],
        }
        full = feats["full"]
        if rays is not None:
            uv = torch.stack([rays % W, torch.div(rays, W, rounding_mode="floor")], -1)
            ray_out = self.ray_stage(
                full,
                K,
                cam_from_world,
                coarse,
                depth_min,
                depth_max,
                uv.to(K.dtype),
                coarse_noise,
                depth_spacing=spacing,
            )
            ray_out["coarse_depth_full"] = ray_out.pop("coarse_depth")
            ray_out["coarse_confidence_full"] = ray_out.pop("coarse_confidence")
            out.update(ray_out)
            return out
        uv_all = pixel_grid(H, W, images.device, K.dtype).reshape(1, H * W, 2).expand(B, -1, -1)
        if ray_stride < 1:
            raise ValueError(f"ray_stride must be >= 1, got {ray_stride}")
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
        chunks: dict[str, list[torch.Tensor]] = {}
        for s in range(0, uv_all.shape[1], ray_chunk):
            part = self.ray_stage(
                full,
                K,
                cam_from_world,
                coarse,
                depth_min,
                depth_max,
                uv_all[:, s : s + ray_chunk],
                coarse_noise,
                depth_spacing=spacing,
            )
            for k, v in part.items():
                chunks.setdefault(k, []).append(v)
        results = {k: torch.cat(v, 1) for k, v in chunks.items()} if chunks else {}
        if todo is not None:
            D = coarse["hypotheses"].shape[1]
            results = self._scatter_refined(
                results, todo, coarse_full, depth_min, depth_max, D, spacing
            )
            if ray_stride > 1:
                results = self._interpolate_refined(results, keep, gate, ray_stride, H, W)
        for k, t in results.items():
            if k == "sdf":
                out[k] = t.reshape(B, H, W, -1).permute(0, 3, 1, 2)
            else:
                out[k if k not in ("coarse_depth", "coarse_confidence") else k + "_full"] = (
                    t.reshape(B, H, W)
                )
        return out

    @staticmethod
    def _interpolate_refined(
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
        neighbour keep the coarse values."""
        B = res["depth"].shape[0]
        Hg, Wg = -(-H // stride), -(-W // stride)
        coarse = res["coarse_depth"].float()
        conf_c = res["coarse_confidence"].float()
        ratio = torch.where(
            conf_c > 0, res["confidence"].float() / conf_c.clamp(min=1e-12), torch.ones_like(conf_c)
        ).clamp(0, 1)
        fields = [res["depth"].float() - coarse, res["depth_sdf"].float() - coarse, ratio]
        w = refined.to(coarse.dtype).expand(B, -1)
        stack = torch.stack([w, *[torch.nan_to_num(f) * w for f in fields]], 1)  # (B, 4, H*W)
        stack = stack.reshape(B, 4, H, W)[:, :, ::stride, ::stride]  # (B, 4, Hg, Wg)
        size = ((Hg - 1) * stride + 1, (Wg - 1) * stride + 1)
        up = F.interpolate(stack, size=size, mode="bilinear", align_corners=True)
        up = F.pad(up, (0, max(0, W - size[1]), 0, max(0, H - size[0])), mode="replicate")
        up = up[:, :, :H, :W].reshape(B, 4, H * W)
        den = up[:, 0]
        fill = (gate & ~refined)[None] & (den > 1e-6)  # (B, H*W)
        den = den.clamp(min=1e-6)
        out = dict(res)
        for key, num, base in (
            ("depth", up[:, 1], coarse),
            ("depth_sdf", up[:, 2], coarse),
            ("confidence", up[:, 3], conf_c),
        ):
            value = base + num / den if key != "confidence" else base * (num / den).clamp(0, 1)
            out[key] = torch.where(fill, value.to(res[key].dtype), res[key])
        return out

    def _scatter_refined(
        self,
        refined: dict[str, torch.Tensor],
        todo: torch.Tensor,
        coarse_full: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        num_depth: int,
        spacing: str,
    ) -> dict[str, torch.Tensor]:
        """Full-image ray-stage outputs (B, H*W[, K]) from the refined pixels ``todo``: the
        others keep the coarse depth and confidence ``coarse_full`` (B, 2, H*W) (see
        ``min_confidence`` in forward); ``num_depth`` planes with ``spacing`` set their
        interval."""
        cfg = self.config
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
        out = {k: v.clone() for k, v in base.items()}
        for k, v in refined.items():
            out[k] = out[k].to(v.dtype)
            out[k][:, todo] = v
        return out
