"""RayMVSNet: shapes, gradients, sampling geometry, chunking, determinism, ablations, overfit."""

import contextlib

import numpy as np
import pytest
import torch

from raymvs_cli.core.geometry import fetch_point_features, homography_warp
from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.cost_volume import CostVolume, regress_depth
from raymvs_cli.models.epipolar_transformer import EpipolarTransformer
from raymvs_cli.models.losses import raymvsnet_loss, sdf_ground_truth
from raymvs_cli.models.ray_field import RayField, sdf_zero_crossing
from raymvs_cli.models.raymvsnet import RayMVSNet
from raymvs_cli.mvs.sparse_rays import predict_full_image
from raymvs_cli.synthetic.cameras import look_at as synth_look_at
from raymvs_cli.train.surgery import load_with_new_parts


def look_at(center, target):
    """cam_from_world looking from ``center`` at ``target``, image y down along world -y."""
    return synth_look_at(center, target, up=np.array([0.0, 1.0, 0.0]))


def toy_batch(B=1, V=3, H=40, W=56, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]).expand(B, V, 3, 3).clone()
    T = (
        torch.stack(
            [
                torch.tensor(look_at([0.3 * v, 0.05 * v, 0], [0, 0, 5]), dtype=torch.float32)
                for v in range(V)
            ]
        )
        .expand(B, V, 4, 4)
        .clone()
    )
    images = torch.rand(B, V, 3, H, W, generator=g)
    return images, K, T, torch.full((B,), 3.0), torch.full((B,), 7.0)


def test_cost_volume_is_the_variance_over_the_views_that_see_each_voxel():
    images, K, T, dmin, dmax = toy_batch(V=4, H=24, W=32)
    feats = torch.randn(1, 4, 5, 24, 32, generator=torch.Generator().manual_seed(1))
    hyp = torch.linspace(1.0, 9.0, 12)[None]  # the near planes fall outside some sources
    with torch.no_grad():
        vol = CostVolume()(feats, K, T, hyp)
    # reference: float64, explicit masked population variance over the reference view and the
    # sources whose warp lands inside their image
    f64 = feats.double()
    stack, masks = [f64[:, 0].unsqueeze(2).expand(-1, -1, 12, -1, -1)], [torch.ones(1, 12, 24, 32)]
    for v in range(1, 4):
        w, m = homography_warp(
            f64[:, v],
            K[:, v].double(),
            T[:, v].double(),
            K[:, 0].double(),
            T[:, 0].double(),
            hyp.double(),
            ref_size=(24, 32),
        )
        stack.append(w)
        masks.append(m.double())
    x = torch.stack(stack)  # (V, 1, C, D, H, W)
    m = torch.stack(masks)[:, :, None]  # (V, 1, 1, D, H, W)
    assert 0.1 < m[1:].mean() < 0.95  # some voxels are seen by some of the sources only
    n = m.sum(0)
    mean = (x * m).sum(0) / n
    var = ((x - mean).square() * m).sum(0) / n
    torch.testing.assert_close(vol.double(), var, rtol=1e-4, atol=1e-5)
    # gradients flow through the in-place accumulation
    fg = feats.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(CostVolume()(fg, K, T, hyp).sum(), fg)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_forward_shapes_any_size_and_padding():
    model = RayMVSNet().eval()
    images, K, T, dmin, dmax = toy_batch(H=37, W=53)  # not multiples of 16
    with torch.inference_mode():
        out = predict_full_image(model, images, K, T, dmin, dmax, ray_chunk=500)
        one_pass = model(images, K, T, dmin, dmax)
    assert set(out) == set(one_pass)
    for key, value in one_pass.items():
        assert out[key].shape == value.shape, key
    assert out["depth"].shape == (1, 37, 53)
    assert out["sdf"].shape == (1, 16, 37, 53)
    assert out["coarse_depth"].shape == (1, 10, 14)
    assert torch.isfinite(out["depth"]).all()
    assert (
        (out["depth"] >= out["ray_start"] - 1e-4) & (out["depth"] <= out["ray_end"] + 1e-4)
    ).all()
    assert ((out["confidence"] >= 0) & (out["confidence"] <= 1)).all()


def test_every_parameter_gets_a_gradient():
    torch.manual_seed(0)
    model = RayMVSNet().train()
    images, K, T, dmin, dmax = toy_batch(B=2, H=32, W=48)
    rays = torch.randint(0, 32 * 48, (2, 300))
    out = model(images, K, T, dmin, dmax, rays=rays, coarse_noise=0.5)
    gt = torch.full((2, 300), 5.0)
    gtc = torch.full(out["coarse_depth"].shape, 5.0)
    loss = raymvsnet_loss(out, gt, gtc, (dmax - dmin) / 47)
    loss["total"].backward()
    missing = [
        n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0
    ]
    assert missing == []


def test_a_deeper_3d_unet_starts_as_the_weights_it_grows_from_and_learns():
    torch.manual_seed(0)
    base = RayMVSNet().eval()
    deep = RayMVSNet(ModelConfig(unet3d_levels=3))
    load_with_new_parts(deep, base.state_dict(), ("unet3d.level3.",))
    deep.eval()
    # 48x80 pixels: a 12x20 volume, 3x5 at the deepest level, so the new level halves odd sizes
    images, K, T, dmin, dmax = toy_batch(H=48, W=80)
    with torch.no_grad():
        a = base(images, K, T, dmin, dmax)
        b = deep(images, K, T, dmin, dmax)
    for k in ("coarse_depth", "depth", "confidence"):
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=0)
    with pytest.raises(ValueError, match="does not fit"):  # only the named parts may be new
        load_with_new_parts(RayMVSNet(ModelConfig(unet3d_levels=3)), base.state_dict(), ())
    # training moves the new level's zero scale first, then every weight of the level learns
    deep.train()
    opt = torch.optim.SGD(deep.unet3d.level3.parameters(), lr=0.1)
    rays = torch.randint(0, 48 * 80, (1, 200))
    for _ in range(2):
        opt.zero_grad()
        out = deep(images, K, T, dmin, dmax, rays=rays)
        gtc = torch.full(out["coarse_depth"].shape, 5.0)
        loss = raymvsnet_loss(out, torch.full((1, 200), 5.0), gtc, (dmax - dmin) / 47)
        loss["total"].backward()
        opt.step()
    grads = {n: p.grad.abs().sum() for n, p in deep.unet3d.level3.named_parameters()}
    assert all(g > 0 for g in grads.values()), grads
    with pytest.raises(ValueError, match="unet3d_levels"):
        ModelConfig(unet3d_levels=4)


def test_chunked_equals_the_one_pass_forward_and_eval_is_deterministic():
    torch.manual_seed(0)
    model = RayMVSNet().eval()
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    with torch.inference_mode():
        a = model(images, K, T, dmin, dmax)  # the paper's model: every ray in one pass
        b = predict_full_image(model, images, K, T, dmin, dmax, ray_chunk=97)
        c = predict_full_image(model, images, K, T, dmin, dmax, ray_chunk=97)
    for k in ("depth", "depth_sdf", "confidence", "sdf"):
        assert (a[k] - b[k]).abs().max() < 1e-5, k
        assert torch.equal(b[k], c[k]), k


@pytest.mark.parametrize(
    "overrides",
    [
        {"ray_model": "transformer"},
        {"ray_model": "avgpool"},
        {"ray_model": "maxpool"},
        {"use_epipolar_transformer": False},
        {"use_image_feature": False},
        {"use_volume_feature": False},
        {"use_sdf_head": False},
        {"depth_spacing": "inverse"},
    ],
)
def test_ablations_forward_backward(overrides):
    torch.manual_seed(0)
    model = RayMVSNet(ModelConfig().with_overrides(**overrides)).train()
    images, K, T, dmin, dmax = toy_batch(H=32, W=32)
    rays = torch.randint(0, 32 * 32, (1, 64))
    out = model(images, K, T, dmin, dmax, rays=rays)
    loss = raymvsnet_loss(out, torch.full((1, 64), 5.0), torch.full((1, 8, 8), 5.0), dmax - dmin)
    loss["total"].backward()
    assert torch.isfinite(loss["total"])
    # without 2D image features the full-resolution branch of the U-Net is unused by design
    unused = (
        tuple(f"feature_net.{m}" for m in ("deconv2", "fuse2", "deconv3", "out_full"))
        if not model.config.use_image_feature
        else ()
    )
    missing = [
        n for n, p in model.named_parameters() if p.grad is None and not n.startswith(unused)
    ]
    assert missing == []


def test_unknown_model_option_lists_valid_ones():
    with pytest.raises(ValueError, match="valid options"):
        ModelConfig().with_overrides(ray_modle="lstm")
    with pytest.raises(ValueError, match="ray_model"):
        ModelConfig(ray_model="gru")


def test_sdf_ground_truth_crosses_zero_at_the_surface():
    start, end = torch.tensor([4.0]), torch.tensor([6.0])
    s, p = sdf_ground_truth(torch.tensor([5.3]), start, end, 16)
    assert torch.isclose(p, torch.tensor([0.65]))
    assert s.abs().max() == 1.0
    pos, found = sdf_zero_crossing(s, torch.tensor([0.0]))
    assert found.item() and abs(pos.item() - 0.65) < 1e-5  # linear GT SDF: exact crossing
    assert (s[0, :10] < 0).all() and (s[0, 11:] > 0).all()  # positive beyond the surface


def test_epipolar_fetch_matches_across_views_at_true_depth():
    """Features of a fronto-parallel textured plane fetched at the true depth agree across views;
    at a wrong depth they do not."""
    H, W = 48, 64
    K = torch.tensor([[[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]]).double()
    Ts = [
        torch.tensor(look_at([0.3 * v, 0.0, 0.0], [0.3 * v, 0.0, 5.0])).double()[None]
        for v in range(3)
    ]

    def tex(x, y):
        return torch.sin(3.1 * x) * torch.cos(2.3 * y) + 0.5 * torch.sin(7.0 * x + 4.0 * y)

    feats = []
    for T in Ts:  # plane z = 5 in front of each camera (all cameras face +z)
        v, u = torch.meshgrid(torch.arange(H).double(), torch.arange(W).double(), indexing="ij")
        xc = (u - 31.5) / 60 * 5 - T[0, 0, 3]
        yc = (v - 23.5) / 60 * 5
        feats.append(tex(xc, yc)[None, None])
    ys, xs = torch.meshgrid(
        torch.linspace(-1, 1, 8).double(), torch.linspace(-1, 1, 8).double(), indexing="ij"
    )
    for depth, expect_match in ((5.0, True), (5.6, False)):
        pts = torch.stack([xs, ys, torch.full_like(xs, depth)], -1).reshape(1, 64, 1, 3)
        vals = [
            fetch_point_features(f, K, T, pts)[0][..., 0] for f, T in zip(feats, Ts, strict=True)
        ]
        spread = (vals[1] - vals[0]).abs().mean() + (vals[2] - vals[0]).abs().mean()
        if expect_match:
            assert spread < 0.02
        else:
            assert spread > 0.2


def reference_epipolar_transformer(net, tokens, valid):
    """Eq. 1-2 written token-major with stock layers: tokens (N, V, C), valid (N, V)."""
    x = net.embed(tokens)
    x = torch.cat([x[:, :1] + net.ref_embedding, x[:, 1:]], 1)
    keys = valid.clone()
    keys[:, 0] = True
    for layer in net.layers:
        q, k, v = layer.qkv(x).chunk(3, -1)
        scores = q @ k.transpose(1, 2) / np.sqrt(x.shape[-1])
        scores = scores.masked_fill(~keys[:, None, :], float("-inf"))
        x = layer.norm1(x + layer.out(torch.softmax(scores, -1) @ v))
        x = layer.norm2(x + layer.ffn(x))
    return x


def test_channels_first_transformer_matches_token_major_equations():
    torch.manual_seed(0)
    net = EpipolarTransformer(8, 8, 16, 4)
    for p in net.parameters():  # non-trivial norms and embeddings
        p.data.normal_(0, 0.5)
    N, V = 300, 5
    tokens = torch.randn(N, V, 8)
    valid = torch.rand(N, V) > 0.3
    ref = reference_epipolar_transformer(net, tokens, valid)
    out = net(tokens.permute(2, 1, 0), valid.T)  # (C, V, N) layout
    assert out.shape == (8, V, N)
    torch.testing.assert_close(out.permute(2, 1, 0), ref, atol=1e-4, rtol=1e-4)
    # a masked source changes nothing for the others' keys: perturbing it leaves the
    # reference token unchanged
    tokens2 = tokens.clone()
    tokens2[~valid] += 10.0
    tokens2[:, 0] = tokens[:, 0]
    out2 = net(tokens2.permute(2, 1, 0), valid.T)
    torch.testing.assert_close(out2[:, 0], out[:, 0], atol=1e-4, rtol=1e-4)


def test_ray_lstm_matches_torch_lstm_and_mlp_s_split_matches_concat():
    torch.manual_seed(0)
    F_, K, M, H = 12, 16, 64, 50
    field = RayField(F_, K, H, 32)
    x = torch.randn(F_, K, M)
    out = field(x)
    lstm = torch.nn.LSTM(F_, H, batch_first=True)  # gate order i, f, g, o as eq. 4's u, f, z, o
    with torch.no_grad():
        lstm.weight_ih_l0.copy_(field.ray_model.input_proj.weight)
        lstm.bias_ih_l0.copy_(field.ray_model.input_proj.bias)
        lstm.weight_hh_l0.copy_(field.ray_model.recurrent.weight)
        lstm.bias_hh_l0.zero_()
    seq = x.permute(2, 1, 0)  # (M, K, F)
    _, (_, c_K) = lstm(seq)
    c_K = c_K[0]
    torch.testing.assert_close(field.ray_model(x).T, c_K, atol=1e-5, rtol=1e-5)
    pos = ((torch.arange(K) + 0.5) / K).view(1, K, 1).expand(M, K, 1)
    inp = torch.cat([c_K.unsqueeze(1).expand(M, K, H), seq, pos], -1)
    sdf = torch.tanh(field.mlp_s(inp).squeeze(-1))
    l = torch.sigmoid(field.mlp_l(c_K).squeeze(-1))
    torch.testing.assert_close(out["sdf"], sdf, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["l"], l, atol=1e-5, rtol=1e-5)


def test_confidence_gate_skips_only_pixels_the_filter_would_drop():
    torch.manual_seed(0)
    model = RayMVSNet().eval()
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    with torch.inference_mode():
        full = predict_full_image(model, images, K, T, dmin, dmax)  # every ray, no gate
        conf_c = full["coarse_confidence_full"]
        gate = float(conf_c.median())  # half of the pixels refined, half skipped
        gated = predict_full_image(model, images, K, T, dmin, dmax, min_confidence=gate)
    kept = conf_c >= gate
    assert 0 < kept.float().mean() < 1
    assert set(gated) == set(full)
    for key in ("depth", "depth_sdf", "confidence", "l", "ray_start", "sdf"):
        a, b = full[key], gated[key]
        m = kept if a.dim() == 3 else kept.unsqueeze(1).expand_as(a)
        torch.testing.assert_close(b[m], a[m], atol=1e-5, rtol=1e-5)
    skipped = ~kept
    torch.testing.assert_close(gated["depth"][skipped], full["coarse_depth_full"][skipped])
    assert torch.isnan(gated["l"][skipped]).all()
    # the confidence filter at any threshold >= the gate keeps the same pixels
    for thr in (gate, (gate + 1) / 2):
        assert torch.equal(full["confidence"] >= thr, gated["confidence"] >= thr)


@pytest.mark.parametrize("spacing", ["depth", "inverse"])
def test_depth_spacings_hypotheses_indices_and_intervals_agree(spacing):
    from raymvs_cli.models.cost_volume import depth_hypotheses, depth_to_index, hypothesis_interval

    dmin, dmax = torch.tensor([100.0], dtype=torch.float64), torch.tensor([1500.0]).double()
    hyp = depth_hypotheses(dmin, dmax, 48, spacing)
    assert hyp.shape == (1, 48) and bool((hyp.diff() > 0).all())
    torch.testing.assert_close(hyp[:, [0, -1]], torch.tensor([[100.0, 1500.0]]).double())
    torch.testing.assert_close(
        depth_to_index(hyp, dmin, dmax, 48, spacing)[0], torch.arange(48.0).double()
    )
    # the interval is the local plane spacing (the derivative of depth by plane index):
    # central differences of 100x finer planes, scaled back, at the 46 inner planes
    fine = depth_hypotheses(dmin, dmax, 47 * 100 + 1, spacing)[0]
    at = torch.arange(1, 47) * 100
    central = (fine[at + 1] - fine[at - 1]) / 2 * 100
    interval = hypothesis_interval(hyp[:, 1:-1], dmin, dmax, 48, spacing)[0]
    torch.testing.assert_close(interval, central, rtol=1e-4, atol=0)
    # scale-free: the same planes in other units
    torch.testing.assert_close(depth_hypotheses(dmin / 1000, dmax / 1000, 48, spacing), hyp / 1000)
    if spacing == "inverse":  # uniform steps in 1 / depth
        steps = (1 / hyp).diff()
        torch.testing.assert_close(steps, steps[:, :1].expand_as(steps))


def test_depth_spacing_is_an_inference_time_choice():
    torch.manual_seed(0)
    model = RayMVSNet().eval()  # trained ("depth") spacing in its config
    as_inverse = RayMVSNet(ModelConfig().with_overrides(depth_spacing="inverse")).eval()
    as_inverse.load_state_dict(model.state_dict())
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    args = (images, K, T, dmin, dmax)
    with torch.inference_mode():
        override = predict_full_image(model, *args, ray_stride=2, depth_spacing="inverse")
        configured = predict_full_image(as_inverse, *args, ray_stride=2)
        trained = predict_full_image(model, *args, ray_stride=2)
    for key in ("depth", "coarse_depth", "ray_start", "ray_end", "confidence"):
        torch.testing.assert_close(override[key], configured[key], equal_nan=True)
    assert not torch.allclose(override["coarse_depth"], trained["coarse_depth"])
    with pytest.raises(ValueError, match="depth_spacing"):
        model(images, K, T, dmin, dmax, depth_spacing="linear")


def test_a_fractional_confidence_window_extends_the_planes_window_continuously():
    """Confidence windows of a fractional number of planes (planes not a multiple of the trained
    number's quarter): the mass of the same depth span, each plane counted by its share in it;
    at an even window the span is MVSNet's set of planes."""
    from raymvs_cli.models.cost_volume import _span_mass

    torch.manual_seed(0)
    logits = 3 * torch.randn(2, 24, 5, 6)
    hyp = torch.linspace(1, 2, 24)[None].expand(2, 24)
    prob = torch.softmax(logits, 1)
    start = regress_depth(logits, hyp)["prob"].mul(torch.arange(24.0).view(1, 24, 1, 1)).sum(1)
    centre = start.floor().clamp(0, 23) + 1
    for window in (2, 4, 6):
        want = regress_depth(logits, hyp, window)["confidence"]
        torch.testing.assert_close(_span_mass(prob, centre, float(window)), want)
    c = [regress_depth(logits, hyp, w)["confidence"] for w in (2.0, 2.5, 3.0 - 1e-4, 4.0)]
    # wider spans hold more
    assert all(bool((a <= b + 1e-6).all()) for a, b in zip(c[:-1], c[1:], strict=True))
    # uniform logits: the share of the depth range, 4 trained planes of 24 = 2.67 planes of 16
    model = RayMVSNet(ModelConfig(unet_base_channels=8, num_depth=24)).eval()
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    model.unet3d.register_forward_hook(
        lambda mod, args, out: {**out, "logits": torch.zeros_like(out["logits"])}
    )
    with torch.no_grad():
        quarter = model.extract_features(images)["quarter"]
        for D in (16, 24, 48):
            conf = model.coarse_stage(quarter, K, T, dmin, dmax, num_depth=D)["confidence"]
            torch.testing.assert_close(conf, torch.full_like(conf, 4 / 24))


def test_the_number_of_planes_is_an_inference_time_choice():
    """More coarse planes at inference: the planes are finer, the ray stage samples +- the same
    number of (finer) intervals, and the confidence stays the mass of the same depth span."""
    from raymvs_cli.mvs.inference import predict_depth

    torch.manual_seed(0)
    model = RayMVSNet(ModelConfig(unet_base_channels=8, num_depth=16)).eval()
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    with torch.no_grad():
        quarter = model.extract_features(images)["quarter"]
        trained = model.coarse_stage(quarter, K, T, dmin, dmax)
        fine = model.coarse_stage(quarter, K, T, dmin, dmax, num_depth=32)
    assert trained["hypotheses"].shape == (1, 16) and fine["hypotheses"].shape == (1, 32)
    assert fine["prob"].shape[1] == 32 and fine["volume"].shape[2] == 32
    # uniform logits: the confidence is the share of the planes in its window, 4 of 16 = 8 of 32
    flat = torch.zeros(1, 32, 3, 3)
    for D, window in ((16, 4), (32, 8)):
        out = regress_depth(flat[:, :D], torch.arange(D, dtype=torch.float32)[None], window)
        torch.testing.assert_close(out["confidence"], torch.full((1, 3, 3), 0.25))
    model.unet3d.register_forward_hook(
        lambda mod, args, out: {**out, "logits": torch.zeros_like(out["logits"])}
    )
    with torch.no_grad():
        for D in (16, 32):
            conf = model.coarse_stage(quarter, K, T, dmin, dmax, num_depth=D)["confidence"]
            torch.testing.assert_close(conf, torch.full_like(conf, 0.25))
    # the ray stage's span is +- sample_half_range intervals of the planes used (uniform: 4 / 31)
    out = predict_depth(model, images[0], K[0], T[0], 3.0, 7.0, ray_stride=2, num_depth=32)
    span = out["ray_end"] - out["ray_start"]
    ok = np.isfinite(span) & (out["ray_start"] > 3 * 1e-3 + 1e-6)
    np.testing.assert_allclose(span[ok], 2 * model.config.sample_half_range * 4 / 31, rtol=1e-4)
    with pytest.raises(ValueError, match="num_depth"):
        model(images, K, T, dmin, dmax, num_depth=30)


def test_predict_depth_refines_in_intervals_of_the_chosen_spacing():
    from raymvs_cli.mvs.inference import predict_depth

    torch.manual_seed(0)
    model = RayMVSNet().eval()
    images, K, T, _, _ = toy_batch(H=32, W=48)
    args = (model, images[0], K[0], T[0], 3.0, 7.0)
    uniform = predict_depth(*args, ray_stride=2)
    inverse = predict_depth(*args, ray_stride=2, depth_spacing="inverse")
    # the ray stage samples +- a fixed number of local intervals: d^2 (1/3 - 1/7) / 47 vs 4 / 47
    for out, interval in (
        (uniform, lambda d: 4 / 47),
        (inverse, lambda d: d**2 * (1 / 3 - 1 / 7) / 47),
    ):
        span = out["ray_end"] - out["ray_start"]
        centre = (out["ray_end"] + out["ray_start"]) / 2
        ok = np.isfinite(span) & (out["ray_start"] > 3 * 1e-3 + 1e-6)
        expected = 2 * model.config.sample_half_range * interval(centre[ok])
        np.testing.assert_allclose(span[ok], expected, rtol=0.02)


def test_ray_stride_refines_a_grid_and_interpolates_the_correction_between():
    torch.manual_seed(0)
    model = RayMVSNet().eval()
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    with torch.inference_mode():
        full = predict_full_image(model, images, K, T, dmin, dmax)  # every ray, no gate
        strided = predict_full_image(model, images, K, T, dmin, dmax, ray_stride=2)
    grid = torch.zeros(32, 48, dtype=torch.bool)
    grid[::2, ::2] = True
    for key in ("depth", "depth_sdf", "confidence", "l"):
        torch.testing.assert_close(strided[key][0][grid], full[key][0][grid], atol=1e-5, rtol=1e-5)
    assert torch.isnan(strided["l"][0][~grid]).all()
    coarse = full["coarse_depth_full"][0]
    r = full["depth"][0] - coarse  # the correction at the refined pixels
    d = strided["depth"][0]
    # between two refined pixels of a row: their mean correction; inside a cell: the 4 corners'
    torch.testing.assert_close(d[4, 7], coarse[4, 7] + (r[4, 6] + r[4, 8]) / 2)
    torch.testing.assert_close(d[5, 6], coarse[5, 6] + (r[4, 6] + r[6, 6]) / 2)
    corners = (r[4, 6] + r[4, 8] + r[6, 6] + r[6, 8]) / 4
    torch.testing.assert_close(d[5, 7], coarse[5, 7] + corners)
    # last column / row (47, 31) lie beyond the last refined column / row: its correction
    torch.testing.assert_close(d[4, 47], coarse[4, 47] + r[4, 46])
    conf_c = full["coarse_confidence_full"][0]
    assert (strided["confidence"][0] <= conf_c + 1e-6).all()
    assert torch.isfinite(d).all()
    # with a gate, pixels below it keep the coarse depth
    with torch.inference_mode():
        gate = float(conf_c.median())
        both = predict_full_image(
            model, images, K, T, dmin, dmax, ray_stride=2, min_confidence=gate
        )
    low = conf_c < gate
    torch.testing.assert_close(both["depth"][0][low], coarse[low])
    torch.testing.assert_close(both["depth"][0][grid & ~low], full["depth"][0][grid & ~low])


def test_coarse_confidence_of_a_peaked_distribution():
    logits = torch.full((1, 8, 1, 1), -30.0)
    logits[0, 3] = 0.0
    hyp = torch.arange(8.0)[None] + 1
    out = regress_depth(logits, hyp)
    assert torch.isclose(out["depth"][0, 0, 0], torch.tensor(4.0))
    assert out["confidence"][0, 0, 0] > 0.99
    assert out["std"][0, 0, 0] < 1e-3


@pytest.mark.slow
def test_overfit_one_small_scene_final_beats_coarse():
    """A few hundred Adam steps on one 3-view 128x160 synthetic scene: the ray-field depth ends
    below the coarse depth error and far below its starting value."""
    from raymvs_cli.synthetic.generate import SynthConfig, generate_scene
    from raymvs_cli.train import TrainConfig, Trainer
    from raymvs_cli.train.dataset import depth_edges

    torch.manual_seed(0)
    scene = generate_scene(
        3, SynthConfig(views=3, width=160, height=128, supersample=1, layout="dtu")
    )
    ids = [0] + [i for i, _ in scene.pairs[0][:2]]
    gt = scene.depths[0]
    batch = {
        "images": torch.from_numpy(
            np.stack([scene.images[i] for i in ids]).transpose(0, 3, 1, 2) / 255.0
        ).float()[None],
        "K": torch.tensor(np.stack([scene.views[i].K for i in ids]), dtype=torch.float32)[None],
        "cam_from_world": torch.tensor(
            np.stack([scene.views[i].cam_from_world for i in ids]), dtype=torch.float32
        )[None],
        "depth_min": torch.tensor([scene.views[0].depth_min], dtype=torch.float32),
        "depth_max": torch.tensor([scene.views[0].depth_max], dtype=torch.float32),
        "depth": torch.from_numpy(gt)[None],
        "edges": torch.from_numpy(depth_edges(gt))[None],
    }

    class OneSample:
        layout = "mvsnet"

        def __len__(self):
            return 1

    cfg = TrainConfig(
        lr=2e-3, warmup_steps=0, rays_per_sample=1024, precision="fp32", coarse_noise=0.0
    )
    trainer = Trainer("unused", OneSample(), None, cfg, ModelConfig())
    first = trainer.train_step(batch)
    hist = [trainer.train_step(batch) for _ in range(250)]
    final = np.mean([h["err_final_int"] for h in hist[-20:]])
    coarse = np.mean([h["err_coarse_int"] for h in hist[-20:]])
    assert final < coarse
    assert final < 0.3 * first["err_final_int"]


def test_geometry_stays_float32_under_bf16_autocast():
    """Training runs under bf16 autocast; the plane sweep's variance and the ray points'
    projections must still be computed in float32 (as at inference), or they are off by ~0.4 %
    (bf16's 8-bit mantissa): a fifth of a coarse interval, a pixel or two."""
    torch.manual_seed(0)
    model = RayMVSNet(ModelConfig(unet_base_channels=8, num_depth=16)).eval()
    images, K, T, _, _ = toy_batch(H=48, W=64)
    T[..., :3, 3] *= 100.0  # a DTU-like scale: points ~500 units from the origin
    dmin, dmax = torch.tensor([400.0]), torch.tensor([700.0])
    uv = torch.rand(1, 50, 2) * torch.tensor([63.0, 47.0])
    depths = dmin + torch.rand(1, 16, 50) * (dmax - dmin)
    costs = []
    model.unet3d.register_forward_pre_hook(lambda mod, args: costs.append(args[0]))

    with torch.no_grad():
        feats = model.extract_features(images)
    quarter, full = feats["quarter"], feats["full"]

    def run(autocast: bool, guard: bool = True):
        with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=autocast):
            model.coarse_stage(quarter, K, T, dmin, dmax)
            with model._geometry(full) if guard else contextlib.nullcontext():
                tokens, _ = model._fetch_ray_features(full, K, T, uv, depths)
        return costs.pop(), tokens

    cost32, tok32 = run(False)
    cost, tok = run(True)  # the same fp32 features in, the geometry under autocast
    assert cost.dtype == torch.float32 and torch.allclose(cost, cost32, rtol=1e-5, atol=1e-6)
    assert torch.allclose(tok, tok32, rtol=1e-5, atol=1e-6)
    _, tok16 = run(True, guard=False)  # the ray points in bf16: visibly off
    assert (tok16.float() - tok32).abs().mean() > 0.02 * tok32.abs().mean()


def test_feature_cache_reuses_features_and_changes_nothing():
    """Each image goes through the 2D U-Net once however many references it serves; the depth
    maps equal the uncached ones; a changed image is recomputed; memory stays bounded."""
    from raymvs_cli.mvs.feature_cache import FeatureCache
    from raymvs_cli.mvs.inference import predict_depth

    torch.manual_seed(0)
    model = RayMVSNet(ModelConfig(unet_base_channels=8, num_depth=16)).eval()
    images, K, T, dmin, dmax = toy_batch(V=4, H=37, W=53)  # padded to 48 x 64 inside
    images, K, T = images[0], K[0], T[0]
    calls = []
    model.feature_net.register_forward_pre_hook(lambda mod, args: calls.append(args[0].shape[0]))
    cache = FeatureCache()
    order = [[0, 1, 2], [1, 0, 2], [2, 1, 3], [3, 2, 1]]  # reference first, then its sources
    args = [(model, images[ids], K[ids], T[ids], float(dmin), float(dmax)) for ids in order]
    plain = [predict_depth(*a, ray_stride=2) for a in args]
    calls.clear()
    for a, ref in zip(args, plain, strict=True):
        cached = predict_depth(*a, ray_stride=2, feature_cache=cache)
        for key in ("depth", "confidence", "coarse_depth"):  # bit for bit: no batch effects
            np.testing.assert_array_equal(cached[key], ref[key])
    assert calls == [1, 1, 1, 1]  # each image alone: views 0, 1, 2, then view 3
    # a run resumed at the last view (an empty cache) gives that view's map bit for bit
    resumed = predict_depth(*args[-1], ray_stride=2, feature_cache=FeatureCache())
    np.testing.assert_array_equal(resumed["depth"], plain[-1]["depth"])
    assert cache.misses == 4 and cache.hits == 8
    changed = images.clone()
    changed[0, :, 5, 5] += 0.5  # another image: a miss, not a stale hit
    ids = [0, 1, 2]
    predict_depth(model, changed[ids], K[ids], T[ids], 3.0, 7.0, feature_cache=cache)
    assert cache.misses == 5
    one_view = cache._bytes / len(cache._items)
    small = FeatureCache(max_bytes=int(2.5 * one_view))
    for ids in order:
        predict_depth(model, images[ids], K[ids], T[ids], 3.0, 7.0, feature_cache=small)
        assert small._bytes <= 2.5 * one_view + 1


def test_batched_attention_is_the_per_channel_loops():
    """The GPU's einsum form of the epipolar attention computes the CPU's loops."""
    from raymvs_cli.models.epipolar_transformer import attention_cf

    g = torch.Generator().manual_seed(0)
    q, k, v = torch.randn(3, 8, 5, 300, generator=g).unbind(0)
    bias = torch.zeros(5, 300).masked_fill(torch.rand(5, 300, generator=g) < 0.3, -1e4)
    bias[0] = 0
    loops = attention_cf(q, k, v, bias, batched=False)
    torch.testing.assert_close(attention_cf(q, k, v, bias, batched=True), loops)
    # a masked key view gets no weight
    v2 = v.clone()
    v2[:, 3][:, bias[3] < 0] = 1e3
    torch.testing.assert_close(attention_cf(q, k, v2, bias, batched=False), loops)


def test_folding_the_batch_norms_keeps_the_function_and_the_model():
    """``inference.fold_batch_norms``: a copy without the norms that follow convolutions (2D
    and 3D, plain and transposed), whose coarse stage and features equal the model's in eval
    mode; the model itself keeps its norms and parameters (it may still be trained)."""
    from raymvs_cli.mvs.inference import fold_batch_norms

    torch.manual_seed(0)
    model = RayMVSNet(ModelConfig(unet_base_channels=8, num_depth=16))
    g = torch.Generator().manual_seed(1)
    for m in model.modules():  # running statistics and affine parameters far from identity
        if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g))
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(n, generator=g))
    model.eval()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    folded = fold_batch_norms(model)
    norms = (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)
    assert sum(isinstance(m, norms) for m in folded.modules()) == 0  # levels 2: none left
    assert sum(isinstance(m, norms) for m in model.modules()) > 10
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    with torch.no_grad():
        a, b = model.extract_features(images), folded.extract_features(images)
        torch.testing.assert_close(b["full"], a["full"], rtol=1e-4, atol=1e-4)
        ca = model.coarse_stage(a["quarter"], K, T, dmin, dmax)
        cb = folded.coarse_stage(a["quarter"], K, T, dmin, dmax)
    torch.testing.assert_close(cb["prob"], ca["prob"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(cb["volume"], ca["volume"], rtol=1e-4, atol=1e-4)
