"""The NCC of the photos at the ray samples (models/ray_ncc.py), an extra point feature."""

from __future__ import annotations

import pytest
import torch
from test_model import toy_batch
from test_ncc_refine import H, W, scene

from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.extensions.ray_ncc import grey_images, ray_ncc
from raymvs_cli.models.losses import raymvsnet_loss
from raymvs_cli.models.raymvsnet import RayMVSNet
from raymvs_cli.train.surgery import load_grown, without_ncc_scales


def test_ncc_peaks_at_the_true_depth_of_a_textured_plane():
    images, Ks, T, gt = scene()
    g = torch.Generator().manual_seed(0)
    uv = torch.stack(
        [
            torch.randint(10, W - 10, (300,), generator=g),
            torch.randint(10, H - 10, (300,), generator=g),
        ],
        -1,
    ).float()
    d = gt[uv[:, 1].long(), uv[:, 0].long()]
    factors = torch.tensor([0.7, 0.9, 1.0, 1.1, 1.3])  # 1 % of depth: ~0.1 px here
    depths = (d[None] * factors[:, None])[None]  # (1, 5, R)
    grey = grey_images(images)[None]
    ncc = ray_ncc(grey, Ks[None], T[None], uv[None], depths)[0]  # (5, R)
    assert ncc.shape == (5, 300) and bool(((ncc >= -1) & (ncc <= 1)).all())
    assert float(ncc[2].median()) > 0.95  # the true depth: the windows match
    assert bool((ncc.argmax(0) == 2).float().mean() > 0.9)
    assert float(ncc[0].median()) < float(ncc[2].median()) - 0.2  # 3 px off: they do not


def test_a_flat_or_unseen_window_scores_minus_one():
    images, Ks, T, gt = scene(flat=True)
    uv = torch.tensor([[64.0, 48.0]])
    depths = gt[48, 64].view(1, 1, 1)
    assert float(ray_ncc(grey_images(images)[None], Ks[None], T[None], uv[None], depths)) == -1.0
    images, Ks, T, gt = scene()
    behind = torch.full((1, 1, 1), -5.0)  # behind the sources
    assert float(ray_ncc(grey_images(images)[None], Ks[None], T[None], uv[None], behind)) == -1.0


def same_outputs_then_backward(base: RayMVSNet, grown: RayMVSNet) -> None:
    """Assert that ``grown`` (loaded from ``base``) predicts what ``base`` does on a toy batch,
    then run one training loss of ``grown`` backwards (its gradients are the caller's to check)."""
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    rays = torch.randint(0, 32 * 48, (1, 200), generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        a, b = base(images, K, T, dmin, dmax, rays=rays), grown(images, K, T, dmin, dmax, rays=rays)
    for key in ("depth", "depth_sdf", "confidence", "sdf"):
        torch.testing.assert_close(b[key], a[key], atol=1e-5, rtol=1e-5)
    grown.train()
    out = grown(images, K, T, dmin, dmax, rays=rays, coarse_noise=0.5)
    loss = raymvsnet_loss(out, torch.full((1, 200), 5.0), torch.full((1, 8, 12), 5.0), dmax - dmin)
    loss["total"].backward()


def test_the_ncc_model_starts_as_the_model_it_grows_from_and_trains():
    torch.manual_seed(0)
    base = RayMVSNet().eval()
    grown = RayMVSNet(ModelConfig(use_ncc_feature=True)).eval()
    load_grown(grown, base.state_dict(), ncc_from=0)
    same_outputs_then_backward(base, grown)
    # the new input gets gradients (and so does everything else)
    w = grown.ray_field.ray_model.input_proj.weight
    assert w.grad[:, -1].abs().sum() > 0
    missing = [
        n for n, p in grown.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0
    ]
    assert missing == []


def test_the_scores_are_the_ncc_of_each_window_and_a_window_leaving_a_source_scores_minus_one():
    from raymvs_cli.core.geometry import relative_projection

    images, Ks, T, gt = scene()
    grey = grey_images(images)[None].double()  # (1, V, 1, H, W)
    V = grey.shape[1]
    # rays in the middle and at the left and right edges, whose windows may leave a source
    uv = torch.tensor([[40.0, 30.0], [70.0, 50.0], [2.5, 20.0], [2.0, 60.0], [W - 3.0, 40.0]])
    depths = gt[uv[:, 1].long(), uv[:, 0].round().long()].view(1, 1, -1)
    got = ray_ncc(grey.float(), Ks[None], T[None], uv[None], depths, top=V - 1)[0, 0]

    def bilinear(img: torch.Tensor, x: float, y: float) -> float:
        x0, y0 = min(int(x), W - 2), min(int(y), H - 2)
        fx, fy = x - x0, y - y0
        return float(
            img[y0, x0] * (1 - fx) * (1 - fy)
            + img[y0, x0 + 1] * fx * (1 - fy)
            + img[y0 + 1, x0] * (1 - fx) * fy
            + img[y0 + 1, x0 + 1] * fx * fy
        )

    def ncc(a: torch.Tensor, b: torch.Tensor) -> float:
        a, b = a - a.mean(), b - b.mean()
        return float((a * b).mean() / (a.square().mean() * b.square().mean()).sqrt())

    cut = 0
    for i in range(len(uv)):
        u, v = (float(c) for c in uv[i])
        d = float(depths[0, 0, i])
        window = [(u + dx, v + dy) for dy in range(-2, 3) for dx in range(-2, 3)]
        ref = torch.tensor([bilinear(grey[0, 0, 0], x, y) for x, y in window])
        scores = []
        for s in range(1, V):
            A, b = relative_projection(
                Ks[:1].double(), T[:1].double(), Ks[s : s + 1].double(), T[s : s + 1].double()
            )
            q = [
                A[0] @ torch.tensor([x, y, 1.0], dtype=torch.float64) * d + b[0] for x, y in window
            ]
            xy = [(float(p[0] / p[2]), float(p[1] / p[2])) for p in q]
            if all(0 <= x <= W - 1 and 0 <= y <= H - 1 for x, y in xy):
                scores.append(
                    ncc(ref, torch.tensor([bilinear(grey[0, s, 0], x, y) for x, y in xy]))
                )
            else:  # the window leaves the source
                scores.append(-1.0)
                cut += 1
        assert abs(float(got[i]) - sum(scores) / len(scores)) < 1e-3, i
    assert cut > 0  # the edge rays test the windows' bounds


def test_a_coarser_scale_averages_blocks_and_keeps_the_geometry():
    from raymvs_cli.models.extensions.ray_ncc import at_scale

    images, Ks, T, gt = scene()
    grey = grey_images(images)[None]  # (1, V, 1, H, W)
    uv = torch.tensor([[[40.0, 30.0], [0.0, 0.0], [W - 1.0, H - 1.0]]])
    g4, K4, uv4 = at_scale(grey, Ks[None], uv, 4)
    assert g4.shape == (1, grey.shape[1], 1, H // 4, W // 4)
    torch.testing.assert_close(g4[0, 1, 0, 2, 3], grey[0, 1, 0, 8:12, 12:16].mean())
    # a world point projects to (x + 0.5) / 4 - 0.5 in the coarser image
    X = torch.tensor([0.3, -0.2, 9.0, 1.0], dtype=torch.float64)
    for v in range(grey.shape[1]):
        cam = (T[v].double() @ X)[:3]
        full, coarse = Ks[v].double() @ cam, K4[0, v].double() @ cam
        torch.testing.assert_close(coarse[:2] / coarse[2], (full[:2] / full[2] + 0.5) / 4 - 0.5)
    torch.testing.assert_close(uv4[0, 1], torch.tensor([-0.375, -0.375]))
    # and the NCC there still peaks at the true depth of the textured plane
    rays = torch.tensor(
        [[u, v] for u in range(20, W - 20, 8) for v in range(16, H - 16, 8)]
    ).float()
    d = gt[rays[:, 1].long(), rays[:, 0].long()]
    depths = (d[None] * torch.tensor([0.8, 1.0, 1.25])[:, None])[None]
    g4, K4, r4 = at_scale(grey, Ks[None], rays[None], 4)
    ncc = ray_ncc(g4, K4, T[None], r4, depths, radius=2)[0]
    assert bool((ncc.argmax(0) == 1).float().mean() > 0.8)


def test_more_ncc_scales_start_as_the_model_they_grow_from_and_train():
    torch.manual_seed(0)
    base = RayMVSNet(ModelConfig(use_ncc_feature=True)).eval()
    grown = RayMVSNet(ModelConfig(use_ncc_feature=True, ncc_scales=(1, 4))).eval()
    assert grown.point_features == base.point_features + 1
    load_grown(grown, base.state_dict(), ncc_from=1)
    same_outputs_then_backward(base, grown)
    assert grown.ray_field.ray_model.input_proj.weight.grad[:, -1].abs().sum() > 0
    with pytest.raises(ValueError, match="NCC channels"):
        load_grown(base, grown.state_dict(), ncc_from=2)


def test_dropping_an_ncc_scale_is_the_model_with_that_channel_zeroed():
    torch.manual_seed(0)
    model = RayMVSNet(ModelConfig(use_ncc_feature=True, ncc_scales=(1, 4))).eval()
    with torch.no_grad():  # trained weights everywhere (random), then the scale-4 channel's zeroed
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    zeroed = RayMVSNet(model.config).eval()
    zeroed.load_state_dict(model.state_dict())
    with torch.no_grad():
        zeroed.ray_field.ray_model.input_proj.weight[:, -1] = 0  # the last point feature
        H_c = model.config.lstm_hidden
        zeroed.ray_field.mlp_s[0].weight[:, H_c + model.point_features - 1] = 0
    pruned = without_ncc_scales(model, (4,))
    assert pruned.config.ncc_scales == (1,) and pruned.point_features == model.point_features - 1
    assert not pruned.training and model.config.ncc_scales == (1, 4)  # the original is untouched
    same_outputs_then_backward(zeroed, pruned)
    # the other scale's channel is kept, not zeroed: dropping it changes the depths
    other = without_ncc_scales(model, (1,))
    images, K, T, dmin, dmax = toy_batch(H=32, W=48)
    rays = torch.randint(0, 32 * 48, (1, 200), generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        a = pruned.eval()(images, K, T, dmin, dmax, rays=rays)["depth"]
        b = other.eval()(images, K, T, dmin, dmax, rays=rays)["depth"]
    assert not torch.allclose(a, b, atol=1e-5)
    none = without_ncc_scales(model, (1, 4))
    assert not none.config.use_ncc_feature and none.point_features == model.point_features - 2
    with pytest.raises(ValueError, match="not among"):
        without_ncc_scales(model, (2,))
