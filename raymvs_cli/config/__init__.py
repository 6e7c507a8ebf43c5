"""Configuration of the reconstruction pipeline: one frozen dataclass per stage, named presets.

Every field says what it does and its unit; why a default is what it is, with the measurements,
is in benchmarks/RESULTS.md. Configs are immutable; derive variants with ``with_overrides`` or
``with_settings`` (:mod:`raymvs_cli.core.settings`), which fail loudly on a typo::

    config = preset("default").with_overrides(max_size=1200, num_src=3)
    config = preset("default").with_settings(["max_reproj_error=2"])  # reconstruct --set

Presets (:func:`preset`):
    fast     smaller images, fewer SIFT features and sources, a looser filter (2 of 4 checking
             views agreeing), voxel downsampling.
    default  1600 px long side, 4 sources, the ray stage on every 5th pixel and row (its
             correction interpolated in between), NCC refinement of its depth (33 depths over
             +-32 px of epipolar shift, 2-6 coarse intervals, 7x7 windows, best 2 sources),
             1 px / 0.005 relative depth with 3 of 8 checking views agreeing, or 0.5 px /
             0.0025 with 2.
    strict   the ray stage on every pixel, 0.3 px / 0.001 relative depth, 3 agreeing views
             (no tighter 2-view level), higher confidence threshold, statistical outlier
             removal.

The sections live in :mod:`.sfm` (SfM) and :mod:`.mvs` (the dense stages); this module joins
them into :class:`ReconstructConfig` and names the presets.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

from ..core.settings import parse_setting, parse_value
from .mvs import (
    INTERVAL_PLANES,
    SAMPLE_MODES,
    DepthConfig,
    DepthRangeConfig,
    FilterConfig,
    FusionConfig,
    NccOptions,
    ViewSelectionConfig,
)
from .sfm import CAMERA_MODES, PRINCIPAL_POINT_REFINEMENTS, SfMConfig

__all__ = [
    "CAMERA_MODES",
    "INTERVAL_PLANES",
    "PRESETS",
    "PRINCIPAL_POINT_REFINEMENTS",
    "SAMPLE_MODES",
    "SECTIONS",
    "DepthConfig",
    "DepthRangeConfig",
    "FilterConfig",
    "FusionConfig",
    "NccOptions",
    "ReconstructConfig",
    "SfMConfig",
    "ViewSelectionConfig",
    "preset",
]

SECTIONS = ("sfm", "view_selection", "depth_range", "depth", "filter", "fusion")
"""The sections of a ReconstructConfig, in the order the stages run."""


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
        by_field = {f.name: s for s in SECTIONS for f in fields(getattr(self, s))}
        unknown = sorted(k for k in overrides if k not in by_field and k not in SECTIONS)
        if unknown:
            raise ValueError(
                f"ReconstructConfig: unknown option(s) {', '.join(unknown)}; valid options: "
                f"{', '.join(list(SECTIONS) + sorted(by_field))}"
            )
        sections = {s: overrides[s] for s in SECTIONS if s in overrides}
        per_section: dict[str, dict[str, Any]] = {}
        for key, value in overrides.items():
            if key not in SECTIONS:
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
        by_field = {f.name: f for s in SECTIONS for f in fields(getattr(self, s))}
        overrides: dict[str, Any] = {}
        for text in settings:
            key, raw = parse_setting(text)
            if key not in by_field:
                raise ValueError(
                    f"unknown setting {key!r}; valid settings: {', '.join(sorted(by_field))}"
                )
            overrides[key] = parse_value(key, raw, by_field[key].type)
        return self.with_overrides(**overrides)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (for ``summary.json``)."""
        return {s: getattr(self, s).to_dict() for s in SECTIONS}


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
