"""The native CPU kernels (raymvs_cli/native/kernels.py): the same numbers as the PyTorch code
they stand in for, and the PyTorch code wherever they are off or cannot be built."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from _planes import look_at
from test_ncc_refine import H, W, scene
from test_photo_search import RADIUS, N, plane_inputs

from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.cost_volume import CostVolume, depth_hypotheses
from raymvs_cli.models.extensions.photo_search import ncc_profile_dense
from raymvs_cli.models.extensions.ray_ncc import grey_images, ray_ncc
from raymvs_cli.models.raymvsnet import RayMVSNet
from raymvs_cli.mvs.inference import inference_layout
from raymvs_cli.native import kernels as native

needs_compiler = pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")


def profile(valid: torch.Tensor, top: int = 2, sources: int = 2):
    """The NCC profile of the textured plane; with ``sources`` > 2 the extra sources are the
    two real ones with noise added (different scores, so that the best ones are chosen)."""
    grey, Ks, T, _, _, centre, span = plane_inputs(shift=1.5)
    extra = sources - 2
    if extra:
        g = torch.Generator().manual_seed(extra)
        picks = [1 + i % 2 for i in range(extra)]
        noisy = grey[picks] + 0.05 * torch.randn(grey[picks].shape, generator=g)
        grey, Ks, T = torch.cat([grey, noisy]), torch.cat([Ks, Ks[picks]]), torch.cat([T, T[picks]])
    return ncc_profile_dense(grey, Ks, T, centre, span, valid, N, RADIUS, top, 0.01)


def sparse_valid() -> torch.Tensor:
    """Pixels to score in a few rows only (bands without any are skipped), the last rows, a
    single pixel at the right border."""
    valid = torch.zeros(H, W, dtype=torch.bool)
    valid[5:20:3, 7:90] = True
    valid[H - 3 :, :] = True
    valid[40, W - 1] = True
    return valid


@needs_compiler
@pytest.mark.parametrize(
    "valid, top, sources",
    [("all", 2, 2), ("sparse", 2, 2), ("all", 2, 4), ("sparse", 3, 5), ("all", 1, 3)],
)
def test_the_native_ncc_search_equals_the_pytorch_one(monkeypatch, valid, top, sources):
    mask = torch.ones(H, W, dtype=torch.bool) if valid == "all" else sparse_valid()
    monkeypatch.setenv("RAYMVS_COMPILE", "0")
    eager, std_eager = profile(mask, top, sources)
    monkeypatch.setenv("RAYMVS_COMPILE", "1")  # a failure raises
    assert native.library() is not None
    fast, std_fast = profile(mask, top, sources)
    torch.testing.assert_close(std_fast, std_eager, rtol=0, atol=0)  # computed before
    assert (fast[:, ~mask] == -1).all()
    torch.testing.assert_close(fast, eager, rtol=0, atol=1e-4)
    assert (fast[:, mask] > -1).float().mean() > 0.5  # most scored, not all -1
    assert not torch.equal(fast, eager) or sources == 2  # it did run another code path


@needs_compiler
@pytest.mark.parametrize("top, sources", [(2, 2), (2, 4), (1, 3)])
def test_the_native_ray_ncc_equals_the_pytorch_one(monkeypatch, top, sources):
    images, Ks, T, gt = scene()
    grey = grey_images(images)
    picks = [1 + i % 2 for i in range(sources - 2)]  # extra sources: the real ones with noise
    noise = 0.05 * torch.randn(grey[picks].shape, generator=torch.Generator().manual_seed(1))
    grey, Ks, T = (
        torch.cat([grey, grey[picks] + noise]),
        torch.cat([Ks, Ks[picks]]),
        T[[0, 1, 2] + picks],
    )
    g = torch.Generator().manual_seed(0)
    R = 400
    uv = torch.rand(2, R, 2, generator=g) * torch.tensor([W + 4.0, H + 4.0]) - 2  # fractional,
    d = gt[uv[..., 1].long().clamp(0, H - 1), uv[..., 0].long().clamp(0, W - 1)]  # some outside
    depths = d[:, None] * torch.linspace(0.8, 1.2, 7)[None, :, None]  # (2, 7, R)
    depths[1, 0, :5] = -3.0  # behind the sources
    args = (grey.expand(2, *grey.shape), Ks.expand(2, *Ks.shape), T.expand(2, *T.shape), uv, depths)
    monkeypatch.setenv("RAYMVS_COMPILE", "0")
    eager = ray_ncc(*args, radius=2, top=top)
    monkeypatch.setenv("RAYMVS_COMPILE", "1")
    with torch.no_grad():
        fast = ray_ncc(*args, radius=2, top=top)
    assert fast.shape == eager.shape == (2, 7, R)
    torch.testing.assert_close(fast, eager, rtol=0, atol=1e-4)
    assert (fast[1, 0, :5] == -1).all()
    assert 0.05 < (eager == -1).float().mean() < 0.9  # both: windows seen and not seen
    # with gradients through the depths (training), the PyTorch code runs
    grad_depths = depths.clone().requires_grad_()
    ray_ncc(*args[:4], grad_depths, radius=2, top=top).sum().backward()
    assert grad_depths.grad is not None


def volume_inputs(B: int = 2, V: int = 4, C: int = 16, h: int = 20, w: int = 24):
    """Features and cameras of a small rig; the last source looks away from most of the
    reference's view (a source that counts only at some pixels and planes)."""
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(B, V, C, h, w, generator=g)
    K = torch.tensor([[20.0, 0, w / 2 - 0.5], [0, 20.0, h / 2 - 0.5], [0, 0, 1]])
    poses = []
    for b in range(B):
        centres = [(0.0, 0.0, 0.0), (0.6, 0.1 * b, 0.0), (-0.5, -0.3, 0.2), (3.0, 0.0, 0.0)]
        targets = [(0.0, 0.0, 6.0)] * 3 + [(9.0, 0.0, 2.0)]
        poses.append(
            torch.as_tensor(
                np.stack([look_at(c, t) for c, t in zip(centres, targets, strict=True)])
            )
        )
    T = torch.stack(poses).float()[:, :V]
    hyp = depth_hypotheses(torch.tensor([3.0, 4.0][:B]), torch.tensor([9.0, 8.0][:B]), 12)
    return feats, K.expand(B, V, 3, 3).contiguous(), T, hyp


@needs_compiler
def test_the_native_cost_volume_equals_the_pytorch_one(monkeypatch):
    monkeypatch.setenv("RAYMVS_COMPILE", "1")
    feats, K, T, hyp = volume_inputs()
    with torch.no_grad():
        reference = CostVolume()(feats, K, T, hyp)
        fast = native.NativeCostVolume()(feats, K, T, hyp)
    assert fast.shape == reference.shape
    assert fast.is_contiguous(memory_format=torch.channels_last_3d)  # the U-Net's layout
    torch.testing.assert_close(fast, reference, rtol=1e-5, atol=1e-5)
    assert (reference > 0).float().mean() > 0.5
    with torch.no_grad():  # one source
        one = native.NativeCostVolume()(feats[:, :2], K[:, :2], T[:, :2], hyp)
        torch.testing.assert_close(one, CostVolume()(feats[:, :2], K[:, :2], T[:, :2], hyp))
    # with gradients (training), and for a reference alone, the PyTorch code runs
    grad_feats = feats.clone().requires_grad_()
    trained = native.NativeCostVolume()(grad_feats, K, T, hyp)
    trained.sum().backward()
    assert grad_feats.grad is not None
    with torch.no_grad():
        alone = native.NativeCostVolume()(feats[:, :1], K[:, :1], T[:, :1], hyp)
    assert (alone == 0).all()


@needs_compiler
def test_inference_swaps_in_the_native_cost_volume_only_where_it_runs(monkeypatch):
    model = RayMVSNet(ModelConfig())
    monkeypatch.setenv("RAYMVS_COMPILE", "0")
    inference_layout(model, torch.device("cpu"))
    assert type(model.cost_volume) is CostVolume
    monkeypatch.setenv("RAYMVS_COMPILE", "auto")
    inference_layout(model, torch.device("cpu"))
    assert type(model.cost_volume) is native.NativeCostVolume
    assert not list(model.cost_volume.parameters())  # no weights to carry
    assert set(model.state_dict()) == set(RayMVSNet(ModelConfig()).state_dict())


@needs_compiler
def test_the_kernels_give_the_same_numbers_on_any_number_of_threads(monkeypatch):
    """Each output is computed whole by one thread (a band, a plane, a block of rays), so the
    results do not depend on how many there are."""
    monkeypatch.setenv("RAYMVS_COMPILE", "1")
    feats, K, T, hyp = volume_inputs()
    images, Ks, Ts, gt = scene()
    uv = torch.rand(1, 300, 2, generator=torch.Generator().manual_seed(2)) * torch.tensor(
        [W - 1.0, H - 1.0]
    )
    depths = (
        gt[uv[..., 1].long(), uv[..., 0].long()][:, None] * torch.tensor([0.9, 1.0, 1.1])[:, None]
    )
    grey = grey_images(images)[None]
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 3):
            torch.set_num_threads(n)
            with torch.no_grad():
                results.append(
                    (
                        native.NativeCostVolume()(feats, K, T, hyp),
                        profile(torch.ones(H, W, dtype=torch.bool))[0],
                        ray_ncc(grey, Ks[None], Ts[None], uv, depths),
                    )
                )
    finally:
        torch.set_num_threads(threads)
    for one, three in zip(*results, strict=True):
        assert torch.equal(one, three)


def test_without_a_compiler_the_pytorch_code_runs_with_one_warning(monkeypatch, caplog):
    monkeypatch.setenv("RAYMVS_COMPILE", "0")
    eager, _ = profile(sparse_valid())
    monkeypatch.setattr(native, "_state", {})  # as in a new process
    monkeypatch.setattr(native, "find_compiler", lambda: None)
    monkeypatch.setenv("RAYMVS_COMPILE", "auto")
    with caplog.at_level(logging.WARNING, logger="raymvs_cli.native.kernels"):
        first, _ = profile(sparse_valid())
        second, _ = profile(sparse_valid())
    torch.testing.assert_close(first, eager, rtol=0, atol=0)
    torch.testing.assert_close(second, eager, rtol=0, atol=0)
    warnings = [r.message for r in caplog.records]
    assert len(warnings) == 1 and "no C compiler found" in warnings[0]  # warned once
    monkeypatch.setenv("RAYMVS_COMPILE", "1")  # forced: the failure is the user's to see
    with pytest.raises(RuntimeError, match="no C compiler found"):
        profile(sparse_valid())


def test_a_failing_compilation_says_why_and_leaves_nothing_behind(monkeypatch, tmp_path, caplog):
    monkeypatch.setattr(native, "_state", {})
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    script = tmp_path / "broken-cc"
    script.write_text("#!/bin/sh\necho 'cc1: error: bad flag' >&2\nexit 1\n")
    script.chmod(0o755)
    monkeypatch.setenv("CC", str(script))
    monkeypatch.setenv("RAYMVS_COMPILE", "auto")
    with caplog.at_level(logging.WARNING, logger="raymvs_cli.native.kernels"):
        assert native.library() is None
    assert "broken-cc failed: cc1: error: bad flag" in caplog.records[-1].message
    assert list((tmp_path / "raymvs" / "native").iterdir()) == []  # no half-written library


@needs_compiler
def test_the_kernels_are_compiled_once_per_machine(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("RAYMVS_COMPILE", "auto")
    monkeypatch.setattr(native, "_state", {})
    assert native.library() is not None
    built = list((tmp_path / "raymvs" / "native").glob("*.so"))
    assert len(built) == 1
    runs = []
    monkeypatch.setattr(native.subprocess, "run", lambda *a, **k: runs.append(a))
    monkeypatch.setattr(native, "_state", {})  # another process: loads, does not compile
    assert native.library() is not None
    assert runs == []


def test_the_setting(monkeypatch, tmp_path):
    monkeypatch.setenv("RAYMVS_COMPILE", "sometimes")
    with pytest.raises(ValueError, match="RAYMVS_COMPILE must be one of auto, 0, 1"):
        native.compile_mode()
    monkeypatch.setenv("RAYMVS_COMPILE", "0")
    assert native.library() is None
    monkeypatch.setenv("RAYMVS_COMPILE", "1")
    assert native.library("cuda") is None  # GPUs run the PyTorch code
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert native.cache_dir() == tmp_path / "raymvs" / "native"


def test_a_bad_setting_fails_before_any_depth_work(monkeypatch):
    from raymvs_cli.pipeline import model_predictor

    monkeypatch.setenv("RAYMVS_COMPILE", "yes")
    with pytest.raises(ValueError, match="RAYMVS_COMPILE must be one of auto, 0, 1, got 'yes'"):
        model_predictor(RayMVSNet(ModelConfig()))
