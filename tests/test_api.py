"""The Python API: ``from raymvs_cli import reconstruct`` runs the pipeline like the CLI does."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from _pipeline_helpers import PlanePredictor, plane_scene

from raymvs_cli.io.ply import read_ply
from raymvs_cli.mvs import predictor as predictor_stage


@pytest.fixture
def plane_weights(monkeypatch):
    """The weights loader replaced by the exact depth of the scene's plane z = 5."""
    loaded = []

    def load(weights, device, **options):
        loaded.append((weights, device, options))
        return PlanePredictor([0, 0, 1], 5.0)

    monkeypatch.setattr(predictor_stage, "default_predictor", load)
    return loaded


def test_reconstruct_through_the_api(tmp_path, plane_weights):
    from raymvs_cli import RunSummary, reconstruct

    plane_scene(tmp_path / "scene")
    out = tmp_path / "clouds" / "plane.ply"
    calls = []
    summary = reconstruct(
        None,
        str(out),  # str or Path alike
        mvsnet_scene=tmp_path / "scene",
        config="default",
        settings=["num_src=3", "max_size=48"],
        device="cpu",
        progress=lambda task, done, total: calls.append((task, done, total)),
    )
    assert isinstance(summary, RunSummary)
    assert summary.points > 0 and summary.views == 5 and summary.views_fused == 5
    assert summary.source == "mvsnet-scene"
    # the CLI's default work folder: OUT's stem + _work beside OUT
    assert summary.work_dir == str(tmp_path / "clouds" / "plane_work")
    assert (tmp_path / "clouds" / "plane_work" / "summary.json").is_file()
    assert summary.config["view_selection"]["num_src"] == 3
    assert summary.config["depth"]["max_size"] == 48
    assert len(plane_weights) == 1 and plane_weights[0][1] == "cpu"
    assert calls and calls[-1][1] == calls[-1][2]  # progress reported, last task finished
    cloud = read_ply(out)
    assert len(cloud["xyz"]) == summary.points
    assert np.abs(cloud["xyz"][:, 2] - 5.0).max() < 1e-3  # the plane z = 5, exactly
    saved = json.loads((tmp_path / "clouds" / "plane_work" / "summary.json").read_text())
    assert saved["points"] == summary.points

    # a ReconstructConfig and a mapping of typed settings work too; rerunning reuses the cache
    from raymvs_cli import preset

    again = reconstruct(
        None,
        out,
        mvsnet_scene=tmp_path / "scene",
        config=preset("default"),
        settings={"num_src": 3, "max_size": 48},
        work_dir=tmp_path / "clouds" / "plane_work",
        device="cpu",
    )
    assert again.depth_cached == 5 and again.depth_computed == 0
    assert again.points == summary.points


def test_reconstruct_checks_its_arguments_before_any_work(tmp_path, plane_weights):
    from raymvs_cli import reconstruct

    scene = tmp_path / "scene"
    with pytest.raises(ValueError, match="must be a .ply"):
        reconstruct(None, tmp_path / "out.xyz", mvsnet_scene=scene)
    with pytest.raises(ValueError, match="unknown preset 'fastest'"):
        reconstruct(None, tmp_path / "o.ply", mvsnet_scene=scene, config="fastest")
    with pytest.raises(ValueError, match="unknown setting 'max_sise'"):
        reconstruct(None, tmp_path / "o.ply", mvsnet_scene=scene, settings=["max_sise=3"])
    with pytest.raises(ValueError, match="images is needed"):
        reconstruct(None, tmp_path / "o.ply")
    with pytest.raises(ValueError, match="not both"):
        reconstruct(tmp_path, tmp_path / "o.ply", mvsnet_scene=scene, colmap_model=scene)
    with pytest.raises(ValueError, match="device"):
        reconstruct(tmp_path, tmp_path / "o.ply", device="gpu")
    with pytest.raises(TypeError, match="config"):
        reconstruct(tmp_path, tmp_path / "o.ply", config=3)
    assert plane_weights == [] and list(tmp_path.iterdir()) == []  # nothing ran, nothing written


def test_import_raymvs_cli_is_light():
    code = (
        "import sys, raymvs_cli, raymvs_cli.cli\n"
        "heavy = sorted({'torch', 'cv2', 'pycolmap', 'open3d'} & set(sys.modules))\n"
        "assert not heavy, heavy\n"
        "assert 'reconstruct' in dir(raymvs_cli)\n"
        "try:\n"
        "    raymvs_cli.no_such_name\n"
        "except AttributeError as exc:\n"
        "    assert 'no_such_name' in str(exc)\n"
        "else:\n"
        "    raise SystemExit('no AttributeError')\n"
        "from raymvs_cli import reconstruct, ReconstructConfig, preset\n"
        "import raymvs_cli.api, raymvs_cli.config\n"
        "heavy = sorted({'torch', 'cv2', 'pycolmap', 'open3d'} & set(sys.modules))\n"
        "assert not heavy, heavy  # the API loads them when it runs, after prepare_process\n"
        "assert reconstruct is raymvs_cli.api.reconstruct\n"
        "assert preset('fast') == raymvs_cli.config.PRESETS['fast']\n"
        "assert isinstance(preset('fast'), ReconstructConfig)\n"
        "names = set(raymvs_cli.__all__) - {'__version__'}\n"
        "assert names == set(raymvs_cli._LAZY), names ^ set(raymvs_cli._LAZY)\n"
        "assert all(getattr(raymvs_cli, n) is not None for n in names)\n"
        "print('ok')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr
