"""One override mechanism for every config (raymvs_cli/core/settings.py)."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
import torch

from raymvs_cli.config import DepthConfig, FilterConfig, SfMConfig, preset
from raymvs_cli.core.settings import Settings, parse_setting, parse_value
from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.cost_volume import UNet3D
from raymvs_cli.models.losses import LossWeights
from raymvs_cli.train import TrainConfig


@dataclass(frozen=True)
class Inner(Settings):
    weight: float = 1.0


@dataclass(frozen=True)
class Outer(Settings):
    size: tuple[int, int] = (2, 3)
    maybe: tuple[int, int] | None = None
    parts: tuple[str, ...] = ()
    count: int | None = None
    name: str = "a"
    flag: bool = False
    inner: Inner = field(default_factory=Inner)


@pytest.mark.parametrize(
    ("raw", "annotation", "value"),
    [
        ("on", "bool", True),
        ("0", "bool", False),
        ("7", "int", 7),
        ("2.5", "float", 2.5),
        ("none", "float | None", None),
        ("x", "str", "x"),
        ("4, 5", "tuple[int, int]", (4, 5)),
        ("a,b", "tuple[str, ...]", ("a", "b")),
    ],
)
def test_values_are_read_as_their_fields_type(raw, annotation, value):
    got = parse_value("key", raw, annotation)
    assert got == value and type(got) is type(value)


@pytest.mark.parametrize(
    ("raw", "annotation", "message"),
    [
        ("maybe", "bool", "key must be true or false, got 'maybe'"),
        ("2.5", "int", "key must be an integer, got '2.5'"),
        ("inf", "float", "key must be a finite number"),
        ("none", "int", "key must be an integer, got 'none'"),
        ("abc", "int | None", "key must be an integer or none"),
        ("", "str", "key must not be empty"),
    ],
)
def test_bad_values_are_one_line_errors(raw, annotation, message):
    with pytest.raises(ValueError, match=message) as info:
        parse_value("key", raw, annotation)
    assert "\n" not in str(info.value)


def test_setting_texts():
    assert parse_setting(" max-size = 800 ") == ("max_size", "800")
    for bad in ("max_size", "=3"):
        with pytest.raises(ValueError, match="expected KEY=VALUE"):
            parse_setting(bad)


def test_overrides_settings_and_saved_dicts_share_one_mechanism():
    cfg = Outer()
    assert cfg.with_overrides(count=3).count == 3
    assert cfg.with_settings(["size=4,5", "parts=x,y", "flag=yes", "count=none"]) == Outer(
        size=(4, 5), parts=("x", "y"), flag=True
    )
    for call in (lambda: cfg.with_overrides(cuont=3), lambda: cfg.with_settings(["cuont=3"])):
        with pytest.raises(ValueError, match="Outer: unknown option.s. cuont; valid options: size"):
            call()
    saved = cfg.with_overrides(maybe=(6, 7), inner=Inner(2.0)).to_dict()
    assert saved["maybe"] == [6, 7] and saved["inner"] == {"weight": 2.0}  # JSON-able
    back = Outer.from_dict(saved)
    assert back == cfg.with_overrides(maybe=(6, 7), inner=Inner(2.0))
    assert isinstance(back.size, tuple) and isinstance(back.inner, Inner)
    with pytest.raises(ValueError, match="unknown option"):
        Outer.from_dict({"nope": 1})


def test_every_config_of_the_project_uses_it():
    for cls in (SfMConfig, DepthConfig, FilterConfig, ModelConfig, TrainConfig, LossWeights):
        assert issubclass(cls, Settings), cls
    assert ModelConfig().with_settings(["num_samples=8"]).num_samples == 8
    assert TrainConfig().with_settings(["crop=128,160"]).crop == (128, 160)
    assert preset("default").with_settings(["ncc_samples=25"]).depth.ncc_samples == 25
    with pytest.raises(ValueError, match="ModelConfig: unknown option.s. num_sample;"):
        ModelConfig().with_settings(["num_sample=8"])


def test_unet3d_loads_weights_that_name_its_last_convolution_deconv0():
    net = UNet3D(4, 2)
    old = {k.replace("out_conv.", "deconv0."): v for k, v in net.state_dict().items()}
    assert any(k.startswith("deconv0.") for k in old)
    fresh = UNet3D(4, 2)
    fresh.load_state_dict(old, strict=True)
    for k, v in net.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v), k
