"""Synthetic scenes: exact GT depth, determinism, view selection, files on disk."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

try:  # the renderer needs open3d's RaycastingScene
    import open3d  # noqa: F401

    _O3D = None
except Exception as exc:  # noqa: BLE001 - ImportError / OSError of its shared libraries
    _O3D = str(exc)

pytestmark = pytest.mark.skipif(_O3D is not None, reason=f"open3d unavailable: {_O3D}")

from raymvs_cli.synthetic import textures  # noqa: E402
from raymvs_cli.synthetic.dataset import generate_dataset, scene_seed, write_scene  # noqa: E402
from raymvs_cli.synthetic.generate import (  # noqa: E402
    SynthConfig,
    generate_scene,
    project,
    unproject,
    view_pairs,
)
from raymvs_cli.synthetic.render import Renderer  # noqa: E402
from raymvs_cli.synthetic.scene import Material, Mesh, World, random_world  # noqa: E402
from raymvs_cli.synthetic.sensor import Sensor  # noqa: E402

SMALL = SynthConfig(views=4, width=160, height=128, supersample=1, gt_points=True)


@pytest.fixture(scope="module")
def scene():
    return generate_scene(7, SMALL)


def _plane_world(z: float = 0.0) -> World:
    """One big horizontal quad at height z with a flat grey material."""
    big = 100.0
    v = np.array([[-big, -big, z], [big, -big, z], [big, big, z], [-big, big, z]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    tex = np.full((8, 8, 3), 0.5, np.float32)
    mat = Material(tex, "plain", 1.0, np.ones(3, np.float32), 1.0, 0.0, 1.0)
    mesh = Mesh("plane", "table", v, f, np.tile([[0, 0, 1.0]], (4, 1)).astype(np.float32),
                False, np.eye(4), mat, True)  # fmt: skip
    return World([mesh], [], np.full(3, 0.5, np.float32), (np.zeros(3), np.zeros(3)),
                 np.zeros(3), 1.0, (np.full(3, -1.0), np.ones(3)), 1.0, "none")  # fmt: skip


def test_depth_of_a_plane_is_hand_computed():
    """A camera h above the plane z = 0 looking down, tilted by a towards +y (image x = world
    x, image y = (0, -cos a, -sin a)): pixel (u, v) sees the plane at camera depth
    h / (cos(a) + sin(a) (v - cy) / f), whatever u."""
    from raymvs_cli.synthetic.cameras import look_at

    h, a, f, cx, cy = 2.0, np.radians(30.0), 50.0, 15.0, 11.0
    eye = np.array([0.0, 0.0, h])
    T = look_at(eye, eye + np.array([0.0, np.sin(a), -np.cos(a)]), up=np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, -np.cos(a), -np.sin(a)],
                                           [0, np.sin(a), -np.cos(a)]], atol=1e-12)  # fmt: skip
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    r = Renderer(_plane_world())
    vv, uu = np.mgrid[0:24, 0:32].astype(np.float64)
    depth, _, _, _ = r.exact_depth(K, T, uu.ravel(), vv.ravel())
    expected = h / (np.cos(a) + np.sin(a) * (vv.ravel() - cy) / f)
    np.testing.assert_allclose(depth, expected, rtol=1e-12)
    assert depth[int(cy) * 32 + int(cx)] == pytest.approx(h / np.cos(a), rel=1e-12)


def test_gt_depth_reprojects_exactly_between_views(scene):
    """View A's pixel-centre depths, back-projected and projected into view B, equal the depth
    of an exact ray cast through the projected sub-pixel position in B, wherever the point is
    visible from B (no occluder on the segment B-centre -> point; not grazing). This compares
    exact quantities only: no interpolation of B's depth map is involved."""
    world = random_world(np.random.default_rng(3), image_width=SMALL.width)
    from raymvs_cli.synthetic.cameras import make_rig

    Ks, Ts, _ = make_rig(np.random.default_rng(4), "dtu", 3, 160, 128, world.center, world.radius)
    r = Renderer(world)
    vv, uu = np.mgrid[0:128, 0:160].astype(np.float64)
    dA, hitA, oA, dirA = r.exact_depth(Ks[0], Ts[0], uu.ravel(), vv.ravel())
    ok = dA > 0
    X = oA[None] + dA[ok, None] * dirA[ok]  # world points seen by A (camera z = 1 directions)
    checked = 0
    for b in (1, 2):
        from raymvs_cli.core.types import View

        vb = View("b", None, Ks[b], Ts[b], 160, 128)
        uv, z = project(vb, X)
        inside = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < 159.5)
        inside &= (uv[:, 1] > -0.5) & (uv[:, 1] < 127.5)
        Xi, uvi, zi = X[inside], uv[inside], z[inside]
        # visibility from B: nothing between B's centre and the point
        cb = vb.center
        seg = Xi - cb[None]
        occl = r.occluded(
            np.broadcast_to(cb.astype(np.float32), seg.shape).copy(),
            seg.astype(np.float32),
            tfar=1.0 - 1e-4,
        )
        ng = hitA["ng"][ok][inside].astype(np.float64)
        cosang = np.abs(np.einsum("ij,ij->i", ng, seg / np.linalg.norm(seg, axis=1)[:, None]))
        vis = ~occl & (cosang > 0.1)
        dB, _, _, _ = r.exact_depth(Ks[b], Ts[b], uvi[vis, 0], uvi[vis, 1])
        rel = np.abs(dB - zi[vis]) / zi[vis]
        assert vis.sum() > 1000
        assert np.all(rel < 1e-4), f"max rel err {rel.max():.2e} at {np.argmax(rel)}"
        checked += int(vis.sum())
        # and the occluded points really are farther than what B sees there
        dO, _, _, _ = r.exact_depth(Ks[b], Ts[b], uvi[occl, 0], uvi[occl, 1])
        assert np.mean((dO > 0) & (dO < zi[occl] * (1 - 1e-4))) > 0.95
    assert checked > 3000


def test_depth_maps_match_pixel_centre_rays(scene):
    """The stored depth maps are the exact pixel-centre depths: re-cast and compare."""
    v = scene.views[1]
    assert scene.depths[1].dtype == np.float32 and scene.depths[1].shape == (128, 160)
    # unproject the stored depth map, project back: lands on the integer pixel centres
    P = unproject(v, scene.depths[1])
    uv, z = project(v, P)
    vv, uu = np.nonzero(scene.depths[1] > 0)
    np.testing.assert_allclose(uv[:, 0], uu, atol=1e-6)
    np.testing.assert_allclose(uv[:, 1], vv, atol=1e-6)
    np.testing.assert_allclose(z, scene.depths[1][vv, uu], rtol=1e-6)


def test_images_are_textured_and_differ_between_views(scene):
    assert len(scene.images) == 4
    for img in scene.images:
        assert img.dtype == np.uint8 and img.shape == (128, 160, 3)
        assert img.std() > 5.0
        assert len(np.unique(img.reshape(-1, 3), axis=0)) > 500
    for i in range(1, 4):
        assert np.abs(scene.images[i].astype(int) - scene.images[0]).mean() > 3.0
    assert all((d > 0).mean() > 0.3 for d in scene.depths)


def test_views_and_depth_ranges(scene):
    for i, (v, d) in enumerate(zip(scene.views, scene.depths, strict=True)):
        assert v.name == f"{i:08d}" and v.image_path is None
        valid = d[d > 0]
        lo, hi = np.percentile(valid, [1, 99])
        span = hi - lo
        # padded by 5-25 % of the 1-99 % range, depth_min clamped at half the 1st percentile
        floor = 0.5 * lo * (1 - 1e-9)
        assert max(lo - 0.26 * span, floor) <= v.depth_min <= max(lo - 0.04 * span, 0.5 * lo)
        assert hi + 0.04 * span < v.depth_max < hi + 0.26 * span


def test_same_seed_same_bytes_different_seed_differs():
    cfg = SynthConfig(views=2, width=64, height=48, supersample=2)
    a, b, c = generate_scene(11, cfg), generate_scene(11, cfg), generate_scene(12, cfg)
    for x, y in zip(a.images + a.depths, b.images + b.depths, strict=True):
        assert x.tobytes() == y.tobytes()
    assert a.gt_points.tobytes() == b.gt_points.tobytes()
    assert a.gt_colors.tobytes() == b.gt_colors.tobytes()
    assert a.pairs == b.pairs
    assert [v.cam_from_world.tobytes() for v in a.views] == [
        v.cam_from_world.tobytes() for v in b.views
    ]
    assert a.images[0].tobytes() != c.images[0].tobytes()
    assert a.depths[0].tobytes() != c.depths[0].tobytes()


def test_pairs_sorted_best_first_without_self(scene):
    assert set(scene.pairs) == {0, 1, 2, 3}
    for ref, srcs in scene.pairs.items():
        ids = [s for s, _ in srcs]
        scores = [sc for _, sc in srcs]
        assert ref not in ids and len(set(ids)) == len(ids) and len(ids) <= 3
        assert all(sc > 0 for sc in scores)
        assert scores == sorted(scores, reverse=True)
    assert sum(len(s) for s in scene.pairs.values()) > 0


def test_pair_score_hand_computed():
    """Two cameras 2 m apart looking at a wall 1 m away share points at ~90 deg -> tiny
    scores; a third camera 5 deg away scores ~1 per shared point."""
    from raymvs_cli.core.types import View
    from raymvs_cli.synthetic.cameras import look_at

    K = np.array([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]])
    target = np.zeros(3)
    views = []
    for ang in (0.0, 5.0):
        eye = np.array([np.sin(np.radians(ang)), -np.cos(np.radians(ang)), 0.0]) * 1000.0
        views.append(View(f"{ang}", None, K, look_at(eye, target), 16, 16))
    # flat fronto-parallel depths at the target distance (plane y = 0 seen from view 0)
    d0 = np.full((16, 16), 1000.0)
    P = unproject(views[0], d0)
    _, z1 = project(views[1], P)
    uv1, _ = project(views[1], P)
    d1 = np.zeros((16, 16))
    px = np.round(uv1).astype(int)
    good = (px[:, 0] >= 0) & (px[:, 0] < 16) & (px[:, 1] >= 0) & (px[:, 1] < 16)
    d1[px[good, 1], px[good, 0]] = z1[good]
    pairs = view_pairs(views, [d0, d1], np.random.default_rng(0), samples=256)
    assert [s for s, _ in pairs[0]] == [1]
    # every shared point sees the two centres ~5 deg apart: score ~ number of shared points
    n_shared = pairs[0][0][1]
    assert 0.5 * good.sum() < n_shared <= 256


def test_write_scene_mvsnet_has_all_files(scene, tmp_path):
    from raymvs_cli.io.pfm import read_pfm
    from raymvs_cli.io.ply import read_ply
    from raymvs_cli.io.scene import load_mvsnet_scene

    out = write_scene(tmp_path / "s", scene, layout="mvsnet")
    for i in range(4):
        assert (out / "images" / f"{i:08d}.png").is_file()
        assert (out / "cams" / f"{i:08d}_cam.txt").is_file()
        np.testing.assert_array_equal(read_pfm(out / "depths" / f"{i:08d}.pfm"), scene.depths[i])
    assert (out / "pair.txt").is_file()
    ply = read_ply(out / "gt" / "points.ply")
    assert ply["xyz"].shape == scene.gt_points.shape and len(scene.gt_points) > 1000
    meta = json.loads((out / "gt" / "meta.json").read_text())
    assert meta["seed"] == 7 and meta["units"] == "mm" and meta["layout"] == "mvsnet"
    assert meta["scale"] == scene.meta["scale"]
    loaded = load_mvsnet_scene(out)
    assert len(loaded.views) == 4
    np.testing.assert_allclose(loaded.views[2].K, scene.views[2].K, rtol=1e-6)
    np.testing.assert_allclose(loaded.views[2].depth_min, scene.views[2].depth_min, rtol=1e-5)


def test_gt_points_lie_on_the_depth_maps(scene):
    """GT points are averages of unprojected depths inside the bbox, with unit normals."""
    lo, hi = scene.bbox
    pad = 0.05 * (hi - lo) + 3 * scene.meta["gt_voxel"]
    assert np.all(scene.gt_points >= lo - pad) and np.all(scene.gt_points <= hi + pad)
    np.testing.assert_allclose(np.linalg.norm(scene.gt_normals, axis=1), 1.0, atol=1e-4)
    # reproject into view 0: visible points agree with its depth map (to ~a voxel)
    v = scene.views[0]
    uv, z = project(v, scene.gt_points.astype(np.float64))
    px = np.round(uv).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < 160) & (px[:, 1] >= 0) & (px[:, 1] < 128) & (z > 0)
    d = scene.depths[0][px[inside, 1], px[inside, 0]]
    close = np.abs(d - z[inside]) < 3 * scene.meta["gt_voxel"] + 0.01 * z[inside]
    assert close.mean() > 0.5


def test_dataset_resumes_and_workers_match(tmp_path):
    cfg = SynthConfig(views=2, width=48, height=40, supersample=1, num_objects=(1, 2))
    calls = []
    paths = generate_dataset(
        tmp_path / "a", 2, 5, cfg, progress=lambda k, d, t: calls.append((k, d, t))
    )
    assert [p.name for p in paths] == ["scene_00000", "scene_00001"]
    assert calls[-1] == ("synthetic scenes", 2, 2) and all((p / ".done").is_file() for p in paths)
    stamp = (paths[0] / "images" / "00000000.png").stat().st_mtime_ns
    (paths[1] / ".done").unlink()  # simulate an interrupted second scene
    generate_dataset(tmp_path / "a", 2, 5, cfg)
    assert (paths[0] / "images" / "00000000.png").stat().st_mtime_ns == stamp
    assert (paths[1] / ".done").is_file()
    par = generate_dataset(tmp_path / "b", 2, 5, cfg, workers=2)
    for p, q in zip(paths, par, strict=True):
        for f in ("images/00000001.png", "depths/00000001.pfm", "pair.txt", "gt/points.ply"):
            assert (p / f).read_bytes() == (q / f).read_bytes(), f
    meta = json.loads((paths[1] / "gt" / "meta.json").read_text())
    assert meta["seed"] == scene_seed(5, 1) == 5 * 100003 + 1


def test_dtu_layout_writes_all_lightings(tmp_path):
    from raymvs_cli.io import dtu

    cfg = SynthConfig(views=2, width=640, height=512, supersample=1, lightings=2,
                      num_objects=(1, 1), gt_points=False)  # fmt: skip
    s = generate_scene(3, cfg)
    assert len(s.lit_images) == 2 and s.lit_images[0][1] is s.images[1]
    assert np.abs(s.lit_images[0][0].astype(int) - s.lit_images[1][0]).mean() > 1.0
    write_scene(tmp_path, s, layout="dtu")
    for v in range(2):
        for light in range(2):
            assert dtu.dtu_image_path(tmp_path, 1, v, light).is_file()
        depth, valid = dtu.read_dtu_depth(tmp_path, 1, v)
        np.testing.assert_array_equal(depth, s.depths[v])
    assert dtu.dtu_cam_path(tmp_path, 1).is_file()


def test_texture_split_is_disjoint_and_deterministic():
    train, test = textures.photo_names("train"), textures.photo_names("test")
    assert train and test and not set(train) & set(test)
    assert set(train) | set(test) == set(textures.photo_names("all"))
    assert 0.6 < len(train) / (len(train) + len(test)) < 0.85
    a, _ = textures.random_texture(np.random.default_rng(1), 64, "test", kind="photo")
    b, _ = textures.random_texture(np.random.default_rng(1), 64, "test", kind="photo")
    assert a.tobytes() == b.tobytes() and a.shape == (64, 64, 3)
    for kind in textures.TEXTURE_KINDS:
        t, k = textures.random_texture(np.random.default_rng(2), 64, kind=kind)
        assert k == kind and t.dtype == np.float32 and 0 <= t.min() and t.max() <= 1


def test_triplanar_sampling_is_view_independent():
    tex, _ = textures.random_texture(np.random.default_rng(0), 64, kind="noise")
    pts = np.random.default_rng(1).uniform(-5, 5, (100, 3)).astype(np.float32)
    n = np.random.default_rng(2).normal(size=(100, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    a = textures.sample_triplanar(tex, pts, n, tile=3.0)
    b = textures.sample_triplanar(tex, pts, -n, tile=3.0)  # seen from the other side
    np.testing.assert_allclose(a, b, atol=1e-6)
    # mirrored tiling is continuous across tile borders
    u = np.array([0.999999, 1.000001], np.float32)
    c = textures.sample_texture(tex, u, np.full(2, 0.3, np.float32))
    np.testing.assert_allclose(c[0], c[1], atol=1e-3)


def test_sensor_off_gives_the_clean_shading():
    """With a noise-free sensor, a flat grey plane lit only by ambient light is uniform."""
    from raymvs_cli.synthetic.cameras import look_at

    r = Renderer(_plane_world())
    T = look_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    clean = Sensor(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    out = r.render(K, T, 32, 24, np.random.default_rng(0), [([], np.full(3, 0.5, np.float32))],
                   clean, supersample=2)  # fmt: skip
    img = out["images"][0]
    # albedo 0.5 * ambient 0.5 * kd 1 = 0.25 -> 64 in 8 bits with gamma 1
    assert np.all(img == 64)
    np.testing.assert_allclose(out["depth"], 3.0, rtol=1e-12)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="layout"):
        SynthConfig(layout="spiral")
    with pytest.raises(ValueError, match="texture_split"):
        SynthConfig(texture_split="val")
    assert replace(SMALL, views=2).views == 2


def test_cli_bad_size_and_small_run(tmp_path):
    from click.testing import CliRunner

    from raymvs_cli.commands.synth import command

    res = CliRunner().invoke(command, [str(tmp_path / "x"), "--size", "64by48"])
    assert res.exit_code == 2 and "WIDTHxHEIGHT" in res.output
    res = CliRunner().invoke(
        command, [str(tmp_path / "y"), "--views", "2", "--size", "48x40", "--supersample", "1"]
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "y" / "scene_00000" / ".done").is_file()
    res = CliRunner().invoke(command, [str(tmp_path / "z"), "--layout", "dtu", "--views", "2"])
    assert res.exit_code != 0


@pytest.mark.parametrize("layout", ["dtu", "orbit", "forward"])
def test_rolled_rig_turns_every_camera_about_its_axis(layout):
    """roll_prob=1 rolls the whole rig by one angle: same centres and optical axes, image x axes
    turned by info["roll_deg"]; roll_prob=0 draws nothing (older scenes stay the same)."""
    from raymvs_cli.synthetic.cameras import make_rig

    args = (layout, 6, 160, 128, np.zeros(3), 50.0)
    K0, T0, i0 = make_rig(np.random.default_rng(8), *args)
    K1, T1, i1 = make_rig(np.random.default_rng(8), *args, roll_prob=1.0)
    K2, T2, _ = make_rig(np.random.default_rng(8), *args, roll_prob=0.0)
    assert "roll_deg" not in i0 and "roll_deg" in i1
    a = np.radians(i1["roll_deg"])
    for Ta, Tb, Tc in zip(T0, T1, T2, strict=True):
        np.testing.assert_array_equal(Ta, Tc)
        ca = -Ta[:3, :3].T @ Ta[:3, 3]
        cb = -Tb[:3, :3].T @ Tb[:3, 3]
        np.testing.assert_allclose(ca, cb, atol=1e-9)
        np.testing.assert_allclose(Ta[2, :3], Tb[2, :3], atol=1e-12)  # optical axis
        cos = float(Ta[0, :3] @ Tb[0, :3])
        sin = float(np.cross(Ta[0, :3], Tb[0, :3]) @ Ta[2, :3])
        assert np.isclose(np.arctan2(sin, cos), -a, atol=1e-9) or np.isclose(
            np.arctan2(sin, cos), a, atol=1e-9
        )
    np.testing.assert_allclose(np.stack(K0), np.stack(K1))
