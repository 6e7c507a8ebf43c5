import dataclasses

import pytest

from raymvs_cli.config import PRESETS, DepthConfig, FilterConfig, ReconstructConfig, preset


def test_overrides_route_to_sections():
    cfg = preset("default").with_overrides(max_size=800, num_src=3, conf_threshold=0.2)
    assert cfg.depth.max_size == 800
    assert cfg.view_selection.num_src == 3
    assert cfg.filter.conf_threshold == 0.2
    assert preset("default").depth.max_size == 1600  # presets are not mutated
    cfg2 = cfg.with_overrides(depth=DepthConfig(max_size=640))
    assert cfg2.depth.max_size == 640 and cfg2.view_selection.num_src == 3


def test_typo_lists_valid_fields():
    with pytest.raises(ValueError, match="unknown option.*max_sise.*valid options.*max_size"):
        preset("default").with_overrides(max_sise=3)
    with pytest.raises(ValueError, match="valid options: conf_threshold"):
        FilterConfig().with_overrides(threshold=1)


def test_frozen_and_validated():
    with pytest.raises(dataclasses.FrozenInstanceError):
        preset("default").depth.max_size = 3  # type: ignore[misc]
    with pytest.raises(ValueError, match="sample_mode"):
        FilterConfig(sample_mode="cubic")
    with pytest.raises(ValueError, match="unknown preset 'quick'; valid presets: fast"):
        preset("quick")


def test_field_names_unique_across_sections():
    names = [k for section in ReconstructConfig().to_dict().values() for k in section]
    assert len(names) == len(set(names))
    assert set(PRESETS) == {"fast", "default", "strict"}


def test_settings_from_text_take_each_fields_type():
    cfg = preset("default").with_settings(
        [
            "max_reproj_error=2",
            "min-consistent = 2",
            "guided_matching=none",
            "save_png=off",
            "sample_mode=nearest",
            "max_rel_interval=0.01",
            "depth_spacing=inverse",
        ]
    )
    assert cfg.filter.max_reproj_error == 2.0 and isinstance(cfg.filter.max_reproj_error, float)
    assert cfg.filter.min_consistent == 2 and isinstance(cfg.filter.min_consistent, int)
    assert cfg.sfm.guided_matching is None and cfg.depth.save_png is False
    assert cfg.filter.sample_mode == "nearest" and cfg.depth.max_rel_interval == 0.01
    assert cfg.depth.depth_spacing == "inverse"
    assert preset("default").with_settings(["depth_spacing=none"]).depth.depth_spacing is None
    assert preset("default").with_settings([]) == preset("default")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("max_reproj_error", "expected KEY=VALUE"),
        ("=3", "expected KEY=VALUE"),
        ("max_reproj_eror=2", "unknown setting 'max_reproj_eror'; valid settings: camera_mode"),
        ("max_reproj_error=abc", "max_reproj_error must be a finite number, got 'abc'"),
        ("max_reproj_error=nan", "finite number"),
        ("max_reproj_error=none", "finite number"),
        ("min_consistent=2.5", "min_consistent must be an integer"),
        ("save_png=maybe", "save_png must be true or false"),
        ("max_reproj_error=-1", "thresholds must be positive"),
        ("sample_mode=cubic", "sample_mode must be one of"),
        ("depth_spacing=linear", "depth_spacing must be one of depth, inverse, log"),
        ("photo_range_px=-1", "range_px must be >= 0"),
        ("photo_prior=-0.5", "prior must be >= 0"),
        ("photo_min_range=9", "min_range must be in"),
        ("camera_mode=", "camera_mode must not be empty"),
    ],
)
def test_bad_settings_are_one_line_errors(text, message):
    with pytest.raises(ValueError, match=message) as info:
        preset("default").with_settings([text])
    assert "\n" not in str(info.value)


def test_predictor_options_carry_the_depth_spacing():
    from raymvs_cli.pipeline import predictor_options

    default = preset("default")
    assert predictor_options(default)["depth_spacing"] == default.depth.depth_spacing
    assert "depth_spacing" not in predictor_options(
        default.with_settings(["depth_spacing=none"])  # as the weights were trained
    )


def test_photometric_search_settings_reach_the_predictor():
    from raymvs_cli.pipeline import predictor_options

    refine = predictor_options(preset("default"))["photo_refine"]
    assert refine["range_px"] > 0 and refine["min_range"] <= refine["half_range"]
    fixed = ["photo_range_px=0", "photo_range=2", "photo_samples=25", "photo_prior=0.01"]
    refine = predictor_options(preset("default").with_settings(fixed))["photo_refine"]
    assert refine["range_px"] == 0 and refine["half_range"] == 2.0 and refine["samples"] == 25
    assert refine["prior"] == 0.01
