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
            "ncc_samples=25",
            "depth_spacing=depth",
        ]
    )
    assert cfg.filter.max_reproj_error == 2.0 and isinstance(cfg.filter.max_reproj_error, float)
    assert cfg.filter.min_consistent == 2 and isinstance(cfg.filter.min_consistent, int)
    assert cfg.sfm.guided_matching is None and cfg.depth.save_png is False
    assert cfg.filter.sample_mode == "nearest" and cfg.depth.ncc_samples == 25
    assert cfg.depth.depth_spacing == "depth"
    assert (
        preset("default").with_settings(["ray_min_confidence=none"]).depth.ray_min_confidence
        is None
    )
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
        ("depth_spacing=log", "depth_spacing must be one of depth, inverse, got 'log'"),
        ("depth_spacing=none", "depth_spacing must not be empty|must be one of"),
        ("ncc_range_px=-1", "range_px must be >= 0"),
        ("ncc_min_range=9", "min_range must be in"),
        ("ncc_samples=4", "samples must be odd"),
        ("ray_min_confidence=2", "ray_min_confidence must be in"),
        ("photo_prior=0.01", "unknown setting 'photo_prior'"),
        ("max_rel_interval=0.01", "unknown setting 'max_rel_interval'"),
        ("camera_mode=", "camera_mode must not be empty"),
    ],
)
def test_bad_settings_are_one_line_errors(text, message):
    with pytest.raises(ValueError, match=message) as info:
        preset("default").with_settings([text])
    assert "\n" not in str(info.value)


def test_predictor_options_carry_the_depth_spacing():
    from raymvs_cli.mvs.predictor import predictor_options

    default = preset("default")
    assert predictor_options(default)["depth_spacing"] == "inverse"
    uniform = default.with_settings(["depth_spacing=depth"])  # as the shipped weights were trained
    assert predictor_options(uniform)["depth_spacing"] == "depth"


def test_predictor_options_carry_the_number_of_planes():
    from raymvs_cli.mvs.predictor import predictor_options

    trained = preset("default").with_settings(["depth_planes=0"])
    assert "num_depth" not in predictor_options(trained)  # as the weights were trained
    assert predictor_options(trained.with_settings(["depth_planes=64"]))["num_depth"] == 64
    for bad in ("depth_planes=30", "depth_planes=-4"):
        with pytest.raises(ValueError, match="depth_planes"):
            preset("default").with_settings([bad])


def test_the_photo_search_is_off_by_default_and_reaches_the_predictor():
    from raymvs_cli.mvs.predictor import predictor_options

    # one depth path: the ray field, then the NCC refinement; the network's own search only asked
    assert predictor_options(preset("default"))["use_photo"] is False
    assert all(preset(name).depth.photo_search is False for name in ("fast", "default", "strict"))
    on = predictor_options(preset("default").with_settings(["photo_search=true"]))
    assert on["use_photo"] is True and "ncc" in on


def test_ncc_search_settings_reach_the_predictor():
    from raymvs_cli.mvs.predictor import predictor_options

    ncc = predictor_options(preset("default"))["ncc"]
    assert ncc["range_px"] > 0 and ncc["min_range"] <= ncc["half_range"]
    fixed = ["ncc_range_px=0", "ncc_range=2", "ncc_samples=25", "ncc_min_score=0.2"]
    ncc = predictor_options(preset("default").with_settings(fixed))["ncc"]
    assert ncc["range_px"] == 0 and ncc["half_range"] == 2.0 and ncc["samples"] == 25
    assert ncc["min_score"] == 0.2
    assert "ncc" not in predictor_options(preset("default").with_settings(["ncc_refine=off"]))


def test_predictor_options_gate_and_stride_follow_the_preset():
    from raymvs_cli.mvs.predictor import predictor_options

    default = predictor_options(preset("default"))
    assert default["ray_stride"] == 5
    assert default["min_confidence"] == preset("default").filter.conf_threshold
    strict = predictor_options(preset("strict"))
    assert strict["ray_stride"] == 1 and strict["min_confidence"] == 0.7
    gated = preset("default").with_settings(["ray_min_confidence=0"])
    assert predictor_options(gated)["min_confidence"] == 0.0
