"""Weight surgery (train/surgery.py): a shallower epipolar transformer from a deeper one."""

from __future__ import annotations

import pytest
import torch
from test_model import toy_batch

from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.raymvsnet import RayMVSNet
from raymvs_cli.train.surgery import first_transformer_layers, load_grown

LAYERS = "epipolar_transformer.layers."


def test_a_shallower_transformer_starts_from_the_first_layers_of_a_deeper_one():
    torch.manual_seed(0)
    deep = RayMVSNet(ModelConfig(transformer_layers=4)).eval()
    shallow = RayMVSNet(ModelConfig(transformer_layers=2, num_samples=8)).eval()
    with pytest.raises(ValueError, match="does not fit"):  # layers 2 and 3 have no place
        load_grown(shallow, deep.state_dict())
    state = first_transformer_layers(deep.state_dict(), 2)
    assert not any(k.startswith((LAYERS + "2.", LAYERS + "3.")) for k in state)
    load_grown(shallow, state)
    own = shallow.state_dict()
    assert set(own) == set(state)
    for key, value in state.items():  # every kept tensor, the first two layers included
        torch.testing.assert_close(own[key], value, rtol=0, atol=0)
    assert any(k.startswith(LAYERS + "1.") for k in own)
    # the shallower model runs (8 samples per ray) and its depths are finite
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    rays = torch.randint(0, 32 * 48, (1, 100), generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        out = shallow(images, K, T, dmin, dmax, rays=rays)
    assert bool(torch.isfinite(out["depth"]).all())


def test_keeping_no_layer_is_refused():
    with pytest.raises(ValueError, match="keep must be >= 1"):
        first_transformer_layers({}, 0)
