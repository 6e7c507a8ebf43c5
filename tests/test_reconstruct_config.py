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
