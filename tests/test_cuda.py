"""The GPU path (marked ``cuda``; skipped without a CUDA device): inference, NCC refinement, the
feature cache and a training step on the GPU agree with the CPU.

Run on a machine with a GPU with ``pytest -m cuda`` (``benchmarks/gpu_check.sh`` does).
"""

import numpy as np
import pytest
import torch
from _planes import look_at

from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.epipolar_transformer import attention_cf
from raymvs_cli.models.raymvsnet import RayMVSNet
from raymvs_cli.mvs.feature_cache import FeatureCache
from raymvs_cli.mvs.inference import RAY_CHUNK, predict_depth
from raymvs_cli.mvs.ncc_refine import NccOptions, ncc_refine

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
]

SMALL = dict(unet_base_channels=8, volume_feature_channels=8, num_depth=16, volume_channels=4)


def _rig(width=160, height=128, views=4, seed=0):
    """Photos of a random-texture fronto-parallel plane at depth 600 from a small rig."""
    import cv2

    rng = np.random.default_rng(seed)
    f = 1.5 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    tex = cv2.GaussianBlur(rng.random((512, 512, 3)).astype(np.float32), (0, 0), 1.5)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    centers = [np.zeros(3)] + [
        40.0 * np.array([np.cos(a), np.sin(a), 0]) for a in np.linspace(0, 6.28, views - 1, False)
    ]
    Ts = [look_at(c, np.array([0.0, 0.0, 600.0])) for c in centers]
    s = 400.0 / 512  # mm per texel of the plane z = 600, centred on the axis
    A = np.array([[s, 0, -200.0], [0, s, -200.0], [0, 0, 1.0]])
    images = []
    for T in Ts:
        R, t = T[:3, :3], T[:3, 3]
        H = K @ np.stack([R[:, 0], R[:, 1], R @ np.array([0, 0, 600.0]) + t], 1) @ A
        images.append(cv2.warpPerspective(tex, H, (width, height), flags=cv2.INTER_LINEAR))
    images = np.stack(images).transpose(0, 3, 1, 2).astype(np.float32)
    Ks = np.repeat(K[None], views, 0).astype(np.float32)
    return images, Ks, np.stack(Ts).astype(np.float32)


def _model(device, **config):
    torch.manual_seed(0)
    return RayMVSNet(ModelConfig(**{**SMALL, **config})).to(device).eval()


def test_predict_depth_on_the_gpu_matches_the_cpu():
    images, K, T = _rig()
    cpu = predict_depth(_model("cpu"), images, K, T, 500.0, 700.0, min_confidence=0.0)
    gpu = predict_depth(_model("cuda"), images, K, T, 500.0, 700.0, min_confidence=0.0)
    interval = (700.0 - 500.0) / (SMALL["num_depth"] - 1)
    diff = np.abs(gpu["depth"] - cpu["depth"]) / interval
    assert np.median(diff) < 0.01 and np.quantile(diff, 0.99) < 0.2
    assert np.abs(gpu["confidence"] - cpu["confidence"]).max() < 1e-2


def test_ncc_refinement_on_the_gpu_matches_the_cpu():
    images, K, T = (torch.from_numpy(a) for a in _rig())
    depth = torch.full(images.shape[-2:], 600.0) + 3.0  # 3 mm off the plane
    interval = torch.full_like(depth, 2.0)
    d_cpu, a_cpu, _ = ncc_refine(images, K, T, depth, interval, NccOptions())
    d_gpu, a_gpu, _ = ncc_refine(images.cuda(), K.cuda(), T.cuda(), depth.cuda(), interval.cuda())
    both = a_cpu & a_gpu.cpu()
    assert both.float().mean() > 0.5
    assert (d_gpu.cpu()[both] - d_cpu[both]).abs().median() < 0.05
    assert (d_cpu[a_cpu] - 600.0).abs().median() < 0.5  # it found the plane


def test_batched_attention_matches_the_cpu_loops():
    q, k, v = torch.randn(3, 8, 5, 4096, device="cuda").unbind(0)
    bias = torch.zeros(5, 4096, device="cuda").masked_fill(torch.rand(5, 4096) < 0.2, -1e4)
    bias[0] = 0
    loops = attention_cf(q.cpu(), k.cpu(), v.cpu(), bias.cpu(), batched=False)
    batched = attention_cf(q, k, v, bias, batched=True)
    torch.testing.assert_close(batched.cpu(), loops, atol=1e-5, rtol=1e-5)


def test_feature_cache_hashes_the_host_copy(monkeypatch):
    images, K, T = _rig()
    model, cache = _model("cuda"), FeatureCache()
    hashed = []
    digest = FeatureCache.digest

    def spy(image):
        hashed.append(image.device.type)
        return digest(image)

    monkeypatch.setattr(FeatureCache, "digest", staticmethod(spy))
    first = predict_depth(model, images, K, T, 500.0, 700.0, feature_cache=cache)
    again = predict_depth(model, images, K, T, 500.0, 700.0, feature_cache=cache)
    assert hashed and set(hashed) == {"cpu"}  # never a GPU image copied back to hash it
    assert cache.hits == images.shape[0] and cache.misses == images.shape[0]
    np.testing.assert_array_equal(first["depth"], again["depth"])
    assert RAY_CHUNK["cuda"] > RAY_CHUNK["cpu"]


def test_a_training_step_runs_on_the_gpu(tmp_path):
    """A training step on the GPU: the rays are drawn with a generator on the weights' device
    (torch.multinomial of CUDA weights with a CPU generator fails)."""
    from raymvs_cli.train import TrainConfig, Trainer

    class Plane(torch.utils.data.Dataset):
        def __len__(self):
            return 2

        def __getitem__(self, i):
            images, K, T = _rig(seed=i)
            depth = torch.full(images.shape[-2:], 600.0)
            return {
                "images": torch.from_numpy(images),
                "K": torch.from_numpy(K),
                "cam_from_world": torch.from_numpy(T),
                "depth": depth,
                "edges": torch.zeros_like(depth),
                "depth_min": torch.tensor(500.0),
                "depth_max": torch.tensor(700.0),
            }

    cfg = TrainConfig(
        batch_size=1,
        crop=(128, 160),
        rays_per_sample=256,
        workers=0,
        val_samples=1,
        val_rays=256,
        epochs=1,
        steps_per_epoch=2,
        warmup_steps=0,
        precision="bf16",
        device="cuda",
    )
    trainer = Trainer(tmp_path / "run", Plane(), Plane(), cfg, ModelConfig(**SMALL))
    batch = {k: v[None].cuda() for k, v in Plane()[0].items()}
    before = {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}
    losses = trainer.train_step(batch)
    assert all(np.isfinite(v) for v in losses.values())
    after = trainer.model.state_dict()
    assert next(trainer.model.parameters()).is_cuda
    assert any(not torch.equal(before[k], after[k]) for k in before)  # it learned something
