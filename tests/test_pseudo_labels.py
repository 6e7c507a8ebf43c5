import json

import numpy as np
import pytest
from click.testing import CliRunner

from raymvs_cli.core.errors import RaymvsError
from raymvs_cli.core.types import View
from raymvs_cli.io.images import write_image
from raymvs_cli.io.pfm import read_pfm, write_pfm
from raymvs_cli.io.scene import load_mvsnet_scene
from raymvs_cli.io.workdir import PreparedViews, views_to_json
from raymvs_cli.mvs.filtering import mask_to_rgb
from raymvs_cli.train import MVSDataset
from raymvs_cli.train.pseudo_labels import export_pseudo_labels

H, W = 48, 64  # the depth maps' size; the photos are twice as large


def _work_folder(root, kept_shares=(0.5, 0.3, 0.0, 0.4)):
    """A finished run's work folder: views.json, depth maps and the filter's masks (view 2
    keeps nothing)."""
    rng = np.random.default_rng(0)
    work = root / "work"
    views = []
    for i, share in enumerate(kept_shares):
        K = np.array([[100.0, 0, 2 * W / 2 - 0.5], [0, 100, 2 * H / 2 - 0.5], [0, 0, 1]])
        pose = np.eye(4)
        pose[0, 3] = 0.1 * i
        photo = root / "photos" / f"v{i}.png"
        write_image(photo, rng.integers(0, 255, (2 * H, 2 * W, 3), np.uint8))
        views.append(View(f"v{i}", photo, K, pose, 2 * W, 2 * H, 1.0, 5.0))
        depth = rng.uniform(2, 4, (H, W)).astype(np.float32)
        write_pfm(work / "depth" / f"v{i}.pfm", depth)
        keep = rng.random((H, W)) < share
        write_image(work / "masks" / f"v{i}_mask.png", mask_to_rgb(keep))
    pairs = {i: [(j, 1.0 / (1 + abs(i - j))) for j in range(4) if j != i] for i in range(4)}
    (work / "views.json").write_text(views_to_json(PreparedViews(views, pairs)))
    return work, views


def test_pseudo_labels_are_the_kept_depths_at_the_depth_maps_size(tmp_path):
    work, views = _work_folder(tmp_path)
    out = export_pseudo_labels(work, tmp_path / "scene")
    scene = load_mvsnet_scene(out)
    assert [v.name for v in scene.views] == ["00000000", "00000001", "00000002"]  # v2: no labels
    meta = json.loads((out / "pseudo.json").read_text())
    assert meta["views"] == ["v0", "v1", "v3"] and meta["labelled_share"]["v2"] == 0.0
    for new, old in enumerate((0, 1, 3)):
        label = read_pfm(scene.gt_depth_paths[new])
        depth = read_pfm(work / "depth" / f"v{old}.pfm")
        kept = label > 0
        assert label.shape == (H, W)
        np.testing.assert_array_equal(label[kept], depth[kept])
        assert abs(kept.mean() - (0.5, 0.3, 0.0, 0.4)[old]) < 0.05
        # the camera of the half-size image: cx = (cx + 0.5) / 2 - 0.5
        v = scene.views[new]
        assert (v.width, v.height) == (W, H)
        np.testing.assert_allclose(v.K[0], [50.0, 0, (W - 0.5 + 0.5) / 2 - 0.5], atol=1e-4)
        np.testing.assert_allclose(v.cam_from_world, views[old].cam_from_world, atol=1e-6)
    # sources renumbered, the unlabelled view dropped, best first as in the work folder
    assert [s for s, _ in scene.pairs[2]] == [0, 1]  # v3's sources v0, v1 (v2 dropped)
    assert [s for s, _ in scene.pairs[0]] == [1, 2]
    # a training set over it: samples of the labelled views, crops of the labels
    data = MVSDataset(out, "mvsnet", views=2, crop=(32, 48), augment=False)
    item = data[0]
    assert item["images"].shape == (2, 3, 32, 48) and (item["depth"] > 0).any()


def test_an_export_is_reused_until_the_labels_change(tmp_path):
    work, _ = _work_folder(tmp_path)
    out = export_pseudo_labels(work, tmp_path / "scene")
    stamp = (out / "pseudo.json").stat().st_mtime_ns
    assert export_pseudo_labels(work, out) == out
    assert (out / "pseudo.json").stat().st_mtime_ns == stamp
    write_image(work / "masks" / "v1_mask.png", mask_to_rgb(np.zeros((H, W), bool)))
    export_pseudo_labels(work, out)  # v1 now keeps nothing: left out
    assert json.loads((out / "pseudo.json").read_text())["views"] == ["v0", "v3"]


def test_too_few_labelled_views_is_an_error(tmp_path):
    work, _ = _work_folder(tmp_path, kept_shares=(0.5, 0.0, 0.0))
    with pytest.raises(RaymvsError, match="1 view.*pseudo-labels"):
        export_pseudo_labels(work, tmp_path / "scene")
    assert not (tmp_path / "scene").exists()
    with pytest.raises(RaymvsError, match="views.json"):
        export_pseudo_labels(tmp_path / "nowhere", tmp_path / "scene")


def test_train_command_self_trains_on_a_work_folder(tmp_path):
    from raymvs_cli.cli import cli

    work, _ = _work_folder(tmp_path)
    run = tmp_path / "run"
    args = ["train", "--dataset", "pseudo", "--data-root", str(work), "--out", str(run)]
    args += ["--max-steps", "1", "--epochs", "1", "--steps-per-epoch", "1", "--batch-size", "1"]
    args += ["--crop", "32x48", "--views", "2", "--rays", "16", "--workers", "0"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert (run / "pseudo_labels" / "pseudo.json").is_file() and (run / "last.pt").is_file()
    config = json.loads((run / "config.json").read_text())
    assert config["meta"]["pseudo_labels_from"] == str(work.resolve())
    assert config["meta"]["dataset"] == "pseudo"
