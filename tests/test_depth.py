import numpy as np
import pytest

from raymvs_cli.config import DepthConfig
from raymvs_cli.core.errors import RaymvsError
from raymvs_cli.core.types import View
from raymvs_cli.io.images import write_image
from raymvs_cli.mvs.depth import infer_view, load_depth, network_size, run_depth


def test_network_size():
    assert network_size(4000, 3000, 1600) == (1600, 1200)
    assert network_size(3000, 4000, 1600) == (1200, 1600)
    assert network_size(640, 512, 1600) == (640, 512)  # never upscaled
    assert network_size(641, 333, 320) == (320, 166)


class Recorder:
    def __init__(self):
        self.calls = []

    def __call__(self, images, K, T, dmin, dmax, device="cpu"):
        self.calls.append((images, K, T, dmin, dmax, device))
        _, _, H, W = images.shape
        return {"depth": np.full((H, W), 0.5 * (dmin + dmax)), "confidence": np.ones((H, W))}


def _view(tmp_path, name, w, h, f, seed=0):
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = seed * 0.1
    image = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    path = tmp_path / f"{name}.png"
    write_image(path, image)
    return View(name, path, K, T, w, h, 1.0, 3.0), image


def test_infer_view_resizes_consistently(tmp_path):
    ref, _ = _view(tmp_path, "ref", 80, 60, 100.0)
    src, src_img = _view(tmp_path, "src", 160, 120, 200.0, seed=1)  # the same camera at 2x
    rec = Recorder()
    out = infer_view(ref, [src], rec, "cpu", max_size=40)
    images, K, T, dmin, dmax, device = rec.calls[0]
    assert images.shape == (2, 3, 30, 40) and images.dtype == np.float32
    assert out["depth"].shape == (30, 40) and (dmin, dmax, device) == (1.0, 3.0, "cpu")
    # both cameras at 40x30: pixel centre convention kept ((w - 1) / 2 stays the centre)
    np.testing.assert_allclose(K[0], [[50, 0, 19.5], [0, 50, 14.5], [0, 0, 1]])
    np.testing.assert_allclose(K[1], K[0])
    np.testing.assert_allclose(T[1], src.cam_from_world)
    # the source photo is shrunk with area averaging: the mean colour is preserved
    np.testing.assert_allclose(
        images[1].mean(axis=(1, 2)), src_img.mean(axis=(0, 1)) / 255, atol=0.01
    )


def test_infer_view_errors(tmp_path):
    ref, _ = _view(tmp_path, "ref", 32, 24, 40.0)
    with pytest.raises(RaymvsError, match="no source views"):
        infer_view(ref, [], Recorder())
    with pytest.raises(RaymvsError, match="invalid depth range"):
        infer_view(ref.with_depth_range(2.0, 1.0), [ref], Recorder())
    wrong = View("w", ref.image_path, ref.K, ref.cam_from_world, 64, 48, 1.0, 3.0)
    with pytest.raises(RaymvsError, match="camera is 64x48"):
        infer_view(ref, [wrong], Recorder())


def test_run_depth_caches_and_resumes(tmp_path):
    views = [_view(tmp_path, f"v{i}", 32, 24, 40.0, seed=i)[0] for i in range(3)]
    sources = {0: [1, 2], 1: [0], 2: []}
    cfg = DepthConfig(max_size=32)
    rec = Recorder()
    stats = run_depth(views, sources, rec, tmp_path / "depth", cfg)
    assert stats.computed == ["v0", "v1"] and stats.skipped == ["v2"] and len(rec.calls) == 2
    depth, conf = load_depth(tmp_path / "depth", "v0")
    assert depth.shape == (24, 32) and np.all(depth == 2.0) and np.all(conf == 1.0)
    for name in ("v0.png", "v0_conf.png", "v1.pfm", "v1_conf.pfm"):
        assert (tmp_path / "depth" / name).is_file()
    again = Recorder()
    stats = run_depth(views, sources, again, tmp_path / "depth", cfg)
    assert again.calls == [] and stats.cached == ["v0", "v1"]
    # another network size: the cached maps do not fit and are recomputed
    smaller = Recorder()
    stats = run_depth(views, sources, smaller, tmp_path / "depth", DepthConfig(max_size=16))
    assert stats.computed == ["v0", "v1"] and load_depth(tmp_path / "depth", "v0")[0].shape == (
        12,
        16,
    )


def test_run_depth_recomputes_maps_made_from_other_inputs(tmp_path):
    views = [_view(tmp_path, f"v{i}", 32, 24, 40.0, seed=i)[0] for i in range(3)]
    cfg = DepthConfig(max_size=32)
    d = tmp_path / "depth"
    run_depth(views, {0: [1, 2], 1: [0]}, Recorder(), d, cfg, fingerprint={"weights": "a"})
    same = Recorder()
    stats = run_depth(views, {0: [1, 2], 1: [0]}, same, d, cfg, fingerprint={"weights": "a"})
    assert same.calls == [] and stats.cached == ["v0", "v1"]
    # other weights: everything is recomputed
    stats = run_depth(views, {0: [1, 2], 1: [0]}, Recorder(), d, cfg, fingerprint={"weights": "b"})
    assert stats.computed == ["v0", "v1"]
    # other sources for v0, another depth range for v1: only those two views
    views2 = [views[0], views[1].with_depth_range(1.0, 5.0), views[2]]
    stats = run_depth(views2, {0: [2], 1: [0]}, Recorder(), d, cfg, fingerprint={"weights": "b"})
    assert stats.computed == ["v0", "v1"]
    stats = run_depth(views2, {0: [2], 1: [0]}, Recorder(), d, cfg, fingerprint={"weights": "b"})
    assert stats.cached == ["v0", "v1"]
    # a map without its record (an older run, or one interrupted between the files) is redone
    (d / "v0.json").unlink()
    stats = run_depth(views2, {0: [2], 1: [0]}, Recorder(), d, cfg, fingerprint={"weights": "b"})
    assert stats.computed == ["v0"] and stats.cached == ["v1"]


def test_a_photo_memo_decodes_each_photo_once_and_gives_what_load_image_gives(
    tmp_path, monkeypatch
):
    import raymvs_cli.mvs.depth as depth_mod

    views = [_view(tmp_path, f"v{i}", 32, 24, 40.0, seed=i)[0] for i in range(3)]
    reads = []
    real = depth_mod.read_image
    monkeypatch.setattr(depth_mod, "read_image", lambda p: reads.append(p) or real(p))
    memo = depth_mod.PhotoMemo()
    for _ in range(3):
        for v in views:
            got = memo(v, 16, 12)
            np.testing.assert_array_equal(got, depth_mod.load_image(v, 16, 12))
            assert not got.flags.writeable
    assert len(reads) == 3 + 9  # the memo's 3, and load_image's own every time
    memo(views[0], 32, 24)  # another size is another image
    assert len(reads) == 13
    # over its byte budget the least recently used photos go (the newest always stays)
    small = depth_mod.PhotoMemo(max_bytes=2 * 16 * 12 * 3)
    reads.clear()
    for v in views + views[::-1]:
        small(v, 16, 12)
    assert len(reads) == 3 + 1  # v2, v1 kept for the way back; v0 decoded again
    # run_depth reads each photo once along its views, and the maps are the same
    rec = Recorder()
    reads.clear()
    run_depth(views, {0: [1, 2], 1: [0, 2], 2: [0, 1]}, rec, tmp_path / "depth", DepthConfig())
    assert len(reads) == 3 and len(rec.calls) == 3


def test_run_depth_writes_a_view_while_inferring_the_next_and_a_failed_write_stops_it(
    tmp_path, monkeypatch
):
    import threading

    import raymvs_cli.mvs.depth as depth_mod

    views = [_view(tmp_path, f"v{i}", 32, 24, 40.0, seed=i)[0] for i in range(4)]
    sources = {0: [1], 1: [0], 2: [0], 3: [0]}
    d = tmp_path / "depth"
    real = depth_mod.write_maps
    writers = []

    def slow_write(*args, **kwargs):
        writers.append(threading.current_thread().name)
        real(*args, **kwargs)

    monkeypatch.setattr(depth_mod, "write_maps", slow_write)
    stats = run_depth(views, sources, Recorder(), d, DepthConfig(max_size=32))
    # every map is written, off the inferring thread, and complete when run_depth returns
    assert stats.computed == ["v0", "v1", "v2", "v3"] and len(writers) == 4
    assert all(name.startswith("raymvs-write") for name in writers)
    for v in views:
        assert (d / f"{v.name}.json").is_file() and load_depth(d, v.name)[0].shape == (24, 32)

    # a write that fails (a full disk) ends the run with that error; the failed view has no
    # record (it is recomputed next time) and no view after the next one is inferred
    def failing_write(out_dir, name, *args, **kwargs):
        if name == "v1":
            raise OSError(28, "No space left on device")
        real(out_dir, name, *args, **kwargs)

    monkeypatch.setattr(depth_mod, "write_maps", failing_write)
    rec = Recorder()
    with pytest.raises(OSError, match="No space left"):
        run_depth(views, sources, rec, tmp_path / "d2", DepthConfig(max_size=32))
    assert (tmp_path / "d2" / "v0.json").is_file()
    assert not (tmp_path / "d2" / "v1.json").exists()
    assert len(rec.calls) == 3  # v0, v1, and v2 while v1 was being written
    assert not (tmp_path / "d2" / "v2.json").exists() and not (tmp_path / "d2" / "v3.pfm").exists()
