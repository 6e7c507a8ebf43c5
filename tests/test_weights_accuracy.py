"""Accuracy of the shipped weights on a held-out synthetic scene (a regression test that can fail).

The scene is rendered here: seed 106 (not a training, validation or benchmark seed), photo
textures held out from training, DTU-like millimetre scale, 320x256. The network alone (no NCC
refinement) must keep the shares of pixels near the GT depth it reached when the weights
shipped (a few points of margin): the final depth within 0.1 coarse interval (the gated photo
search's precision) and within 1 interval, and the ray field's depth within 1 interval; the
final depth must be far more often precise than the coarse one and the ray field more often
within an interval: the ray stage has to earn its cost. Retrain or change the model, and this
says whether the network still sees as well.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

from raymvs_cli.models.cost_volume import hypothesis_interval
from raymvs_cli.mvs.inference import predict_depth
from raymvs_cli.synthetic.dataset import seen_scene_seeds
from raymvs_cli.synthetic.generate import SynthConfig, generate_scene
from raymvs_cli.weights import load_weights

SEED = 106
FLOORS = {
    # (map, share within this many coarse intervals): the shipped weights' share minus ~3 points
    ("depth", 0.1): 0.12,  # the shipped weights: 0.155
    ("depth", 1.0): 0.66,  # 0.690
    ("depth_field", 1.0): 0.66,  # 0.688; the coarse depth 0.637
}
"""Floors of the network-only depths' shares (keys absent from the output are skipped), in
intervals of the shipped weights' 96 coarse planes (8.6 mm here)."""
PRECISE_GAIN = 1.15
"""The final depth's share within 0.1 interval must be this many times the coarse depth's
(the shipped weights: 1.36x, 0.155 against 0.114)."""
FIELD_GAIN = 0.02
"""The ray field's share within 1 interval must exceed the coarse depth's by this much."""


@lru_cache(maxsize=1)
def shipped_depth():
    scene = generate_scene(
        SEED,
        SynthConfig(
            views=6, width=320, height=256, texture_split="test", scale_range=(1.0, 1.0),
            supersample=1,
        ),
    )  # fmt: skip
    model, meta = load_weights()
    ref = 0
    ids = [ref, *(j for j, _ in scene.pairs[ref][:4])]
    v = scene.views[ref]
    out = predict_depth(
        model,
        np.stack([scene.images[i] for i in ids]),
        np.stack([scene.views[i].K for i in ids]),
        np.stack([scene.views[i].cam_from_world for i in ids]),
        v.depth_min,
        v.depth_max,
        ray_stride=2,
        depth_spacing="inverse",
    )
    gt = scene.depths[ref]
    interval = hypothesis_interval(
        torch.from_numpy(gt),
        torch.tensor([v.depth_min]),
        torch.tensor([v.depth_max]),
        model.config.num_depth,
        "inverse",
    ).numpy()
    return out, gt, interval, meta


def share_within(depth: np.ndarray, gt: np.ndarray, interval: np.ndarray, t: float) -> float:
    """Share of the pixels with GT whose depth is within ``t`` coarse intervals of it."""
    m = gt > 0
    return float(np.mean(np.abs(depth[m] - gt[m]) / interval[m] < t))


def test_the_seed_is_held_out_of_the_shipped_weights_data():
    meta = load_weights()[1]
    data = meta.get("recipe_config", {}).get("data", {})
    assert data.get("train_scenes") and data.get("val_scenes")  # the recipe's data is recorded
    seen = seen_scene_seeds(data, meta.get("extra_training_data", []))
    assert SEED not in seen and SEED not in (102, 103, 104, 105)


def test_shipped_weights_see_the_held_out_scene_as_well_as_when_they_shipped():
    out, gt, interval, _ = shipped_depth()
    assert (gt > 0).mean() > 0.5  # the scene fills the view
    for (key, t), floor in FLOORS.items():
        if key in out:
            share = share_within(out[key], gt, interval, t)
            assert share >= floor, f"{key}: {share:.3f} within {t} interval < {floor}"
    coarse_precise = share_within(out["coarse_depth"], gt, interval, 0.1)
    final_precise = share_within(out["depth"], gt, interval, 0.1)
    assert final_precise >= PRECISE_GAIN * coarse_precise, (final_precise, coarse_precise)
    field = out.get("depth_field", out["depth"])
    coarse = share_within(out["coarse_depth"], gt, interval, 1.0)
    assert share_within(field, gt, interval, 1.0) >= coarse + FIELD_GAIN
