"""``raymvs reconstruct`` / ``raymvs depth`` from the command line: success and bad input.

Every failure must be one ``error:`` line, a non-zero exit, and no half-written output.
"""

import json
import shutil

import numpy as np
import pytest
from _pipeline_helpers import (
    PlanePredictor,
    RoomPredictor,
    distance_to_room,
    plane_scene,
    synthetic_photos,
)

from raymvs_cli.cli import main
from raymvs_cli.config import DepthConfig, preset
from raymvs_cli.io.images import write_image
from raymvs_cli.io.pfm import read_pfm
from raymvs_cli.io.ply import read_ply
from raymvs_cli.mvs import predictor as predictor_stage


def run_cli(argv, capsys):
    try:
        main(argv)
        code = 0
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *fragments):
    assert code == 1, err
    lines = [line for line in err.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1, err
    for fragment in fragments:
        assert fragment in errors[0], errors[0]


class NoPredictor:
    """Stands in for the weights loader; fails the test if the run gets that far."""

    def __init__(self):
        self.loaded = 0

    def __call__(self, weights, device, **options):
        self.loaded += 1
        return PlanePredictor([0, 0, 1], 5.0)


@pytest.fixture
def fake_weights(monkeypatch):
    loader = NoPredictor()
    monkeypatch.setattr(predictor_stage, "default_predictor", loader)
    return loader


def _images(folder, n, size=(32, 32)):
    rng = np.random.default_rng(n)
    for i in range(n):
        write_image(folder / f"{i}.png", rng.integers(0, 255, (*size, 3), dtype=np.uint8))
    return folder


def test_missing_and_empty_folders(tmp_path, capsys, fake_weights):
    code, _, err = run_cli(["reconstruct", str(tmp_path / "nope"), str(tmp_path / "o.ply")], capsys)
    assert_one_line_error(code, err, "nope", "image folder not found")
    (tmp_path / "empty").mkdir()
    code, _, err = run_cli(
        ["reconstruct", str(tmp_path / "empty"), str(tmp_path / "o.ply")], capsys
    )
    assert_one_line_error(code, err, "empty", "no images found")
    assert not (tmp_path / "o.ply").exists()
    # brackets in a message are text, not console markup
    code, _, err = run_cli(
        ["reconstruct", str(tmp_path / "a[red]"), str(tmp_path / "o.ply")], capsys
    )
    assert_one_line_error(code, err, "a[red]", "image folder not found")


def test_too_few_images(tmp_path, capsys, fake_weights):
    d = _images(tmp_path / "two", 2)
    code, _, err = run_cli(["reconstruct", str(d), str(tmp_path / "o.ply")], capsys)
    assert_one_line_error(code, err, "2 readable image(s)", "at least 3")
    (d / "bad.jpg").write_bytes(b"\xff\xd8\xff garbage")
    code, _, err = run_cli(["reconstruct", str(d), str(tmp_path / "o.ply")], capsys)
    assert_one_line_error(code, err, "2 readable image(s) (1 unreadable)")
    assert "bad.jpg" in err  # the skipped file is named in a warning


def test_sfm_registering_too_few_images(tmp_path, capsys, fake_weights):
    d = _images(tmp_path / "noise", 3, size=(64, 64))  # nothing to match
    code, _, err = run_cli(["reconstruct", str(d), str(tmp_path / "o.ply")], capsys)
    assert_one_line_error(code, err, "SfM registered")
    assert not (tmp_path / "o.ply").exists()


def test_unwritable_output_is_checked_first(tmp_path, capsys, fake_weights):
    d = _images(tmp_path / "imgs", 3)
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    code, _, err = run_cli(["reconstruct", str(d), str(blocker / "out.ply")], capsys)
    assert_one_line_error(code, err, "out.ply", "not a folder")
    (tmp_path / "dir.ply").mkdir()
    code, _, err = run_cli(["reconstruct", str(d), str(tmp_path / "dir.ply")], capsys)
    assert_one_line_error(code, err, "dir.ply", "is a folder")
    code, _, err = run_cli(
        ["reconstruct", str(d), str(tmp_path / "o.ply"), "--work", str(blocker)], capsys
    )
    assert_one_line_error(code, err, "file.txt", "not a folder")
    assert fake_weights.loaded == 0  # nothing ran before the check
    assert not (tmp_path / "dir_work").exists() and not (tmp_path / "o_work").exists()


def test_missing_or_corrupt_weights_are_checked_before_sfm(tmp_path, capsys):
    d = _images(tmp_path / "imgs", 3)
    code, _, err = run_cli(
        ["reconstruct", str(d), str(tmp_path / "o.ply"), "--weights", str(tmp_path / "w.pt")],
        capsys,
    )
    assert_one_line_error(code, err, "w.pt", "weights file not found")
    (tmp_path / "bad.pt").write_bytes(b"definitely not a torch file")
    code, _, err = run_cli(
        ["reconstruct", str(d), str(tmp_path / "o.ply"), "--weights", str(tmp_path / "bad.pt")],
        capsys,
    )
    assert_one_line_error(code, err, "bad.pt", "weights")
    assert not (tmp_path / "o_work" / "sfm").exists()


def test_malformed_mvsnet_cam(tmp_path, capsys, fake_weights):
    plane_scene(tmp_path / "scene")
    cam = tmp_path / "scene" / "cams" / "00000002_cam.txt"
    cam.write_text(cam.read_text().replace("intrinsic", "intrinsics"))
    code, _, err = run_cli(
        ["reconstruct", str(tmp_path / "o.ply"), "--mvsnet-scene", str(tmp_path / "scene")], capsys
    )
    assert_one_line_error(code, err, "00000002_cam.txt")
    assert not (tmp_path / "o.ply").exists()


def test_usage_errors(tmp_path, capsys, fake_weights):
    code, _, err = run_cli(["reconstruct", str(tmp_path / "o.ply")], capsys)
    assert code == 2 and "IMAGES" in err
    code, _, err = run_cli(["reconstruct", str(tmp_path), str(tmp_path / "o.txt")], capsys)
    assert code == 2 and ".ply" in err


def test_ctrl_c_leaves_a_resumable_work_dir(tmp_path, capsys, monkeypatch):
    plane_scene(tmp_path / "scene")
    args = ["reconstruct", str(tmp_path / "o.ply"), "--mvsnet-scene", str(tmp_path / "scene")]
    args += ["--num-src", "3"]
    interrupting = PlanePredictor([0, 0, 1], 5.0, interrupt_at=2)
    monkeypatch.setattr(predictor_stage, "default_predictor", lambda w, d, **kw: interrupting)
    code, _, err = run_cli(args, capsys)
    # click turns KeyboardInterrupt into Abort: cli.main reports it with status 130
    assert code == 130 and ("interrupted" in err or "aborted" in err)
    assert (tmp_path / "o_work" / "depth" / "00000000.pfm").is_file()
    assert not (tmp_path / "o.ply").exists()
    assert not list(tmp_path.rglob(".*tmp-*"))
    resumed = PlanePredictor([0, 0, 1], 5.0)
    monkeypatch.setattr(predictor_stage, "default_predictor", lambda w, d, **kw: resumed)
    code, out, err = run_cli(args, capsys)
    assert code == 0, err
    assert len(resumed.calls) == 4  # view 0 was kept from the interrupted run
    assert read_ply(tmp_path / "o.ply")["xyz"].shape[0] > 0
    assert "mvsnet-scene" in err + out


@pytest.mark.slow
def test_photos_end_to_end_with_a_corrupt_image(tmp_path, capsys, monkeypatch):
    """Real SfM on 8 photos (+ 1 corrupt file), exact depths: points land on the surfaces."""
    photos, gt_views = synthetic_photos()
    images = tmp_path / "photos"
    shutil.copytree(photos, images)
    (images / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    out = tmp_path / "scan" / "cloud.ply"
    predictor = RoomPredictor(gt_views, tmp_path / "scan" / "cloud_work")
    monkeypatch.setattr(predictor_stage, "default_predictor", lambda w, d, **kw: predictor)
    argv = ["reconstruct", str(images), str(out), "--max-size", "160", "--num-src", "3"]
    code, out_text, err = run_cli(argv, capsys)
    assert code == 0, err
    assert "broken.jpg" in err  # warned about
    # the summary table is the command's result: stdout; progress and log lines: stderr
    assert "registered images" in out_text and "views fused" in out_text
    assert "time: depth" in out_text and "│ log" in out_text
    assert "views fused" not in err
    work = tmp_path / "scan" / "cloud_work"
    summary = json.loads((work / "summary.json").read_text())
    assert summary["skipped_images"] == ["broken.jpg"]
    assert len(summary["registered"]) == 8 and summary["views_fused"] == 8
    assert (work / "sfm" / "dense" / "sparse").is_dir()
    cloud = read_ply(out)
    s, R, t = predictor.sim
    xyz_gt = s * cloud["xyz"].astype(np.float64) @ R.T + t
    dist = distance_to_room(xyz_gt)
    assert len(dist) > 8 * 160 * 128 * 0.3
    # pixel footprint at 160 px is ~0.03 scene units; SfM is good to ~0.2 % of the extent
    assert np.median(dist) < 0.01 and np.percentile(dist, 95) < 0.03

    # `raymvs depth` on the work folder, with a ray plot
    depth_out = tmp_path / "one"
    argv = ["depth", str(work), "--view", "00000003", "--out", str(depth_out), "--ray", "160,128"]
    argv += ["--max-size", "160"]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    assert (depth_out / "00000003.pfm").is_file() and (depth_out / "00000003_conf.png").is_file()
    # --ray is in the photo's pixels (320x256), the view was undistorted to the 160 px asked
    assert (depth_out / "00000003_ray_160_128.png").is_file()
    code, _, err = run_cli(["depth", str(work), "--view", "nope"], capsys)
    assert_one_line_error(code, err, "no view named 'nope'")
    # `raymvs depth` on the photo folder reuses the SfM of the work folder given
    argv = ["depth", str(images), "--view", "00000005.png", "--out", str(tmp_path / "two")]
    argv += ["--work", str(work), "--max-size", "160"]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    assert (tmp_path / "two" / "00000005.pfm").is_file() and "reusing SfM" in err

    # --colmap-model: the distorted SfM model of that run, undistorted again in a new work dir
    out2 = tmp_path / "cm.ply"
    predictor2 = RoomPredictor(gt_views, tmp_path / "cm_work")
    monkeypatch.setattr(predictor_stage, "default_predictor", lambda w, d, **kw: predictor2)
    argv = ["reconstruct", str(photos), str(out2), "--colmap-model", str(work / "sfm" / "sparse")]
    argv += ["--max-size", "160", "--num-src", "3"]
    code, out_text, err = run_cli(argv, capsys)
    assert code == 0, err
    s2, R2, t2 = predictor2.sim
    dist2 = distance_to_room(s2 * read_ply(out2)["xyz"].astype(np.float64) @ R2.T + t2)
    assert len(dist2) > 0.9 * len(dist) and np.median(dist2) < 0.01
    assert "colmap-model" in out_text + err


def test_depth_command_on_mvsnet_scene_with_rays(tmp_path, capsys, monkeypatch):
    plane_scene(tmp_path / "scene")
    options = []

    def predictor(weights, device, **kw):
        options.append(kw)
        plane = PlanePredictor([0, 0, 1], 5)

        def refined(*args, **kwargs):  # as predict_depth with the NCC refinement: both depths
            maps = plane(*args, **kwargs)
            return {**maps, "depth_network": maps["depth"] * 1.01}

        return refined if "ncc" in kw else plane

    monkeypatch.setattr(predictor_stage, "default_predictor", predictor)
    out = tmp_path / "d"
    argv = ["depth", str(tmp_path / "scene"), "--view", "00000001", "--out", str(out)]
    argv += ["--ray", "10,12", "--ray", "47,39"]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    names = sorted(p.name for p in out.iterdir())
    for expected in (
        "00000001.pfm",
        "00000001.png",
        "00000001_conf.pfm",
        "00000001_conf.png",
        "00000001_coarse.pfm",
        "00000001_coarse.png",
        "00000001_ray_10_12.png",
        "00000001_ray_47_39.png",
        "00000001_network.pfm",
        "00000001_network.png",
    ):
        assert expected in names
    # the depth settings are reconstruct's: one place makes them
    assert options[-1] == predictor_stage.predictor_options(preset("default"))
    assert options[-1]["ncc"] == DepthConfig().ncc_options().to_dict()
    np.testing.assert_allclose(
        read_pfm(out / "00000001_network.pfm"), read_pfm(out / "00000001.pfm") * 1.01, rtol=1e-6
    )
    code, _, err = run_cli(argv + ["--out", str(tmp_path / "plain"), "--no-ncc-refine"], capsys)
    assert code == 0, err
    assert "ncc" not in options[-1]
    assert not (tmp_path / "plain" / "00000001_network.pfm").exists()
    strided = argv + ["--out", str(tmp_path / "s1"), "--set", "ray_stride=1"]
    code, _, err = run_cli(strided, capsys)
    assert code == 0, err
    assert options[-1]["ray_stride"] == 1
    code, _, err = run_cli(argv + ["--set", "ray_strid=1"], capsys)
    assert code == 2 and "--set" in err and "unknown setting 'ray_strid'" in err
    code, _, err = run_cli(argv[:-4] + ["--ray", "480,2"], capsys)
    assert_one_line_error(code, err, "outside")


def test_set_overrides_a_setting_and_refiltering_reuses_depth(tmp_path, capsys, monkeypatch):
    plane_scene(tmp_path / "scene")
    out = tmp_path / "o.ply"
    args = ["reconstruct", str(out), "--mvsnet-scene", str(tmp_path / "scene"), "--num-src", "3"]
    first = PlanePredictor([0, 0, 1], 5.0)
    monkeypatch.setattr(predictor_stage, "default_predictor", lambda w, d, **kw: first)
    code, _, err = run_cli(args, capsys)
    assert code == 0, err
    assert len(first.calls) == 5
    summary = json.loads((tmp_path / "o_work" / "summary.json").read_text())
    assert summary["config"]["filter"]["min_consistent"] == 3
    # a new filter: the depth maps come from the cache, the cloud and summary are new
    again = PlanePredictor([0, 0, 1], 5.0)
    monkeypatch.setattr(predictor_stage, "default_predictor", lambda w, d, **kw: again)
    code, _, err = run_cli(
        args + ["--set", "min_consistent=1", "--set", "max_reproj_error=2"], capsys
    )
    assert code == 0, err
    assert again.calls == []
    summary = json.loads((tmp_path / "o_work" / "summary.json").read_text())
    assert summary["config"]["filter"]["min_consistent"] == 1
    assert summary["config"]["filter"]["max_reproj_error"] == 2.0
    assert summary["depth_cached"] == 5 and summary["depth_computed"] == 0
    # a bad setting is a usage error before any work
    out.unlink()
    code, _, err = run_cli(args + ["--set", "min_consistent=many"], capsys)
    assert code == 2 and "--set" in err and "min_consistent must be an integer" in err
    assert not out.exists()


def test_debug_and_quiet_may_follow_the_command(tmp_path, capsys, fake_weights):
    from raymvs_cli.core.errors import RaymvsError

    # --debug after the command: the exception itself (a traceback), not the one-line error
    with pytest.raises(RaymvsError, match="image folder not found"):
        main(["reconstruct", str(tmp_path / "nope"), str(tmp_path / "o.ply"), "--debug"])
    plane_scene(tmp_path / "scene")
    outputs = {}
    for flag in ([], ["--quiet"], ["-q"]):
        ply = tmp_path / f"out{len(outputs)}.ply"
        argv = ["reconstruct", "--mvsnet-scene", str(tmp_path / "scene"), str(ply)]
        code, out, err = run_cli([*argv, "--max-size", "48", *flag], capsys)
        assert code == 0, err
        assert ply.is_file()
        outputs[" ".join(flag)] = out + err
    assert "wrote" in outputs[""]  # the info log of a normal run
    assert "wrote" not in outputs["--quiet"] and "wrote" not in outputs["-q"]
