"""Configuration of the reconstruction pipeline: one frozen dataclass per stage, named presets.

Every field has a docstring-style comment and the default used by the paper / MVSNet where one
exists. Configs are immutable; derive variants with ``with_overrides``, which fails loudly on a
typo (``ValueError`` listing the valid fields)::

    config = preset("default").with_overrides(max_size=1200, num_src=3)

Presets (:func:`preset`):
    fast     smaller images, fewer SIFT features and sources, a looser filter (2 of 4 checking
             views agreeing), voxel downsampling. SfM keeps guided matching: without it a
             held-out 49-view scene had 2,989 sparse points and depth ranges that missed 28.8 %
             of its geometry (foreground objects in front of the near end).
    default  1600 px long side, 4 sources, the ray stage on every 3rd pixel and row (its
             correction interpolated in between), photometric refinement of its depth (33
             depths over +-32 px of epipolar shift, 2-6 coarse intervals, 7x7 NCC, best 2
             sources), 1 px / 0.005 relative depth with 3 of 8 checking views agreeing, or
             0.5 px / 0.0025 with 2.
             All presets refine photometrically (``photo_refine``).
    strict   the ray stage on every pixel, 0.3 px / 0.001 relative depth, 3 agreeing views
             (no tighter 2-view level), higher confidence threshold, statistical outlier
             removal.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

from .models.config import DEPTH_SPACINGS
from .photometric import RefineOptions

_CAMERA_MODES = ("auto", "per_image", "per_folder", "single")
_SAMPLE_MODES = ("nearest", "bilinear")


class _Overridable:
    """Mixin: ``with_overrides(**kw)`` that rejects unknown field names."""

    def with_overrides(self, **overrides: Any):
        valid = [f.name for f in fields(self)]  # type: ignore[arg-type]
        unknown = sorted(set(overrides) - set(valid))
        if unknown:
            raise ValueError(
                f"{type(self).__name__}: unknown option(s) {', '.join(unknown)}; "
                f"valid options: {', '.join(valid)}"
            )
        return replace(self, **overrides)  # type: ignore[type-var]


@dataclass(frozen=True)
class SfMConfig(_Overridable):
    """Structure from motion (pycolmap SIFT + incremental mapping)."""

    max_image_size: int = 1600
    """Images are downscaled to this long side for SIFT extraction (COLMAP's default is 3200)."""
    max_num_features: int = 8192
    """SIFT features per image (COLMAP default)."""
    exhaustive_max_images: int = 100
    """Exhaustive matching up to this many images, sequential matching beyond."""
    guided_matching: bool | None = True
    """Re-match each verified pair guided by its epipolar geometry (COLMAP's guided matching):
    more matches on wide baselines and dark, low-contrast photos (all 16 views of Middlebury's
    templeSparseRing register with it, 13 without), for up to twice the matching time. True:
    always; False: never; None (auto): match without it first and, only when mapping leaves
    images unregistered, match again with it and map again (the model registering more images
    is kept). On a held-out 49-view scene auto (all registered unguided) took 44.2 s of SfM
    against 80.8 s for True, but its fewer sparse points made depth ranges that missed 28 % of
    the geometry and the SfM cloud's completeness fell from 2.12 to 3.39 mm
    (benchmarks/RESULTS.md, session 5), so the default stays True."""
    sequential_overlap: int = 20
    """Sequential matching: match each image with this many following images (plus quadratic)."""
    camera_mode: str = "auto"
    """Intrinsics sharing: ``single``, ``per_folder``, ``per_image``, or ``auto``: ``single``
    when all photos share size and EXIF camera / focal length, else ``per_folder`` when each
    sub-folder does, else ``per_image`` (so any mix of cameras works)."""
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model estimated by SfM; images are undistorted to PINHOLE afterwards."""
    min_registered: int = 3
    """Fewer registered images than this is an error (multi-view stereo needs >= 3)."""
    num_threads: int = -1
    """Threads for COLMAP (-1 = all cores)."""
    seed: int = 0
    """Random seed for COLMAP's RANSAC and mapper: with a seed (>= 0) the same photos give the
    same cameras on every run on a machine (images numbered in name order, each pair's RANSAC
    seeded, the mapper on one thread; without that, runs on one 49-view scene gave cameras
    0.56 to 1.11 px (median) off the truth). -1: random, and the mapper uses ``num_threads``."""

    def __post_init__(self) -> None:
        if self.camera_mode not in _CAMERA_MODES:
            raise ValueError(
                f"SfMConfig.camera_mode must be one of {', '.join(_CAMERA_MODES)}, "
                f"got {self.camera_mode!r}"
            )
        if self.max_image_size < 64:
            raise ValueError(f"SfMConfig.max_image_size must be >= 64, got {self.max_image_size}")
        if self.min_registered < 2:
            raise ValueError("SfMConfig.min_registered must be >= 2")


@dataclass(frozen=True)
class ViewSelectionConfig(_Overridable):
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
    one is always kept). On sparse rings such as Middlebury's, only the two ring neighbours
    overlap a view; a third and fourth source that share almost nothing add noise to the cost
    volume and make the "at least 3 sources agree" filter unreachable. 0 keeps all num_src."""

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
class DepthRangeConfig(_Overridable):
    """Per-view depth range from the depths of the sparse points the view observes."""

    low_percentile: float = 1.0
    """Lower percentile of the observed point depths."""
    high_percentile: float = 99.0
    """Upper percentile of the observed point depths."""
    padding: float = 0.1
    """Each end is pushed out by this fraction of the (percentile) range."""
    min_relative_padding: float = 0.02
    """...and by at least this fraction of the median depth (flat, fronto-parallel scenes)."""
    clamp_mads: float = 6.0
    """Robust clamp: the range stays within median * exp(+-clamp_mads * MAD of log depth)..."""
    min_clamp_ratio: float = 2.0
    """...but never tighter than [median / this, median * this]."""
    min_ratio: float = 1.0
    """A range with depth_max / depth_min below this is widened to it (about its centre); 1 =
    off. Helps when SfM found very few points (a held-out 8-view synthetic scene with 48
    sparse points), but a compact object's tight range is what makes its depth precise: at 2,
    Middlebury's templeSR ranges grew from a ratio of 1.22 to 2.33 and its cloud from 102,583
    to 12,543 points."""
    near_from_projected: bool = True
    """The near end also takes the low percentile of all sparse points projecting into the
    image (foreground objects with few features of their own stay inside the range)."""
    min_points: int = 20
    """Below this many observed points a view uses the fallback (all points in front of it)."""

    def __post_init__(self) -> None:
        if not 0 <= self.low_percentile < self.high_percentile <= 100:
            raise ValueError("DepthRangeConfig: need 0 <= low_percentile < high_percentile <= 100")
        if self.padding < 0 or self.min_relative_padding < 0 or self.clamp_mads <= 0:
            raise ValueError("DepthRangeConfig: padding must be >= 0 and clamp_mads > 0")
        if self.min_clamp_ratio < 1 or self.min_ratio < 1:
            raise ValueError("DepthRangeConfig: min_clamp_ratio and min_ratio must be >= 1")


@dataclass(frozen=True)
class DepthConfig(_Overridable):
    """Per-view depth inference with RayMVSNet."""

    max_size: int = 1600
    """Long side of the images fed to the network (the image size if smaller)."""
    save_png: bool = True
    """Also write colourised PNGs of depth and confidence (for inspection)."""
    refine_min_confidence: float | None = None
    """Pixels whose coarse confidence is below this keep the coarse depth and skip the ray stage
    (most of the inference time). The final confidence never exceeds the coarse one, so at the
    photometric filter threshold (None, the default) no pixel that could pass the filter is
    skipped; 0 refines every pixel."""
    ray_stride: int = 3
    """Run the ray stage on every n-th pixel of every n-th row only (1/n^2 of its cost) and
    interpolate its correction of the coarse depth in between; 1 refines every pixel (the
    ``strict`` preset). Measured (benchmarks/RESULTS.md): at 2 the depth errors on held-out
    synthetic scenes and on real photos' sparse points equal those at 1 to within 0.3
    percentage points; at 3 those at 2 to within 0.1 points (templeSR, fountain11), and a
    held-out 49-view scene's fused cloud scored 1.991 mm overall against 1.981 at 2, with the
    reconstruction 19 % faster. Depth edges are refined at a third of the resolution."""

    num_depth: int | None = None
    """Depth planes of the coarse cost volume, the same for every view (None: chosen per view by
    ``max_rel_interval``). More planes make the coarse intervals, and with them the ray stage's
    sampling range, finer, at the cost of a proportionally slower (but small) coarse stage."""
    max_rel_interval: float | None = None
    """Without ``num_depth``: per view, enough planes that one coarse interval is at most this
    fraction of the view's (geometric-mean) depth, between the trained 48 and ``max_num_depth``;
    None (the default) keeps 48. Measured (session 4, benchmarks/RESULTS.md): 96 instead of 48
    planes improved the depth maps of wide ranges (held-out synthetic scenes: median error 47.6
    -> 35.5 mm; fountain11, range ratio 2.1: < 1 % relative error 77.5 -> 83.0 %) and hurt tight
    ones (templeSR, ratio 1.2: < 1 % 88.5 -> 80.8 %); at 0.01 the fused clouds of two held-out
    49-view scenes did not improve (overall 1.981 -> 2.057 and 1.592 -> 1.515 mm with GT
    cameras) while the depth stage took 30 % longer, so it is off by default."""
    max_num_depth: int = 96
    """Upper bound of the planes chosen by ``max_rel_interval``."""
    depth_spacing: str | None = "inverse"
    """Spacing of the coarse depth planes over a view's range at inference: "inverse" (uniform
    in 1/depth: intervals grow with the square of the depth), "log" (each interval the same
    fraction of its depth), "depth" (uniform), or None: as the weights were trained (the
    shipped ones: "depth"). The ray stage and the photometric refinement search a fixed number
    of local intervals, so in a wide range (a table in front, a floor far behind: depth ratios
    of 5-20 on the synthetic scenes) uniform planes leave the near surfaces a search coarser
    than their depth can afford. At a range's geometric-mean depth, inverse and uniform planes
    have the same interval. Measured (session 11, benchmarks/RESULTS.md; four held-out 49-view
    scenes, GT cameras, overall mm): depth 1.098 / 1.162 / 1.046 / 0.806, inverse 1.082 / 1.124
    / 0.846 / 0.805, log 1.128 / 1.137 / 0.827 / 0.806 (completeness better, accuracy a
    little worse on the first two)."""
    photo_refine: bool = True
    """Refine the network's depth by a normalised cross-correlation search along each ray
    (raymvs_cli/photometric.py): where the photos show texture and agree, the depth moves to
    the best-matching offset; elsewhere it stays the network's. Measured (benchmarks/RESULTS.md,
    session 9): two held-out 49-view DTU-like scenes' fused clouds (GT cameras) went from
    1.839 to 1.177 and from 1.453 to 1.148 mm overall, for ~0.8 s per 640x512 view (13 depths;
    33 over +-32 px since session 12, ~1.5 s)."""
    photo_range: float = RefineOptions.half_range
    """Photometric refinement: search the network's depth +- at most this many coarse
    intervals (exactly so many with ``photo_range_px = 0``)."""
    photo_samples: int = RefineOptions.samples
    """Photometric refinement: depths tried per pixel (odd)."""
    photo_radius: int = RefineOptions.radius
    """Photometric refinement: NCC window radius in pixels of the network input."""
    photo_top: int = RefineOptions.top
    """Photometric refinement: a depth's score is the mean NCC of this many best sources."""
    photo_min_ncc: float = RefineOptions.min_ncc
    """Photometric refinement: peaks scoring lower keep the network's depth."""
    photo_range_px: float = RefineOptions.range_px
    """Photometric refinement: search +- this many pixels of epipolar shift (each pixel's range
    in intervals clamped to [``photo_min_range``, ``photo_range``]); 0: +- ``photo_range``
    intervals everywhere (``--set photo_range_px=0 --set photo_range=2 --set photo_samples=25``
    is session 11's search)."""
    photo_min_range: float = RefineOptions.min_range
    """Photometric refinement: smallest half-range (coarse intervals) with ``photo_range_px``."""
    photo_prior: float = RefineOptions.prior
    """Photometric refinement: of the score's peaks, take the one highest after subtracting
    this times its squared offset (intervals) from the network's depth."""

    def __post_init__(self) -> None:
        if self.num_depth is not None and (self.num_depth < 4 or self.num_depth % 4):
            raise ValueError(
                f"DepthConfig.num_depth must be a positive multiple of 4, got {self.num_depth}"
            )
        if self.max_rel_interval is not None and self.max_rel_interval <= 0:
            raise ValueError("DepthConfig.max_rel_interval must be positive (or None)")
        if self.max_num_depth < 4 or self.max_num_depth % 4:
            raise ValueError(
                f"DepthConfig.max_num_depth must be a positive multiple of 4, got "
                f"{self.max_num_depth}"
            )
        if self.depth_spacing is not None and self.depth_spacing not in DEPTH_SPACINGS:
            raise ValueError(
                f"DepthConfig.depth_spacing must be one of {', '.join(DEPTH_SPACINGS)} (or none), "
                f"got {self.depth_spacing!r}"
            )
        if self.max_size < 16:
            raise ValueError(f"DepthConfig.max_size must be >= 16, got {self.max_size}")
        if self.ray_stride < 1:
            raise ValueError(f"DepthConfig.ray_stride must be >= 1, got {self.ray_stride}")
        try:
            self.refine_options()
        except ValueError as exc:
            raise ValueError(f"DepthConfig: {exc}") from None
        gate = self.refine_min_confidence
        if gate is not None and not 0 <= gate <= 1:
            raise ValueError(f"DepthConfig.refine_min_confidence must be in [0, 1], got {gate}")

    def refine_options(self) -> RefineOptions | None:
        """The photometric refinement's parameters (None when ``photo_refine`` is off)."""
        if not self.photo_refine:
            return None
        return RefineOptions(
            half_range=self.photo_range,
            samples=self.photo_samples,
            radius=self.photo_radius,
            top=self.photo_top,
            min_ncc=self.photo_min_ncc,
            range_px=self.photo_range_px,
            min_range=self.photo_min_range,
            prior=self.photo_prior,
        )


@dataclass(frozen=True)
class FilterConfig(_Overridable):
    """Photometric + geometric consistency filtering of depth maps (MVSNet Sec. 4.2)."""

    conf_threshold: float = 0.5
    """Photometric filter: keep pixels whose network confidence is at least this."""
    max_reproj_error: float = 1.0
    """Geometric filter: max reprojection error ref -> src -> ref, in pixels."""
    max_rel_depth_diff: float = 0.005
    """Geometric filter: max |d_reprojected - d_ref| / d_ref."""
    min_consistent: int = 3
    """Keep a pixel when at least this many sources agree (min(this, number of sources))."""
    tight_consistent: int = 2
    """...or when at least this many agree within ``tight_factor`` times both thresholds (0 =
    off): a pixel that two views confirm closely is as trustworthy as one that three confirm
    loosely (dynamic consistency checking, as in D2HC-RMVSNet, Yan et al. 2020). Measured on
    three held-out 49-view scenes with GT cameras (benchmarks/RESULTS.md, session 10), against
    the previous 1 px / 0.01 / 3 views: overall 1.177 / 1.148 / 1.352 -> 1.098 / 1.179 / 1.091
    mm, the same with 0.005 but no tight level 1.074 / 1.144 / 1.413."""
    tight_factor: float = 0.5
    """Thresholds of the ``tight_consistent`` test, as a fraction of the two above."""
    check_sources: int = 8
    """Neighbour views whose depth maps check a pixel: the best ``check_sources`` by the view
    selection score (never fewer than the depth sources; an MVSNet pair.txt lists 10). More
    views to agree with keep more correct pixels at the same thresholds: on a held-out 49-view
    synthetic scene 4 -> 10 checking views moved the fused cloud's completeness from 2.73 to
    1.82 mm and the overall score from 2.18 to 1.97 mm (benchmarks/RESULTS.md, session 4)."""
    sample_mode: str = "bilinear"
    """How the source depth is read at the projected pixel: ``bilinear`` or ``nearest``."""

    def __post_init__(self) -> None:
        if self.sample_mode not in _SAMPLE_MODES:
            raise ValueError(
                f"FilterConfig.sample_mode must be one of {', '.join(_SAMPLE_MODES)}, "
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
class FusionConfig(_Overridable):
    """Fusion of filtered depth maps into one coloured point cloud."""

    normals: bool = True
    """Estimate per-point normals from depth-map gradients (oriented towards the camera)."""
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


_SECTIONS = ("sfm", "view_selection", "depth_range", "depth", "filter", "fusion")
_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def _parse_value(key: str, raw: str, annotation: str) -> Any:
    """``raw`` as a value of a field annotated ``annotation`` (e.g. ``'float | None'``)."""
    kinds = [k.strip() for k in annotation.split("|")]
    if "None" in kinds and raw.lower() in ("none", "null"):
        return None
    kind = next(k for k in kinds if k != "None")
    word = raw.lower()
    try:
        if kind == "bool":
            if word not in _TRUE + _FALSE:
                raise ValueError
            return word in _TRUE
        if kind == "int":
            return int(raw)
        if kind == "float":
            value = float(raw)
            if value != value or value in (float("inf"), float("-inf")):
                raise ValueError
            return value
    except ValueError:
        allowed = {"bool": "true or false", "int": "an integer", "float": "a finite number"}[kind]
        none = " or none" if "None" in kinds else ""
        raise ValueError(f"{key} must be {allowed}{none}, got {raw!r}") from None
    if not raw:
        raise ValueError(f"{key} must not be empty")
    return raw


@dataclass(frozen=True)
class ReconstructConfig:
    """The whole pipeline: one sub-config per stage.

    ``with_overrides`` takes either whole sections (``depth=DepthConfig(...)``) or field names of
    any section (``max_size=800``); field names are unique across sections.
    """

    sfm: SfMConfig = field(default_factory=SfMConfig)
    view_selection: ViewSelectionConfig = field(default_factory=ViewSelectionConfig)
    depth_range: DepthRangeConfig = field(default_factory=DepthRangeConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)

    def with_overrides(self, **overrides: Any) -> ReconstructConfig:
        by_field = {f.name: s for s in _SECTIONS for f in fields(getattr(self, s))}
        unknown = sorted(k for k in overrides if k not in by_field and k not in _SECTIONS)
        if unknown:
            raise ValueError(
                f"ReconstructConfig: unknown option(s) {', '.join(unknown)}; valid options: "
                f"{', '.join(list(_SECTIONS) + sorted(by_field))}"
            )
        sections = {s: overrides[s] for s in _SECTIONS if s in overrides}
        per_section: dict[str, dict[str, Any]] = {}
        for key, value in overrides.items():
            if key not in _SECTIONS:
                per_section.setdefault(by_field[key], {})[key] = value
        for s, kw in per_section.items():
            sections[s] = sections.get(s, getattr(self, s)).with_overrides(**kw)
        return replace(self, **sections)

    def with_settings(self, settings: list[str] | tuple[str, ...]) -> ReconstructConfig:
        """``with_overrides`` from ``KEY=VALUE`` texts (the command line's ``--set``).

        Each value is read as its field's type: ``true`` / ``false`` (also 1 / 0, yes / no, on /
        off), an integer, a finite number, a word, or ``none`` where the field may be None.
        Raises ValueError with a one-line message on a malformed text, an unknown key or a value
        of the wrong type (and, from the sections' checks, on an out-of-range value).
        """
        by_field = {f.name: f for s in _SECTIONS for f in fields(getattr(self, s))}
        overrides: dict[str, Any] = {}
        for text in settings:
            key, sep, raw = text.partition("=")
            key, raw = key.strip().replace("-", "_"), raw.strip()
            if not sep or not key:
                raise ValueError(f"expected KEY=VALUE, got {text!r}")
            if key not in by_field:
                raise ValueError(
                    f"unknown setting {key!r}; valid settings: {', '.join(sorted(by_field))}"
                )
            overrides[key] = _parse_value(key, raw, str(by_field[key].type))
        return self.with_overrides(**overrides)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (for ``summary.json``)."""
        return {
            s: {f.name: getattr(getattr(self, s), f.name) for f in fields(getattr(self, s))}
            for s in _SECTIONS
        }


PRESETS: dict[str, ReconstructConfig] = {
    "fast": ReconstructConfig(
        sfm=SfMConfig(max_image_size=1000, max_num_features=4096),
        view_selection=ViewSelectionConfig(num_src=3),
        depth=DepthConfig(max_size=800),
        filter=FilterConfig(
            conf_threshold=0.3,
            max_rel_depth_diff=0.01,
            min_consistent=2,
            check_sources=4,
            sample_mode="nearest",
        ),
        fusion=FusionConfig(voxel_size=1.0),
    ),
    "default": ReconstructConfig(),
    "strict": ReconstructConfig(
        depth=DepthConfig(ray_stride=1),
        filter=FilterConfig(
            conf_threshold=0.7, max_reproj_error=0.3, max_rel_depth_diff=0.001, tight_consistent=0
        ),
        fusion=FusionConfig(outlier_neighbors=16, outlier_std_ratio=2.0),
    ),
}


def preset(name: str) -> ReconstructConfig:
    """The named preset (``fast``, ``default`` or ``strict``)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}") from None
