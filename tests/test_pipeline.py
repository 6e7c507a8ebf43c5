import json

import numpy as np
import pytest
from _pipeline_helpers import PlanePredictor, plane_scene

from raymvs_cli.config import preset
from raymvs_cli.core.errors import RaymvsError
from raymvs_cli.io.mvsnet import read_pair
from raymvs_cli.io.pfm import read_pfm
from raymvs_cli.io.ply import read_ply
from raymvs_cli.io.workdir import load_prepared
from raymvs_cli.pipeline import Inputs, RunOptions, reconstruct


@pytest.fixture
def scene(tmp_path):
    info = plane_scene(tmp_path / "scene")
    info["root"] = tmp_path / "scene"
    return info


def _run(scene, tmp_path, predictor, config=None, **kw):
    config = config or preset("default").with_overrides(num_src=3, max_size=48)
    return reconstruct(
        Inputs(mvsnet_scene=scene["root"]),
        tmp_path / "out.ply",
        tmp_path / "work",
        config,
        RunOptions(predictor=predictor, device="cpu", **kw),
    )


class _OneViewWrong(PlanePredictor):
    """Exact plane depth, except 20 % too deep for the view of call number ``wrong``."""

    def __init__(self, *args, wrong: int, **kw):
        super().__init__(*args, **kw)
        self.wrong = wrong

    def __call__(self, *args, **kw):
        out = super().__call__(*args, **kw)
        if len(self.calls) == self.wrong:
            out["depth"] = out["depth"] * 1.2
        return out


@pytest.mark.parametrize(
    "wrong_view, min_consistent, check_sources, tight, view0_kept",
    [
        (1, 3, 3, 0, False),  # depth sources 1, 2, 3 with 1 wrong: only 2 agree
        (1, 3, 4, 0, True),  # view 4 checks too and confirms: 2, 3, 4 agree
        (4, 4, 4, 0, True),  # an extra checking view never raises the bar: 3 sources are enough
        (1, 3, 3, 2, True),  # the 2 that agree do so exactly: the tight level keeps the pixels
    ],
)
def test_filter_checks_with_more_views_than_the_depth_sources(
    scene, tmp_path, wrong_view, min_consistent, check_sources, tight, view0_kept
):
    config = preset("default").with_overrides(
        num_src=3,
        max_size=48,
        min_consistent=min_consistent,
        check_sources=check_sources,
        tight_consistent=tight,
    )
    pred = _OneViewWrong(scene["normal"], scene["offset"], wrong=wrong_view + 1)
    summary = _run(scene, tmp_path, pred, config)
    assert all(c[0] == 4 for c in pred.calls)  # the network still gets ref + 3 sources
    assert (summary.points_per_view["00000000"] > 0) == view0_kept


def test_mvsnet_scene_end_to_end(scene, tmp_path):
    pred = PlanePredictor(scene["normal"], scene["offset"])
    summary = _run(scene, tmp_path, pred)
    assert len(pred.calls) == 5 and all(c == (4, 40, 48) for c in pred.calls)  # ref + 3 sources
    cloud = read_ply(tmp_path / "out.ply")
    xyz = cloud["xyz"]
    assert summary.points == len(xyz) > 0.5 * 5 * 40 * 48
    np.testing.assert_allclose(xyz[:, 2], 5.0, atol=1e-4)  # every point on the plane z = 5
    # plane normal towards the cameras (at z = 0); isolated pixels fall back to the view ray
    assert np.mean(cloud["normals"][:, 2] < -0.999) > 0.99
    assert (cloud["normals"][:, 2] < 0).all()
    assert cloud["rgb"].dtype == np.uint8

    work = tmp_path / "work"
    # ranked neighbours: 3 depth sources (the calls above), all 4 check the filter
    assert read_pair(work / "pairs.txt")[0] == [(1, 1.0), (2, 1.0), (3, 1.0), (4, 1.0)]
    for name in ("00000000", "00000004"):
        assert read_pfm(work / "depth" / f"{name}.pfm").shape == (40, 48)
        assert (work / "depth" / f"{name}_conf.pfm").is_file()
        assert (work / "depth" / f"{name}.png").is_file()
        assert (work / "masks" / f"{name}_mask.png").is_file()
    data = json.loads((work / "summary.json").read_text())
    assert data["views_fused"] == 5 and data["depth_computed"] == 5
    assert set(data["timings"]) >= {"cameras", "depth", "filter", "fusion"}
    assert sum(data["points_per_view"].values()) == summary.points
    assert not list(tmp_path.rglob(".*tmp-*"))  # no temporary files left
    prepared = load_prepared(work)
    assert [v.name for v in prepared.views] == [f"{i:08d}" for i in range(5)]
    assert prepared.gt_depth_paths[0].name == "00000000.pfm"


def test_every_run_writes_its_log_and_identity(scene, tmp_path):
    from raymvs_cli import __version__

    summary = _run(scene, tmp_path, PlanePredictor(scene["normal"], scene["offset"]))
    work = tmp_path / "work"
    text = (work / "raymvs.log").read_text()
    assert f"raymvs: {__version__}" in text and "versions:" in text and "pycolmap" in text
    assert "DEBUG" in text and "device: cpu" in text  # the file has DEBUG lines too
    data = json.loads((work / "summary.json").read_text())
    identity = data["identity"]
    assert identity["raymvs"] == __version__ and identity["device"] == "cpu"
    assert {"torch", "pycolmap", "open3d", "numpy"} <= set(identity["versions"])
    assert identity["log"] == str(work / "raymvs.log") == summary.identity["log"]
    assert identity["predictor"] == "supplied by the caller"


def test_a_failed_run_leaves_its_error_in_the_log(scene, tmp_path):
    class Broken(PlanePredictor):
        def __call__(self, *args, **kw):
            raise RaymvsError("the predictor broke")

    with pytest.raises(RaymvsError, match="the predictor broke"):
        _run(scene, tmp_path, Broken(scene["normal"], scene["offset"]))
    text = (tmp_path / "work" / "raymvs.log").read_text()
    assert "run stopped: RaymvsError: the predictor broke" in text.splitlines()[-1]


def test_rerun_reuses_depth_maps(scene, tmp_path):
    _run(scene, tmp_path, PlanePredictor(scene["normal"], scene["offset"]))
    again = PlanePredictor(scene["normal"], scene["offset"])
    summary = _run(scene, tmp_path, again)
    assert again.calls == [] and summary.depth_cached == 5
    forced = PlanePredictor(scene["normal"], scene["offset"])
    _run(scene, tmp_path, forced, overwrite=True)
    assert len(forced.calls) == 5


def test_interrupted_run_resumes(scene, tmp_path):
    pred = PlanePredictor(scene["normal"], scene["offset"], interrupt_at=3)
    with pytest.raises(KeyboardInterrupt):
        _run(scene, tmp_path, pred)
    depth_dir = tmp_path / "work" / "depth"
    assert sorted(p.name for p in depth_dir.glob("*.pfm") if "_" not in p.name) == [
        "00000000.pfm",
        "00000001.pfm",
    ]
    assert not list(tmp_path.rglob(".*tmp-*"))
    assert not (tmp_path / "out.ply").exists()
    resumed = PlanePredictor(scene["normal"], scene["offset"])
    summary = _run(scene, tmp_path, resumed)
    assert len(resumed.calls) == 3 and summary.depth_cached == 2
    assert (tmp_path / "out.ply").is_file()


def test_inconsistent_depths_are_filtered(scene, tmp_path):
    class Noisy(PlanePredictor):
        def __call__(self, *a, **kw):
            out = super().__call__(*a, **kw)
            rng = np.random.default_rng(len(self.calls))
            out["depth"] = out["depth"] * rng.uniform(0.8, 1.2, out["depth"].shape)
            return out

    summary = _run(scene, tmp_path, Noisy(scene["normal"], scene["offset"]))
    # random 20 % depth noise is almost never consistent in 3 sources
    assert summary.points < 0.01 * 5 * 40 * 48
