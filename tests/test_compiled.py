"""The compiled NCC kernel (raymvs_cli/models/compiled.py): the same scores as the eager loop,
and the eager loop wherever compiling is off or fails."""

from __future__ import annotations

import logging

import pytest
import torch
from test_ncc_refine import H, W
from test_photo_search import RADIUS, N, plane_inputs

from raymvs_cli.models import compiled, photo_search
from raymvs_cli.models.photo_search import ncc_profile_dense


def profile(valid: torch.Tensor, top: int = 2):
    grey, Ks, T, _, _, centre, span = plane_inputs(shift=1.5)
    return ncc_profile_dense(grey, Ks, T, centre, span, valid, N, RADIUS, top, 0.01)


def sparse_valid() -> torch.Tensor:
    """Pixels to score in a few rows only (bands without any are skipped), and the last rows
    (the image is padded below to whole bands)."""
    valid = torch.zeros(H, W, dtype=torch.bool)
    valid[5:20:3, 7:90] = True
    valid[H - 3 :, :] = True
    valid[40, W - 1] = True
    return valid


@pytest.mark.skipif(not compiled.have_compiler(), reason="no C++ compiler for TorchInductor")
@pytest.mark.parametrize("valid", ["all", "sparse"])
def test_the_compiled_profile_equals_the_eager_one(monkeypatch, caplog, valid):
    mask = torch.ones(H, W, dtype=torch.bool) if valid == "all" else sparse_valid()
    calls = []
    original = photo_search._profile_in_fixed_bands
    monkeypatch.setattr(
        photo_search,
        "_profile_in_fixed_bands",
        lambda *a, **k: calls.append(1) or original(*a, **k),
    )
    monkeypatch.setenv("RAYMVS_COMPILE", "auto")  # a small image: not worth compiling
    eager, std_eager = profile(mask)
    assert not calls
    monkeypatch.setenv("RAYMVS_COMPILE", "1")  # at any size; a failure raises
    monkeypatch.setattr(compiled, "_ready", set())  # as in a new process
    with caplog.at_level(logging.INFO, logger="raymvs_cli.models.compiled"):
        fused, std_fused = profile(mask)
        assert calls, "the compiled path did not run"
        said = [r.message for r in caplog.records]
        profile(mask)
    # the user hears once per shape that a kernel is being prepared (it may take seconds)
    assert said[0].startswith(
        f"preparing the compiled kernel for the NCC search of {W}x{H} images with 2 source(s)"
    )
    assert said[1].startswith("compiled kernel for the NCC search of") and " ready in " in said[1]
    assert len(said) == 2 and len(caplog.records) == 2  # not again for the same shapes
    torch.testing.assert_close(std_fused, std_eager, rtol=0, atol=0)
    assert (fused[:, ~mask] == -1).all()
    torch.testing.assert_close(fused, eager, rtol=0, atol=1e-4)
    assert (fused[:, mask] > -1).float().mean() > 0.5  # most scored, not all -1


def test_a_failing_compilation_falls_back_to_the_eager_loop(monkeypatch, caplog):
    monkeypatch.setattr(photo_search, "COMPILE_MIN_PIXELS", 0)
    monkeypatch.setattr(compiled, "have_compiler", lambda: True)
    monkeypatch.setattr(compiled, "_failed", set())
    monkeypatch.setenv("RAYMVS_COMPILE", "0")
    eager, _ = profile(sparse_valid())

    def broken(*args, **kwargs):
        raise RuntimeError("g++: not found\nmore lines")

    monkeypatch.setattr(compiled, "_compiled", lambda fn: broken)
    monkeypatch.setenv("RAYMVS_COMPILE", "auto")
    with caplog.at_level(logging.WARNING, logger="raymvs_cli.models.compiled"):
        first, _ = profile(sparse_valid())
        second, _ = profile(sparse_valid())
    torch.testing.assert_close(first, eager, rtol=0, atol=0)
    torch.testing.assert_close(second, eager, rtol=0, atol=0)
    warnings = [r for r in caplog.records if "unavailable" in r.message]
    assert len(warnings) == 1 and "g++: not found" in warnings[0].message  # warned once
    assert "more lines" not in warnings[0].message
    monkeypatch.setenv("RAYMVS_COMPILE", "1")  # forced: the failure is the user's to see
    monkeypatch.setattr(compiled, "_failed", set())
    with pytest.raises(RuntimeError, match="g\\+\\+: not found"):
        profile(sparse_valid())


def test_the_setting_and_where_compiling_is_skipped(monkeypatch, tmp_path):
    monkeypatch.setenv("RAYMVS_COMPILE", "sometimes")
    with pytest.raises(ValueError, match="RAYMVS_COMPILE must be one of auto, 0, 1"):
        compiled.compile_mode()
    monkeypatch.setenv("RAYMVS_COMPILE", "0")
    assert compiled.kernel(photo_search._offset_scores, torch.device("cpu")) is None
    monkeypatch.setenv("RAYMVS_COMPILE", "1")
    assert compiled.kernel(photo_search._offset_scores, torch.device("cuda")) is None  # eager
    cpu, fn = torch.device("cpu"), photo_search._offset_scores
    assert compiled.kernel(fn, cpu, pays=False) is not None  # "1": whatever the size
    monkeypatch.setenv("RAYMVS_COMPILE", "auto")
    monkeypatch.setattr(compiled, "have_compiler", lambda: True)
    assert compiled.kernel(fn, cpu, pays=True) is not None
    assert compiled.kernel(fn, cpu, pays=False) is None
    monkeypatch.setattr(compiled, "have_compiler", lambda: False)
    assert compiled.kernel(fn, cpu, pays=True) is None
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compiled.cache_dir() == tmp_path / "raymvs" / "torchinductor"
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    assert compiled.cache_dir() == tmp_path / "mine"


def test_a_bad_setting_fails_before_any_depth_work(monkeypatch):
    from raymvs_cli.models.config import ModelConfig
    from raymvs_cli.models.raymvsnet import RayMVSNet
    from raymvs_cli.pipeline import model_predictor

    monkeypatch.setenv("RAYMVS_COMPILE", "yes")
    with pytest.raises(ValueError, match="RAYMVS_COMPILE must be one of auto, 0, 1, got 'yes'"):
        model_predictor(RayMVSNet(ModelConfig()))
