"""Weight surgery (train/surgery.py): a shallower epipolar transformer from a deeper one, and a
cheaper coarse stage from the trained one."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from test_model import toy_batch

from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.cost_volume import UNet3D
from raymvs_cli.models.losses import raymvsnet_loss
from raymvs_cli.models.raymvsnet import RayMVSNet
from raymvs_cli.train.surgery import first_transformer_layers, lighter_coarse_stage, load_grown

LAYERS = "epipolar_transformer.layers."


def trained(model: RayMVSNet) -> RayMVSNet:
    with torch.no_grad():  # weights unlike their initial values everywhere
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model.eval()


def test_the_lighter_coarse_stage_keeps_the_most_weighted_feature_channels():
    torch.manual_seed(0)
    model = trained(RayMVSNet(ModelConfig(num_depth=16)))
    with torch.no_grad():  # channels 3 and 11 matter most to the 3D U-Net's first convolution
        model.unet3d.conv0[0].weight[:, [3, 11]] *= 10
    cfg = dataclasses.replace(model.config, volume_feature_channels=2, unet3d_head_kernel=1)
    light = RayMVSNet(cfg).eval()
    load_grown(light, lighter_coarse_stage(model.state_dict(), 2, 1))
    images = toy_batch(H=32, W=48)[0][0]
    with torch.inference_mode():
        full = model.feature_net(images)["quarter"]
        kept = light.feature_net(images)["quarter"]
    torch.testing.assert_close(kept, full[:, [3, 11]])
    torch.testing.assert_close(
        light.unet3d.conv0[0].weight, model.unet3d.conv0[0].weight[:, [3, 11]]
    )
    # the cheaper network runs and trains
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    light.train()
    rays = torch.randint(0, 32 * 48, (1, 64), generator=torch.Generator().manual_seed(1))
    out = light(images, K, T, dmin, dmax, rays=rays, coarse_noise=0.5)
    gt_rays, gt_coarse = torch.full((1, 64), 5.0), torch.full((1, 8, 12), 5.0)
    raymvsnet_loss(out, gt_rays, gt_coarse, dmax - dmin)["total"].backward()
    assert light.unet3d.logits.weight.grad is not None
    with pytest.raises(ValueError, match="not more"):
        lighter_coarse_stage(model.state_dict(), 32, 3)


def test_a_1x1x1_head_is_the_sum_of_the_3x3x3_taps_where_the_features_are_constant():
    torch.manual_seed(0)
    unet = UNet3D(16, 8, levels=2).eval()
    light = UNet3D(16, 8, levels=2, head_kernel=1).eval()
    state = {f"unet3d.{k}": v for k, v in unet.state_dict().items()}
    light.load_state_dict(
        {k[len("unet3d.") :]: v for k, v in lighter_coarse_stage(state, 16, 1).items()}
    )
    assert light.logits.weight.shape == (1, 8, 1, 1, 1)
    x = torch.rand(1, 8, 1, 1, 1).expand(1, 8, 8, 8, 8).contiguous()  # a constant feature
    with torch.inference_mode():
        a, b = unet.out_conv(x), light.out_conv(x)
        torch.testing.assert_close(a[..., 1:-1, 1:-1, 1:-1], b[..., 1:-1, 1:-1, 1:-1])
        a, b = unet.logits(x), light.logits(x)
        torch.testing.assert_close(a[..., 1:-1, 1:-1, 1:-1], b[..., 1:-1, 1:-1, 1:-1])
    with pytest.raises(ValueError, match="head_kernel"):
        UNet3D(16, 8, head_kernel=5)
    with pytest.raises(ValueError, match="unet3d_head_kernel"):
        ModelConfig(unet3d_head_kernel=2)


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
