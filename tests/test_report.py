"""``work/report.png``: one cell per photo (photo, depth, confidence, kept pixels), marked
when a photo is unregistered or gives no point, and the cloud's picture."""

import json

import cv2
import numpy as np
import pytest
from _pipeline_helpers import PlanePredictor, plane_scene
from test_pipeline_errors import run_cli

from raymvs_cli import report
from raymvs_cli.io.scene import load_mvsnet_scene
from raymvs_cli.mvs import predictor as predictor_stage
from raymvs_cli.report import make_report, sheet_layout

RED = np.array(report.RED)


@pytest.fixture
def run(tmp_path, capsys, monkeypatch):
    """A reconstruct run on a 5-view plane scene (48x40 photos), from the command line."""
    plane_scene(tmp_path / "scene")
    pred = PlanePredictor([0, 0, 1], 5.0)
    monkeypatch.setattr(predictor_stage, "default_predictor", lambda w, d, **kw: pred)
    argv = ["reconstruct", "--mvsnet-scene", str(tmp_path / "scene"), str(tmp_path / "o.ply")]
    code, out, err = run_cli(argv + ["--num-src", "3"], capsys)
    assert code == 0, err
    return {"work": tmp_path / "o_work", "scene": tmp_path / "scene", "text": out + err}


def _sheet(path):
    return cv2.imread(str(path))[:, :, ::-1]


def _tile(sheet, layout, cell, tile):
    x, y = layout.tile_origin(cell, tile)
    return sheet[y : y + layout.tile_h, x : x + layout.tile_w]


def test_layout_by_hand():
    layout = sheet_layout(5, 40 / 48)
    # tiles 160 x round(160 * 40 / 48) = 133; one column: the header's width decides
    assert (layout.columns, layout.rows, layout.tile_w, layout.tile_h) == (1, 5, 160, 133)
    assert layout.width == 10 + 520 + 640 + 10
    assert layout.height == 10 + 480 + 10 + 5 * (18 + 133) + 4 * 12 + 10
    many = sheet_layout(300, 0.8)
    assert many.columns > 1 and max(many.width, many.height) <= report.MAX_SIDE
    assert many.columns * many.rows >= 300
    fifty = sheet_layout(50, 0.8)
    assert fifty.tile_w == 160 and max(fifty.width, fifty.height) <= report.MAX_SIDE


def test_report_after_a_run(run):
    work = run["work"]
    path = work / "report.png"
    assert path.is_file()
    summary = json.loads((work / "summary.json").read_text())
    assert summary["report"] == str(path)
    assert any(line.startswith("│ report ") for line in run["text"].splitlines())  # the table
    sheet = _sheet(path)
    layout = sheet_layout(5, 40 / 48)
    assert sheet.shape == (layout.height, layout.width, 3) == (1313, 1180, 3)
    # the cloud: most of its picture is the plane, not the white background
    x0 = layout.width - report.PAD - report.CLOUD_W
    cloud = sheet[report.PAD : report.PAD + report.CLOUD_H, x0 : x0 + report.CLOUD_W]
    assert np.mean(np.any(cloud < 250, axis=2)) > 0.3
    for cell in range(5):
        depth, kept = _tile(sheet, layout, cell, 1), _tile(sheet, layout, cell, 3)
        assert not np.all(depth == RED, axis=2).mean() > 0.5  # a depth picture, not a marker
        assert depth.std() > 5  # the plane's depth varies across the view
        assert np.mean(kept.min(axis=2) > 200) > 0.3  # most pixels kept: white


def test_unregistered_and_empty_views_are_marked(run, tmp_path):
    work = run["work"]
    views = load_mvsnet_scene(run["scene"]).views[:3]
    extra = run["scene"] / "images" / "00000004.png"
    out = make_report(
        work,
        views,
        {"00000000": 100, "00000002": 0},  # 00000001: no depth map; 00000002: no point
        unregistered={"zz_unregistered.png": extra},
        lines=["title", "a line"],
        out=tmp_path / "r.png",
    )
    sheet = _sheet(out)
    layout = sheet_layout(4, 40 / 48)
    assert sheet.shape == (layout.height, layout.width, 3)

    def red_fraction(tile):
        return np.all(tile == RED, axis=2).mean()

    assert red_fraction(_tile(sheet, layout, 0, 1)) < 0.05  # a depth map
    assert red_fraction(_tile(sheet, layout, 1, 1)) > 0.8  # "no depth map"
    assert red_fraction(_tile(sheet, layout, 3, 1)) > 0.8  # "not registered"
    assert red_fraction(_tile(sheet, layout, 3, 0)) < 0.05  # its photo is shown
    # the view that gave no point has a red frame; the others do not
    for cell, framed in ((0, False), (2, True)):
        x, y = layout.cell_origin(cell)
        column = sheet[y + report.NAME_H + 5 : y + layout.cell_h - 5, x]
        assert (red_fraction(column[:, None]) > 0.9) == framed
    # no cloud given: its place says so, on the background
    x0 = layout.width - report.PAD - report.CLOUD_W
    cloud = sheet[report.PAD : report.PAD + report.CLOUD_H, x0 : x0 + report.CLOUD_W]
    assert np.mean(np.all(cloud == report.BACKGROUND, axis=2)) > 0.95
