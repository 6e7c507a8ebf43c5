"""Model configuration of RayMVSNet: one frozen dataclass, paper defaults, ablation switches."""

from __future__ import annotations

from dataclasses import dataclass

from ..core.settings import Settings

RAY_MODELS = ("lstm", "transformer", "avgpool", "maxpool")
DEPTH_SPACINGS = ("depth", "inverse")


@dataclass(frozen=True)
class ModelConfig(Settings):
    """RayMVSNet hyper-parameters (paper section 3 and 3.4 defaults unless noted)."""

    image_channels: int = 8
    """Channels of the full-resolution 2D feature map F^I used by the ray stage (paper: 8)."""
    volume_feature_channels: int = 16
    """Channels of the 1/4-resolution feature map that builds the coarse cost volume."""
    unet_base_channels: int = 16
    """Channels of the first encoder level of the 2D U-Net (doubled per level)."""
    num_depth: int = 48
    """D: fronto-parallel depth hypotheses of the coarse cost volume."""
    depth_spacing: str = "depth"
    """Training-time spacing of the planes: 'depth' = uniform in depth (DTU-like bounded
    scenes), 'inverse' = uniform in 1/depth. Inference may choose the other
    (``depth_spacing`` of RayMVSNet.forward, DepthConfig.depth_spacing)."""
    unet3d_levels: int = 2
    """Strided levels of the 3D U-Net: 2 (the paper's three convolutions down) or 3 (not in the
    paper: one more residual level at 1/8 of the volume's resolution, as deep as MVSNet's, so
    that the coarse depth of a surface without texture can come from farther around it)."""
    unet3d_head_kernel: int = 3
    """Kernel of the 3D U-Net's two last convolutions, out_conv and the logits, at the volume's
    full resolution: 3 (the paper's 3x3x3) or 1 (not in the paper: a per-voxel mix of the
    decoder's features, the spatial context coming from the levels below)."""
    volume_channels: int = 8
    """Channels of the regularised volume feature F^V (output of the 3D U-Net)."""
    num_samples: int = 16
    """K: points sampled on each reference ray around the coarse depth (paper: 16)."""
    sample_half_range: float = 2.0
    """delta in coarse depth intervals: samples span d_c +- delta (paper: 20 mm on DTU)."""
    transformer_layers: int = 4
    """Self-attention layers of the epipolar transformer (paper: 4)."""
    transformer_dim: int = 8
    """Token width of the epipolar transformer (the fetched 8-d features are embedded to this)."""
    transformer_ffn: int = 16
    """Hidden width of the transformer feed-forward layers."""
    lstm_hidden: int = 50
    """Hidden / cell size of the ray LSTM (paper: 50)."""
    mlp_hidden: int = 32
    """Hidden width of the 4-layer MLP_s and MLP_l heads."""
    ray_model: str = "lstm"
    """Ray aggregation: 'lstm' (paper), 'transformer', 'avgpool', 'maxpool' (Table 3)."""
    use_epipolar_transformer: bool = True
    """False: plain mean/variance of the fetched features (Table 3 'w/o epipolar transformer')."""
    use_image_feature: bool = True
    """False: drop the 2D image features from F_p ('w/o 2D image feature')."""
    use_volume_feature: bool = True
    """False: drop the trilinearly fetched F^V from F_p ('w/o 3D volume feature')."""
    use_sdf_head: bool = True
    """False: no MLP_s / SDF supervision ('w/o SDF prediction')."""
    use_ncc_feature: bool = False
    """Not in the paper: append to each ray sample's point feature the NCC of the photos there
    (models/ray_ncc.py), one parameter-free channel."""
    ncc_radius: int = 2
    """Window radius (pixels) of that NCC: (2r+1)^2 pixels."""
    ncc_scales: tuple[int, ...] = (1,)
    """Image scales of that NCC, one point-feature channel each: 1 = full resolution, s = the
    grey images averaged over s x s pixels (the window then covers s times as far; not in the
    paper). The first channel is full resolution's when 1 is listed first."""
    photo_search: bool = False
    """Not in the paper: the depth is the ray field's blended with an NCC search along the ray
    by a learned gate (models/photo_search.py)."""
    photo_half_range: float = 4.0
    """That search spans the coarse depth +- this many coarse intervals."""
    photo_samples: int = 33
    """Depths tried by the search (odd: the coarse depth is one of them)."""
    photo_radius: int = 3
    """NCC window radius of the search, pixels ((2r+1)^2 window)."""
    photo_top: int = 2
    """Sources averaged per depth (the best-scoring ones)."""
    photo_min_std: float = 0.01
    """Reference windows flatter than this (grey levels in [0, 1]) score -1."""

    def __post_init__(self) -> None:
        if self.ray_model not in RAY_MODELS:
            raise ValueError(f"ray_model must be one of {RAY_MODELS}, got {self.ray_model!r}")
        if self.depth_spacing not in DEPTH_SPACINGS:
            raise ValueError(
                f"depth_spacing must be one of {DEPTH_SPACINGS}, got {self.depth_spacing!r}"
            )
        if self.num_depth < 4 or self.num_depth % 4:
            raise ValueError(f"num_depth must be a positive multiple of 4, got {self.num_depth}")
        if self.unet3d_levels not in (2, 3):
            raise ValueError(f"unet3d_levels must be 2 or 3, got {self.unet3d_levels}")
        if self.unet3d_head_kernel not in (1, 3):
            raise ValueError(f"unet3d_head_kernel must be 1 or 3, got {self.unet3d_head_kernel}")
        if not self.ncc_scales or any(s not in (1, 2, 4, 8) for s in self.ncc_scales):
            raise ValueError(f"ncc_scales must be some of 1, 2, 4, 8, got {self.ncc_scales}")
        if len(set(self.ncc_scales)) != len(self.ncc_scales):
            raise ValueError(f"ncc_scales must not repeat a scale, got {self.ncc_scales}")
        if self.num_samples < 2:
            raise ValueError(f"num_samples must be >= 2, got {self.num_samples}")
        if self.photo_samples < 3 or self.photo_samples % 2 == 0:
            raise ValueError(f"photo_samples must be odd and >= 3, got {self.photo_samples}")
        if not self.photo_half_range > 0 or self.photo_radius < 1 or self.photo_top < 1:
            raise ValueError("photo_half_range must be > 0, photo_radius and photo_top >= 1")
        if not (self.use_image_feature or self.use_volume_feature):
            raise ValueError("at least one of use_image_feature / use_volume_feature must be on")

    @property
    def ncc_channels(self) -> int:
        """Point-feature channels of the NCC feature (0 without it)."""
        return len(self.ncc_scales) if self.use_ncc_feature else 0
