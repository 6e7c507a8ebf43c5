"""The dense stages' configuration: view selection, depth range, depth, filter, fusion (one
frozen dataclass each), and the NCC refinement's options."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ..core.settings import Settings
from ..models.config import DEPTH_SPACINGS

SAMPLE_MODES = ("nearest", "bilinear")


INTERVAL_PLANES = 48
"""The depth stage's refinement measures its ranges (``NccOptions.half_range``, ``min_range``) in
intervals of this many planes over the view's depth range, spaced as the network's coarse planes:
the planes of the weights its defaults were tuned with. With weights or settings of more planes
the search then reaches as far in depth as before."""


@dataclass(frozen=True)
class NccOptions:
    """The NCC search along each ray that refines the network's depth (:func:`raymvs_cli.mvs.
    ncc_refine.ncc_refine`, whose docstring explains the search); ``DepthConfig.ncc_*`` set it."""

    half_range: float = 6.0
    """Search depth d +- half_range coarse intervals (with ``range_px``: at most so many)."""
    samples: int = 33
    """Depths tried per pixel (odd: the network's depth is one of them); 33 over +-32 px is a
    step of 2 px in the most sensitive source."""
    radius: int = 3
    """NCC window radius in pixels (7x7 at 3)."""
    top: int = 2
    """Mean of this many best-scoring sources per depth (occlusions lose the others)."""
    min_score: float = 0.1
    """A peak scoring lower keeps the network's depth."""
    min_std: float = 0.01
    """Reference windows flatter than this (grey levels in [0, 1]) keep the network's depth."""
    range_px: float = 32.0
    """When > 0, each pixel searches +- this many pixels of epipolar shift in its most sensitive
    source: its half-range, in coarse intervals, is ``range_px`` over the pixels one interval
    moves the projection there, clamped to [``min_range``, ``half_range``]; 0: a fixed
    +- ``half_range`` intervals everywhere."""
    min_range: float = 2.0
    """Smallest half-range (coarse intervals) with ``range_px``: the network's own error is in
    intervals, so at high resolution (many pixels per interval) the search still covers it."""

    def __post_init__(self) -> None:
        if self.samples < 3 or self.samples % 2 == 0:
            raise ValueError(f"NccOptions.samples must be odd and >= 3, got {self.samples}")
        if not self.half_range > 0:
            raise ValueError(f"NccOptions.half_range must be positive, got {self.half_range}")
        if self.radius < 1:
            raise ValueError(f"NccOptions.radius must be >= 1, got {self.radius}")
        if self.top < 1:
            raise ValueError(f"NccOptions.top must be >= 1, got {self.top}")
        if self.range_px < 0:
            raise ValueError(f"NccOptions.range_px must be >= 0, got {self.range_px}")
        if self.range_px > 0 and not 0 < self.min_range <= self.half_range:
            raise ValueError(
                f"NccOptions.min_range must be in (0, half_range], got {self.min_range}"
            )
        if not -1.0 <= self.min_score < 1.0:
            raise ValueError(f"NccOptions.min_score must be in [-1, 1), got {self.min_score}")

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


@dataclass(frozen=True)
class ViewSelectionConfig(Settings):
    """MVSNet view selection from shared sparse points (Yao et al. 2018, Sec. 4.1)."""

    num_src: int = 4
    """Source views per reference view (MVSNet / RayMVSNet use 4 on DTU at test time)."""
    theta0: float = 5.0
    """Preferred triangulation angle in degrees."""
    sigma_small: float = 1.0
    """Gaussian width (degrees) for angles <= theta0."""
    sigma_large: float = 10.0
    """Gaussian width (degrees) for angles > theta0."""
    min_relative_score: float = 0.02
    """Sources scoring below this fraction of the reference's best source are dropped (the best
    one is always kept), so that on a sparse ring a view keeps only the neighbours it overlaps.
    0 keeps all ``num_src``."""

    def __post_init__(self) -> None:
        if self.num_src < 1:
            raise ValueError(f"ViewSelectionConfig.num_src must be >= 1, got {self.num_src}")
        if not 0.0 <= self.min_relative_score < 1.0:
            raise ValueError(
                "ViewSelectionConfig.min_relative_score must be in [0, 1), got "
                f"{self.min_relative_score}"
            )
        if self.sigma_small <= 0 or self.sigma_large <= 0:
            raise ValueError("ViewSelectionConfig: sigmas must be positive")


@dataclass(frozen=True)
class DepthRangeConfig(Settings):
    """Per-view depth range from the depths of the sparse points the view observes."""

    low_percentile: float = 1.0
    """Lower percentile of the observed point depths."""
    high_percentile: float = 99.0
    """Upper percentile of the observed point depths."""
    padding: float = 0.1
    """Each end is pushed out by this fraction of the (percentile) range..."""
    near_padding: float = 0.1
    """...the near end by this fraction."""
    min_relative_padding: float = 0.02
    """...and by at least this fraction of the median depth (flat, fronto-parallel scenes)."""
    clamp_mads: float = 6.0
    """Robust clamp: the range stays within median * exp(+-clamp_mads * MAD of log depth)..."""
    min_clamp_ratio: float = 2.0
    """...but never tighter than [median / this, median * this]."""
    near_from_projected: bool = True
    """The near end also takes the low percentile of all sparse points projecting into the
    image (foreground objects with few features of their own stay inside the range)."""
    min_points: int = 20
    """Below this many observed points a view uses the fallback (all points in front of it)."""

    def __post_init__(self) -> None:
        if not 0 <= self.low_percentile < self.high_percentile <= 100:
            raise ValueError("DepthRangeConfig: need 0 <= low_percentile < high_percentile <= 100")
        if min(self.padding, self.near_padding, self.min_relative_padding) < 0:
            raise ValueError("DepthRangeConfig: paddings must be >= 0")
        if self.clamp_mads <= 0:
            raise ValueError("DepthRangeConfig: clamp_mads must be > 0")
        if self.min_clamp_ratio < 1:
            raise ValueError("DepthRangeConfig: min_clamp_ratio must be >= 1")


@dataclass(frozen=True)
class DepthConfig(Settings):
    """Per-view depth inference: RayMVSNet, then the NCC refinement of its depth."""

    max_size: int = 1600
    """Long side of the images fed to the network, in pixels (the image size if smaller)."""
    save_png: bool = True
    """Also write colourised PNGs of depth and confidence (for inspection)."""
    ray_min_confidence: float | None = None
    """Pixels whose coarse confidence is below this keep the coarse depth and skip the ray stage
    (most of the network's time). The final confidence never exceeds the coarse one, so at the
    confidence filter's threshold (None, the default) no pixel that could pass the filter is
    skipped; 0 runs the ray stage on every pixel."""
    ray_stride: int = 5
    """Run the ray stage on every n-th pixel of every n-th row only (1/n^2 of its cost) and
    interpolate its correction of the coarse depth in between; 1: every pixel (the ``strict``
    preset). Depth edges are then refined at 1/n of the resolution; the NCC refinement that
    follows works on every pixel."""
    depth_spacing: str = "inverse"
    """Spacing of the coarse depth planes over a view's depth range at inference: "inverse"
    (uniform in 1/depth: near surfaces get finer intervals) or "depth" (uniform, as the shipped
    weights were trained)."""
    depth_planes: int = 0
    """Coarse depth planes at inference (a multiple of 4); 0: as many as the weights were
    trained with (96 for the shipped ones). More planes make the coarse depth, and the ray
    stage's samples around it, finer; the coarse stage's time grows with them. The confidence
    stays the probability mass of the depth span of 4 trained planes (a fractional number of
    planes where needed). With the shipped weights 64 planes make the held-out clouds worse
    (0.838 against 0.816 mm; RESULTS.md, entry "2026-12-25 (4c13061)")."""
    ncc_refine: bool = True
    """Refine the network's depth by a normalised cross-correlation search along each ray
    (:mod:`raymvs_cli.mvs.ncc_refine`): where the photos show texture and agree, the depth moves
    to the best-matching offset; elsewhere it stays the network's."""
    photo_search: bool = False
    """With weights that have it, run the network's own photometric search and its learned gate
    after the ray field (``models/extensions/photo_search.py``); the NCC refinement then starts
    from the gated depth. Off: the network stops at the ray field, and the NCC refinement takes
    the search's place: better clouds for less time per view (RESULTS.md, entry "2026-12-25
    (f73d3a8)")."""
    ncc_range: float = NccOptions.half_range
    """NCC refinement: search the network's depth +- at most this many coarse intervals
    (exactly so many with ``ncc_range_px = 0``), of ``ncc_refine.INTERVAL_PLANES`` (48) planes
    whatever ``depth_planes`` and the weights' planes."""
    ncc_samples: int = NccOptions.samples
    """NCC refinement: depths tried per pixel (odd)."""
    ncc_radius: int = NccOptions.radius
    """NCC refinement: window radius, in pixels of the network input (7x7 at 3)."""
    ncc_top: int = NccOptions.top
    """NCC refinement: a depth's score is the mean NCC of this many best sources."""
    ncc_min_score: float = NccOptions.min_score
    """NCC refinement: peaks scoring lower (NCC in [-1, 1]) keep the network's depth."""
    ncc_range_px: float = NccOptions.range_px
    """NCC refinement: search +- this many pixels of epipolar shift in the most sensitive
    source (each pixel's range in intervals clamped to [``ncc_min_range``, ``ncc_range``]);
    0: +- ``ncc_range`` intervals everywhere."""
    ncc_min_range: float = NccOptions.min_range
    """NCC refinement: smallest half-range, in coarse intervals, with ``ncc_range_px``."""

    def __post_init__(self) -> None:
        if self.depth_spacing not in DEPTH_SPACINGS:
            raise ValueError(
                f"DepthConfig.depth_spacing must be one of {', '.join(DEPTH_SPACINGS)}, "
                f"got {self.depth_spacing!r}"
            )
        if self.max_size < 16:
            raise ValueError(f"DepthConfig.max_size must be >= 16, got {self.max_size}")
        if self.ray_stride < 1:
            raise ValueError(f"DepthConfig.ray_stride must be >= 1, got {self.ray_stride}")
        if self.depth_planes < 0 or self.depth_planes % 4:
            raise ValueError(
                f"DepthConfig.depth_planes must be 0 or a positive multiple of 4, "
                f"got {self.depth_planes}"
            )
        try:
            self.ncc_options()
        except ValueError as exc:
            raise ValueError(f"DepthConfig: {exc}") from None
        gate = self.ray_min_confidence
        if gate is not None and not 0 <= gate <= 1:
            raise ValueError(f"DepthConfig.ray_min_confidence must be in [0, 1], got {gate}")

    def ncc_options(self) -> NccOptions | None:
        """The NCC refinement's parameters (None when ``ncc_refine`` is off)."""
        if not self.ncc_refine:
            return None
        return NccOptions(
            half_range=self.ncc_range,
            samples=self.ncc_samples,
            radius=self.ncc_radius,
            top=self.ncc_top,
            min_score=self.ncc_min_score,
            range_px=self.ncc_range_px,
            min_range=self.ncc_min_range,
        )


@dataclass(frozen=True)
class FilterConfig(Settings):
    """Confidence + geometric consistency filtering of depth maps (MVSNet Sec. 4.2, where the
    confidence test is called the photometric filter)."""

    conf_threshold: float = 0.5
    """Confidence filter: keep pixels whose network confidence (in [0, 1]) is at least this."""
    max_reproj_error: float = 1.0
    """Geometric filter: max reprojection error ref -> src -> ref, in pixels."""
    max_rel_depth_diff: float = 0.005
    """Geometric filter: max |d_reprojected - d_ref| / d_ref."""
    min_consistent: int = 3
    """Keep a pixel when at least this many sources agree (min(this, number of sources))."""
    tight_consistent: int = 2
    """...or when at least this many agree within ``tight_factor`` times both thresholds (0 =
    off): a pixel that two views confirm closely is as trustworthy as one that three confirm
    loosely (dynamic consistency checking, as in D2HC-RMVSNet, Yan et al. 2020)."""
    tight_factor: float = 0.5
    """Thresholds of the ``tight_consistent`` test, as a fraction of the two above."""
    check_sources: int = 8
    """Neighbour views whose depth maps check a pixel: the best ``check_sources`` by the view
    selection score (never fewer than the depth sources; an MVSNet pair.txt lists 10)."""
    sample_mode: str = "bilinear"
    """How the source depth is read at the projected pixel: ``bilinear`` or ``nearest``."""

    def __post_init__(self) -> None:
        if self.sample_mode not in SAMPLE_MODES:
            raise ValueError(
                f"FilterConfig.sample_mode must be one of {', '.join(SAMPLE_MODES)}, "
                f"got {self.sample_mode!r}"
            )
        if self.min_consistent < 1:
            raise ValueError("FilterConfig.min_consistent must be >= 1")
        if self.check_sources < 1:
            raise ValueError("FilterConfig.check_sources must be >= 1")
        if self.max_reproj_error <= 0 or self.max_rel_depth_diff <= 0:
            raise ValueError("FilterConfig: thresholds must be positive")
        if self.tight_consistent < 0:
            raise ValueError("FilterConfig.tight_consistent must be >= 0 (0 = off)")
        if not 0 < self.tight_factor <= 1:
            raise ValueError(
                f"FilterConfig.tight_factor must be in (0, 1], got {self.tight_factor}"
            )


@dataclass(frozen=True)
class FusionConfig(Settings):
    """Fusion of filtered depth maps into one coloured point cloud."""

    normals: bool = True
    """Estimate per-point normals from depth-map gradients (oriented towards the camera)."""
    merge: bool = False
    """Merge the copies of a surface point that several views see into one point (averaged
    position, colour and normal; a ``views`` PLY property counts them), so the cloud's size
    follows the surface, not the number of views (about 2.7x smaller with 20 views); false =
    every view's points as lifted, which scores better on per-point accuracy."""
    merge_radius: float = 1.0
    """Merge cell side, in pixel footprints (depth / focal length) of the points merged."""
    merge_max_angle: float = 60.0
    """Points whose normals differ by more than this (degrees) are not merged."""
    merge_min_views: int = 1
    """With ``merge``: drop merged points seen by fewer views than this (1 = keep all)."""
    voxel_size: float = 0.0
    """Voxel downsampling, in multiples of the median pixel footprint (depth / focal length) of
    the fused points, so the rule is scale-free; 0 = off."""
    outlier_neighbors: int = 0
    """Statistical outlier removal: neighbours per point; 0 = off."""
    outlier_std_ratio: float = 2.0
    """Statistical outlier removal: drop points whose mean neighbour distance exceeds the
    global mean by this many standard deviations."""

    def __post_init__(self) -> None:
        if self.voxel_size < 0 or self.outlier_neighbors < 0 or self.outlier_std_ratio <= 0:
            raise ValueError("FusionConfig: voxel_size, outlier_neighbors must be >= 0")
        angle_ok = 0 < self.merge_max_angle <= 180
        if self.merge_radius <= 0 or not angle_ok or self.merge_min_views < 1:
            raise ValueError(
                "FusionConfig: merge_radius must be > 0, merge_max_angle in (0, 180], "
                "merge_min_views >= 1"
            )
