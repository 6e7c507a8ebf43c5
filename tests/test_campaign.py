"""The weights a campaign stage starts from (weights_recipe/campaign.py, ``start_weights``)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch

from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.raymvsnet import RayMVSNet
from raymvs_cli.train.surgery import without_ncc_scales

ROOT = Path(__file__).resolve().parents[1]


def campaign_module():
    path = ROOT / "weights_recipe" / "campaign.py"
    spec = importlib.util.spec_from_file_location("campaign", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_stage_starts_from_the_named_stage_without_its_unused_ncc_scales(tmp_path):
    campaign = campaign_module()
    torch.manual_seed(0)
    cfg = ModelConfig(use_ncc_feature=True, ncc_scales=(1, 4))
    before = RayMVSNet(cfg)
    (tmp_path / "stage5").mkdir()
    meta = {"extra_data": [{"seed": 2027, "scenes": 48}]}
    ck = {"model": before.state_dict(), "model_config": cfg.to_dict(), "meta": meta}
    torch.save(ck, tmp_path / "stage5" / "best.pt")

    assert campaign.start_weights(tmp_path, "stage6", {}) == campaign.RECIPE_EXPORT
    plain = campaign.start_weights(tmp_path, "stage6", {"init_from": "stage5"})
    assert plain == tmp_path / "stage5" / "best.pt"

    conf = {"init_from": "stage5", "init_drop_ncc_scales": [4]}
    path = campaign.start_weights(tmp_path, "stage6", conf)
    assert path == tmp_path / "stage6" / "init.pt"
    start = torch.load(path, map_location="cpu", weights_only=True)
    assert tuple(start["model_config"]["ncc_scales"]) == (1,)
    assert start["meta"] == meta  # the data it has seen stays recorded
    # the tensors the export ships (export_campaign.py --drop-ncc-scales 4)
    shipped = without_ncc_scales(before, (4,)).state_dict()
    assert set(start["model"]) == set(shipped)
    for key, value in shipped.items():
        torch.testing.assert_close(start["model"][key], value, rtol=0, atol=0)
