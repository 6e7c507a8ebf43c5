"""The native CPU kernels (raymvs_cli/native/): the same numbers as the PyTorch code they stand
in for, and the PyTorch code wherever they are off or cannot be built; the wrappers' argument
checks; the C signatures; a cache that loads only this user's files, keyed on the compiler and
the CPU."""

from __future__ import annotations

import ast
import ctypes
import logging
import os
import re
import stat
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from _planes import look_at
from test_ncc_refine import H, W, scene
from test_photo_search import RADIUS, N, plane_inputs

from raymvs_cli import native
from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.cost_volume import CostVolume, depth_hypotheses
from raymvs_cli.models.extensions.photo_search import ncc_profile_dense
from raymvs_cli.models.extensions.ray_ncc import grey_images, ray_ncc
from raymvs_cli.models.raymvsnet import RayMVSNet
from raymvs_cli.mvs.inference import inference_layout
from raymvs_cli.mvs.native_cost_volume import NativeCostVolume
from raymvs_cli.native import abi, build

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
        fast = NativeCostVolume()(feats, K, T, hyp)
        strided = feats.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
        assert torch.equal(NativeCostVolume()(strided, K, T, hyp), fast)  # features: any strides
    assert fast.shape == reference.shape
    assert fast.is_contiguous(memory_format=torch.channels_last_3d)  # the U-Net's layout
    torch.testing.assert_close(fast, reference, rtol=1e-5, atol=1e-5)
    assert (reference > 0).float().mean() > 0.5
    with torch.no_grad():  # one source
        one = NativeCostVolume()(feats[:, :2], K[:, :2], T[:, :2], hyp)
        torch.testing.assert_close(one, CostVolume()(feats[:, :2], K[:, :2], T[:, :2], hyp))
    # with gradients (training), and for a reference alone, the PyTorch code runs
    grad_feats = feats.clone().requires_grad_()
    trained = NativeCostVolume()(grad_feats, K, T, hyp)
    trained.sum().backward()
    assert grad_feats.grad is not None
    with torch.no_grad():
        alone = NativeCostVolume()(feats[:, :1], K[:, :1], T[:, :1], hyp)
    assert (alone == 0).all()


@needs_compiler
def test_inference_swaps_in_the_native_cost_volume_only_where_it_runs(monkeypatch):
    model = RayMVSNet(ModelConfig())
    monkeypatch.setenv("RAYMVS_COMPILE", "0")
    inference_layout(model, torch.device("cpu"))
    assert type(model.cost_volume) is CostVolume
    monkeypatch.setenv("RAYMVS_COMPILE", "auto")
    inference_layout(model, torch.device("cpu"))
    assert type(model.cost_volume) is NativeCostVolume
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
                        NativeCostVolume()(feats, K, T, hyp),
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
    monkeypatch.setattr(build, "_state", {})  # as in a new process
    monkeypatch.setattr(build, "find_compiler", lambda: None)
    monkeypatch.setenv("RAYMVS_COMPILE", "auto")
    with caplog.at_level(logging.WARNING, logger="raymvs_cli.native.build"):
        first, _ = profile(sparse_valid())
        second, _ = profile(sparse_valid())
    torch.testing.assert_close(first, eager, rtol=0, atol=0)
    torch.testing.assert_close(second, eager, rtol=0, atol=0)
    warnings = [r.message for r in caplog.records]
    assert len(warnings) == 1 and "no C compiler found" in warnings[0]  # warned once
    monkeypatch.setenv("RAYMVS_COMPILE", "1")  # forced: the failure is the user's to see
    with pytest.raises(RuntimeError, match="no C compiler found"):
        profile(sparse_valid())


def fake_compiler(tmp_path: Path, compile_step: str) -> Path:
    """A compiler that answers --version, else runs ``compile_step`` ($out: the file after -o)."""
    script = tmp_path / "fake-cc"
    script.write_text(
        "#!/bin/sh\n"
        'if [ "$1" = --version ]; then echo "fake-cc 1.0"; exit 0; fi\n'
        'out=""; prev=""; for a in "$@"; do [ "$prev" = -o ] && out="$a"; prev="$a"; done\n'
        f"{compile_step}\n"
    )
    script.chmod(0o755)
    return script


@pytest.fixture
def fresh_cache(monkeypatch, tmp_path):
    """An empty cache folder, a new process's state and RAYMVS_COMPILE=auto, with the
    compilations counted (``builds``: their targets) and the files loaded recorded (``opened``:
    their ``lstat`` when loaded)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("RAYMVS_COMPILE", "auto")
    monkeypatch.setattr(build, "_state", {})
    folder = tmp_path / "cache" / "raymvs" / "native"
    cache = SimpleNamespace(tmp=tmp_path, folder=folder, builds=[], opened=[])
    compile_, open_ = build._compile, build._open
    monkeypatch.setattr(
        build, "_compile", lambda cc, to: cache.builds.append(to) or compile_(cc, to)
    )
    monkeypatch.setattr(
        build, "_open", lambda path: cache.opened.append(os.lstat(path)) or open_(path)
    )
    return cache


def test_a_failing_compilation_says_why_and_leaves_nothing_behind(monkeypatch, fresh_cache, caplog):
    cc = fake_compiler(fresh_cache.tmp, "echo 'cc1: error: bad flag' >&2; exit 1")
    monkeypatch.setenv("CC", str(cc))
    with caplog.at_level(logging.WARNING, logger="raymvs_cli.native.build"):
        assert native.library() is None
    assert "fake-cc failed: cc1: error: bad flag" in caplog.records[-1].message
    assert list(fresh_cache.folder.iterdir()) == []  # no half-written library
    cc.write_text("#!/bin/sh\necho 'no such option' >&2\nexit 1\n")  # --version fails too
    monkeypatch.setattr(build, "_state", {})
    with pytest.raises(RuntimeError, match="fake-cc --version failed: no such option"):
        build._load()


@needs_compiler
def test_the_kernels_are_compiled_once_per_machine(monkeypatch, fresh_cache):
    assert native.library() is not None
    built = list(fresh_cache.folder.glob("*.so"))
    assert len(built) == 1 and len(fresh_cache.builds) == 1
    assert not os.stat(built[0]).st_mode & 0o022 and not os.stat(fresh_cache.folder).st_mode & 0o077
    monkeypatch.setattr(build, "_state", {})  # another process: loads, does not compile
    assert native.library() is not None
    assert len(fresh_cache.builds) == 1 and len(fresh_cache.opened) == 2


@needs_compiler
@pytest.mark.parametrize("kind", ["chmod g+w", "link", "folder chmod a+w"])
def test_a_cached_library_others_could_change_is_rebuilt_not_loaded(monkeypatch, fresh_cache, kind):
    target = build.library_path(native.find_compiler())
    assert native.library() is not None
    if kind == "chmod g+w":
        target.chmod(target.stat().st_mode | stat.S_IWGRP)
    elif kind == "link":
        os.replace(target, fresh_cache.folder / "elsewhere.so")
        target.symlink_to(fresh_cache.folder / "elsewhere.so")
    else:  # the folder: made private first, and nothing in it trusted
        fresh_cache.folder.chmod(0o777)
    before = os.lstat(target).st_ino
    monkeypatch.setattr(build, "_state", {})  # a new process
    assert native.library() is not None
    assert len(fresh_cache.builds) == 2  # rebuilt, into a fresh file
    loaded = fresh_cache.opened[-1]
    assert loaded.st_ino != before and loaded.st_ino == os.lstat(target).st_ino
    assert stat.S_ISREG(loaded.st_mode) and not loaded.st_mode & 0o022
    assert not os.stat(fresh_cache.folder).st_mode & 0o022


@needs_compiler
def test_another_users_cache_folder_is_not_used(monkeypatch, fresh_cache, caplog):
    fresh_cache.folder.mkdir(parents=True)
    monkeypatch.setattr(build, "_uid", lambda: os.getuid() + 1)  # the folder: someone else's
    with caplog.at_level(logging.WARNING, logger="raymvs_cli.native.build"):
        assert native.library() is not None
    assert "is not this user's" in caplog.records[-1].message
    assert list(fresh_cache.folder.iterdir()) == []  # built and loaded elsewhere
    assert not fresh_cache.builds[0].parent.exists()  # and that folder removed


@needs_compiler
def test_a_library_that_does_not_load_is_rebuilt_once_then_the_pytorch_code_runs(
    monkeypatch, fresh_cache, caplog
):
    target = build.library_path(native.find_compiler())
    fresh_cache.folder.mkdir(parents=True, mode=0o700)
    target.write_bytes(b"not a library")
    target.chmod(0o755)
    assert native.library() is not None  # rebuilt once, then loaded
    assert len(fresh_cache.builds) == 1 and len(fresh_cache.opened) == 2
    # a compiler whose output never loads: rebuilt once, then one warning
    monkeypatch.setenv("CC", str(fake_compiler(fresh_cache.tmp, 'echo junk > "$out"')))
    fresh_cache.builds.clear()
    for _ in range(2):  # the first process builds it, the next finds it cached
        monkeypatch.setattr(build, "_state", {})
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="raymvs_cli.native.build"):
            assert native.library() is None
            assert native.library() is None
        assert len(caplog.records) == 1 and "native kernels unavailable" in caplog.messages[0]
    assert len(fresh_cache.builds) == 2


def test_the_cache_key_holds_the_compiler_version_and_the_cpu(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cc = str(fake_compiler(tmp_path, "exit 1"))
    first = build.library_path(cc)
    assert build.compiler_version(cc) == "fake-cc 1.0" and first.parent == build.cache_dir()
    assert first == build.library_path(cc)
    monkeypatch.setattr(build, "compiler_version", lambda c: "fake-cc 2.0")
    second = build.library_path(cc)
    monkeypatch.setattr(build, "cpu_features", lambda: "x86_64 sse2")
    assert len({first, second, build.library_path(cc)}) == 3


def test_the_cpu_features_on_every_os(monkeypatch):
    monkeypatch.setattr(build.platform, "machine", lambda: "m1")
    monkeypatch.setattr(build.platform, "processor", lambda: "")
    intel = ("-n", "machdep.cpu.features", "machdep.cpu.leaf7_features")
    sysctl = {
        intel: "FPU SSE AVX1.0\nAVX2",
        ("hw.optional",): "hw.optional.a.F16: 1\nhw.optional.a.BF16: 0\nhw.optional.neon: 1",
        ("-n", "machdep.cpu.brand_string"): "Apple M9",
        ("-n", "hw.model"): "Some CPU",
    }
    monkeypatch.setattr(build, "_sysctl", lambda *a: sysctl.get(a, ""))
    monkeypatch.setattr(build, "_cpuinfo", lambda *k: {"flags": "fpu avx2"}.get(k[0], ""))
    monkeypatch.setattr(build.platform, "system", lambda: "Linux")
    assert build.cpu_features() == "m1 fpu avx2"
    monkeypatch.setattr(build.platform, "system", lambda: "Darwin")  # an Intel Mac
    assert build.cpu_features() == "m1 FPU SSE AVX1.0\nAVX2"
    del sysctl[intel]  # Apple silicon
    assert build.cpu_features() == "m1 hw.optional.a.F16 hw.optional.neon"
    del sysctl[("hw.optional",)]  # neither to be read: the brand string
    assert build.cpu_features() == "m1 Apple M9"
    monkeypatch.setattr(build.platform, "system", lambda: "FreeBSD")
    assert build.cpu_features() == "m1 Some CPU"


def test_the_signatures_are_the_c_prototypes():
    """abi's parameters, by name and type, are those of the C functions in src/."""
    text = "\n".join(p.read_text() for p in build.SRC.glob("*.c"))
    pointee = {"float": torch.float32, "uint8_t": torch.uint8}
    scalar = {"int": ctypes.c_int, "float": ctypes.c_float}
    for fn in abi.FUNCTIONS:
        decls = re.search(rf"^int {fn.symbol}\(([^)]*)\)", text, re.M).group(1).split(",")
        params = []
        for decl in decls:
            kind, star, name = re.fullmatch(r"\s*(?:const )?(\w+) (\*?)(\w+)\s*", decl).groups()
            pointer = abi.Param(name, ctypes.c_void_p, pointee.get(kind))
            params.append(pointer if star else abi.Param(name, scalar[kind]))
        assert tuple(params) == fn.params, fn.symbol


def test_the_native_package_sits_below_the_models():
    """raymvs_cli.native imports nothing of raymvs_cli but itself and the core."""
    for path in Path(native.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                modules = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                assert node.level <= 2, path
                base = "raymvs_cli.native"[: {0: 0, 1: 17, 2: 10}[node.level]]
                base = ".".join(x for x in (base, node.module) if x)
                modules = [base] if node.module else [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for name in modules:
                if name.split(".")[0] == "raymvs_cli":
                    assert name.startswith(("raymvs_cli.native", "raymvs_cli.core")), (path, name)


class SpyLibrary:
    """Stands in for the library: records the calls, returns 0 (no pointer is read)."""

    def __init__(self):
        self.calls = []

    def __getattr__(self, symbol):
        return lambda *args: self.calls.append((symbol, args)) or 0


def wrapper_inputs(kernel: str) -> dict:
    """Valid arguments of a wrapper, small."""
    f = torch.zeros
    if kernel == "cost_volume":
        return dict(ref=f(4, 5, 6), src=f(2, 4, 7, 8), A=f(2, 3, 3), b=f(2, 3), planes=f(3))
    if kernel == "ncc_profile":
        img = {k: f(5, 6) for k in ("ref", "depth", "span", "inv_count", "mean_r", "std_r")}
        return dict(
            scores=f(3, 5, 6), src=f(2, 5, 6), rays=f(2, 3, 5, 6), b=f(2, 3),
            valid=torch.ones(5, 6, dtype=torch.bool), offsets=f(3), radius=1, top=2,
            min_var=0.01, band_rows=4, **img,
        )  # fmt: skip
    return dict(
        src=f(2, 5, 6), A=f(2, 3, 3), b=f(2, 3), pix=f(7, 9, 2), depths=f(4, 7), ref=f(7, 9),
        ref_std=f(7), corners=[0, 2, 6, 8], top=2, min_std=0.01,
    )  # fmt: skip


BAD = {
    "dimensions": lambda t: t.unsqueeze(0),
    "size": lambda t: t[..., :-1],
    "dtype": lambda t: t.double(),
    "non-contiguous": lambda t: t.transpose(-1, -2).contiguous().transpose(-1, -2),
    "device": lambda t: t.to("meta"),
}
"""Ways an argument can be wrong."""

FREE_SIZE = {("cost_volume", n) for n in ("ref", "src", "planes")} | {("ray_ncc", "src")}
"""Arguments whose last size sets a size of the problem (another size is no error)."""

ANY_STRIDES = {("cost_volume", "ref"), ("cost_volume", "src")}
"""Arguments copied into the kernel's layout by the wrapper."""


@pytest.mark.parametrize(
    "kernel, name",
    [("cost_volume", n) for n in ("ref", "src", "A", "b", "planes")]
    + [("ncc_profile", n) for n in ("scores", "src", "rays", "depth", "std_r", "offsets")]
    + [("ray_ncc", n) for n in ("src", "A", "pix", "depths", "ref", "ref_std")],
)
@pytest.mark.parametrize("fault", list(BAD))
def test_each_wrapper_checks_its_arguments_before_any_pointer(kernel, name, fault):
    wrapper = getattr(native, kernel)
    spy = SpyLibrary()
    args = wrapper_inputs(kernel)
    wrapper(spy, **args)  # valid: one call
    assert len(spy.calls) == 1
    t = args[name]
    if fault == "size" and (kernel, name) in FREE_SIZE:
        return
    if fault == "non-contiguous" and (t.dim() < 2 or (kernel, name) in ANY_STRIDES):
        return  # a 1-D tensor is contiguous
    args[name] = BAD[fault](t)
    with pytest.raises(ValueError, match=r"^native [\w ]+: \w+ must be") as error:
        wrapper(spy, **args)
    assert "\n" not in str(error.value) and len(spy.calls) == 1  # nothing passed


def test_the_wrappers_check_their_scalars_and_the_abi_its_arguments():
    spy = SpyLibrary()
    for kernel, name, value in [
        ("ray_ncc", "corners", [0, 2, 6, 9]),  # a corner outside the window
        ("ray_ncc", "corners", [0, 2, 6]),
        ("ray_ncc", "top", 0),
        ("ncc_profile", "radius", 0),
        ("ncc_profile", "valid", torch.ones(5, 6)),  # not bool
    ]:
        args = wrapper_inputs(kernel) | {name: value}
        with pytest.raises(ValueError, match=f"native .*: {name} must be"):
            getattr(native, kernel)(spy, **args)
    with pytest.raises(ValueError, match="native cost volume: channels must be an int in"):
        native.cost_volume(spy, **wrapper_inputs("cost_volume") | {"ref": torch.zeros(300, 5, 6)})
    args = {k: v for k, v in wrapper_inputs("ray_ncc").items() if k != "corners"}
    args |= dict(out=torch.zeros(4, 7), S=2, H=5, W=6, K=4, R=7, P=9, c0=0, c1=2, c2=6, c3=8)
    args["threads"] = 1
    assert abi.call(spy, abi.RAY_NCC, "ray NCC", **args) == 0
    with pytest.raises(ValueError, match="native ray NCC: R must be a 32-bit int, got 4294967303"):
        abi.call(spy, abi.RAY_NCC, "ray NCC", **args | {"R": 2**32 + 7})
    with pytest.raises(ValueError, match="native ray NCC: out must be a contiguous float32"):
        abi.call(spy, abi.RAY_NCC, "ray NCC", **args | {"out": torch.zeros(4, 7).t()})
    with pytest.raises(TypeError, match="raymvs_ray_ncc takes src, A, b"):
        abi.call(spy, abi.RAY_NCC, "ray NCC", **{k: v for k, v in args.items() if k != "P"})
    assert len(spy.calls) == 1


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
    assert native.MODES == ("auto", "0", "1")


def test_a_bad_setting_fails_before_any_depth_work(monkeypatch):
    from raymvs_cli.mvs.predictor import model_predictor

    monkeypatch.setenv("RAYMVS_COMPILE", "yes")
    with pytest.raises(ValueError, match="RAYMVS_COMPILE must be one of auto, 0, 1, got 'yes'"):
        model_predictor(RayMVSNet(ModelConfig()))
