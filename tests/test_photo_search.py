"""The photometric search along the ray and its gate (models/extensions/photo_search.py)."""

from __future__ import annotations

import pytest
import torch
from test_model import toy_batch
from test_ncc_refine import H, W, scene

from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.extensions.photo_search import (
    mask_flat,
    ncc_profile_dense,
    ncc_profile_rays,
    profile_summary,
)
from raymvs_cli.models.extensions.ray_ncc import grey_images
from raymvs_cli.models.losses import raymvsnet_loss
from raymvs_cli.models.raymvsnet import RayMVSNet
from raymvs_cli.mvs.sparse_rays import predict_full_image
from raymvs_cli.train.surgery import load_with_new_parts

N, RADIUS = 17, 3


def plane_inputs(shift: float = 1.5):
    """The textured slanted plane of test_ncc_refine, a centre depth ``shift`` intervals off the
    truth (interval 1 % of the depth), a search of +- 3 intervals."""
    images, Ks, T, gt = scene()
    interval = 0.01 * gt
    centre = gt + shift * interval
    return grey_images(images), Ks, T, gt, interval, centre, 3.0 * interval


def test_per_ray_profile_equals_the_dense_one():
    grey, Ks, T, _, _, centre, span = plane_inputs()
    valid = torch.ones(H, W, dtype=torch.bool)
    dense, std_dense = ncc_profile_dense(grey, Ks, T, centre, span, valid, N, RADIUS, 2, 0.01)
    g = torch.Generator().manual_seed(0)
    uv = torch.stack(
        [torch.randint(0, W, (300,), generator=g), torch.randint(0, H, (300,), generator=g)], -1
    )
    uv[:4] = torch.tensor([[0, 0], [W - 1, H - 1], [1, H - 2], [W - 2, 0]])  # window borders

    def window_depth(pix):  # the dense maps at integer pixels
        x, y = pix[..., 0].round().long().clamp(0, W - 1), pix[..., 1].round().long()
        y = y.clamp(0, H - 1)
        return centre[y, x], span[y, x]

    rays, std_rays = ncc_profile_rays(
        grey[None], Ks[None], T[None], uv[None].float(), window_depth, N, RADIUS, 2, 0.01
    )
    at = dense[:, uv[:, 1], uv[:, 0]]  # (n, R)
    torch.testing.assert_close(rays[0], at, rtol=0, atol=2e-4)
    torch.testing.assert_close(std_rays[0], std_dense[uv[:, 1], uv[:, 0]], rtol=0, atol=1e-5)


def test_the_profile_peaks_at_the_true_depth_and_flat_windows_score_minus_one():
    grey, Ks, T, gt, interval, centre, span = plane_inputs(shift=1.5)
    valid = torch.ones(H, W, dtype=torch.bool)
    scores, std_r = ncc_profile_dense(grey, Ks, T, centre, span, valid, N, RADIUS, 2, 0.01)
    summary = profile_summary(
        mask_flat(scores.reshape(1, N, -1), std_r.reshape(1, -1), 0.01), std_r.reshape(1, -1)
    )
    depth = centre.reshape(-1) + summary["t"][0] * span.reshape(-1)
    err = ((depth - gt.reshape(-1)) / interval.reshape(-1)).reshape(H, W)[8:-8, 8:-8]
    assert err.abs().median() < 0.05  # the centre was 1.5 intervals off
    assert summary["score"][0].reshape(H, W)[8:-8, 8:-8].median() > 0.95
    assert summary["features"].shape == (1, 7, H * W)
    flat, Ks_f, T_f, _ = scene(flat=True)
    grey_f = grey_images(flat)
    s_f, std_f = ncc_profile_dense(grey_f, Ks_f, T_f, centre, span, valid, N, RADIUS, 2, 0.01)
    assert (mask_flat(s_f.reshape(N, -1), std_f.reshape(-1), 0.01) == -1).all()


def photo_model(**kw) -> RayMVSNet:
    cfg = ModelConfig(
        photo_search=True, photo_samples=9, photo_radius=2, use_ncc_feature=True, **kw
    )
    return RayMVSNet(cfg)


def test_inference_over_all_pixels_equals_the_models_forward():
    torch.manual_seed(0)
    model = photo_model().eval()
    images, K, T, dmin, dmax = toy_batch(H=37, W=53)  # padded inside
    with torch.inference_mode():
        a = model(images, K, T, dmin, dmax)
        b = predict_full_image(model, images, K, T, dmin, dmax, ray_chunk=97)
    assert set(a) == set(b)
    for k in ("depth", "depth_field", "depth_photo", "photo_gate", "photo_score", "confidence"):
        assert (a[k] - b[k]).abs().max() < 1e-3, k  # depths ~5: float rounding of the NCC
    blend = a["depth_field"] + a["photo_gate"] * (a["depth_photo"] - a["depth_field"])
    torch.testing.assert_close(a["depth"], blend)
    assert ((a["photo_gate"] >= 0) & (a["photo_gate"] <= 1)).all()


def test_the_gate_learns_and_weights_without_it_load_unchanged():
    torch.manual_seed(0)
    base = RayMVSNet(ModelConfig(use_ncc_feature=True)).eval()
    model = photo_model(photo_half_range=2.0).eval()
    load_with_new_parts(model, base.state_dict(), ("photo_gate.",))
    images, K, T, dmin, dmax = toy_batch(B=2, H=32, W=48)
    rays = torch.randint(0, 32 * 48, (2, 200))
    with torch.no_grad():
        a = base(images, K, T, dmin, dmax, rays=rays)
        b = model(images, K, T, dmin, dmax, rays=rays)
    torch.testing.assert_close(b["depth_field"], a["depth"])  # the ray field is the same
    with pytest.raises(ValueError, match="does not fit"):
        load_with_new_parts(RayMVSNet(ModelConfig(photo_search=True)), base.state_dict(), ())
    # only the gate's parameters are trainable: the photo term reaches all of them
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith("photo_gate."))
    model.train()
    out = model(images, K, T, dmin, dmax, rays=rays)
    gt = torch.full((2, 200), 5.0)
    gtc = torch.full(out["coarse_depth"].shape, 5.0)
    loss = raymvsnet_loss(out, gt, gtc, (dmax - dmin) / 47)
    assert loss["photo"] > 0
    loss["total"].backward()
    grads = [p.grad for n, p in model.named_parameters() if n.startswith("photo_gate.")]
    assert grads and all(g is not None and g.abs().sum() > 0 for g in grads)


def test_with_a_ray_stride_the_filled_pixels_are_gated_too():
    torch.manual_seed(0)
    model = photo_model().eval()
    images, K, T, dmin, dmax = toy_batch(H=37, W=53)
    with torch.inference_mode():
        full = predict_full_image(model, images, K, T, dmin, dmax)
        strided = predict_full_image(model, images, K, T, dmin, dmax, ray_stride=2)
    grid = torch.zeros(37, 53, dtype=torch.bool)
    grid[::2, ::2] = True
    for k in ("depth", "photo_gate", "depth_photo"):  # the ray stage's own pixels: as without
        assert (full[k][0][grid] - strided[k][0][grid]).abs().max() < 1e-3, k
    filled = strided["photo_gate"][0][~grid]
    assert torch.isfinite(filled).all() and (filled > 0).any()
    # every pixel's photometric depth is its own search's, with or without the stride
    assert (full["depth_photo"] - strided["depth_photo"]).abs().max() < 1e-3
    blend = strided["depth_field"] + strided["photo_gate"] * (
        strided["depth_photo"] - strided["depth_field"]
    )
    torch.testing.assert_close(strided["depth"], blend)


@pytest.mark.parametrize("stride, gated", [(1, False), (2, True)])
def test_the_refinement_from_the_field_skips_the_photo_search(stride, gated):
    """``use_photo=False``: the network stops at the ray field (whose depth does not depend on
    the photo search) and the refinement searches around that depth."""
    import numpy as np

    from raymvs_cli.mvs.inference import predict_depth
    from raymvs_cli.mvs.ncc_refine import INTERVAL_PLANES, NccOptions

    torch.manual_seed(0)
    model = photo_model(unet_base_channels=8, num_depth=16).eval()
    images, Ks, T, gt = scene()
    lo, hi = float(gt.min()) * 0.9, float(gt.max()) * 1.1
    plain = predict_depth(model, images, Ks, T, lo, hi, ray_stride=stride)
    # gated: half the pixels skip the ray stage (an untrained network's confidence is low)
    gate = float(np.median(plain["coarse_confidence"])) if gated else 0.0
    kw = dict(ray_stride=stride, min_confidence=gate)
    plain = predict_depth(model, images, Ks, T, lo, hi, **kw)
    field = predict_depth(model, images, Ks, T, lo, hi, ncc={}, use_photo=False, **kw)
    assert "photo_gate" not in field and "depth_field" not in field
    np.testing.assert_allclose(field["depth_network"], plain["depth_field"], rtol=1e-6)
    np.testing.assert_array_equal(field["confidence"], plain["confidence"])
    took = field["ncc_refined"]
    assert took.any() and not took.all()
    np.testing.assert_array_equal(field["depth"][~took], field["depth_network"][~took])
    reach = NccOptions().half_range * (hi - lo) / (INTERVAL_PLANES - 1)
    assert np.abs(field["depth"] - field["depth_network"])[took].max() <= reach * (1 + 1e-4)
    # from the network's final depth: the same search around the gated depth
    final = predict_depth(model, images, Ks, T, lo, hi, ncc={}, **kw)
    np.testing.assert_array_equal(final["depth_network"], plain["depth"])
