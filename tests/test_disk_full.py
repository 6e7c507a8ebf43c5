"""A full disk during SfM's feature extraction, before the depth stage and before fusion: exit
status 1 and one line, nothing half-written kept as done, and the rerun (space freed) finishing.

The disks are small tmpfs file systems the tests mount (root only: skipped otherwise).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
from _pipeline_helpers import PlanePredictor, plane_scene
from test_pipeline_errors import run_cli

from raymvs_cli.io.disk import RESERVE, check_free_space, with_margin
from raymvs_cli.mvs import predictor as predictor_stage

REPO = Path(__file__).resolve().parents[1]
IMAGES = REPO / "examples" / "tabletop" / "images"
RESUME = "free some space and rerun the command to resume"


class SmallDisks:
    """tmpfs file systems mounted for a test, unmounted after it."""

    def __init__(self):
        self.mounted: list[Path] = []

    def mount(self, path: Path, size: str) -> Path:
        path.mkdir(parents=True, exist_ok=True)
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
            capture_output=True,
            text=True,
        )
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs: {done.stderr.strip()}")
        self.mounted.append(path)
        return path

    def resize(self, path: Path, size: str) -> None:
        subprocess.run(["mount", "-o", f"remount,size={size}", str(path)], check=True)

    def unmount_all(self) -> None:
        for path in reversed(self.mounted):
            subprocess.run(["umount", "-l", str(path)], check=False)


@pytest.fixture
def disks():
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    small = SmallDisks()
    try:
        yield small
    finally:
        small.unmount_all()


@pytest.fixture
def plane_predictor(monkeypatch):
    monkeypatch.setattr(
        predictor_stage, "default_predictor", lambda w, d, **kw: PlanePredictor([0, 0, 1], 5)
    )


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "Aborted at" not in err and "terminate called" not in err
    return lines[0]


def temp_files(folder: Path) -> list[Path]:
    return list(folder.rglob(".*.tmp-*"))


@pytest.mark.slow
def test_full_disk_during_feature_extraction(tmp_path, capsys, disks):
    """COLMAP writes its database on a worker thread: on a full disk SQLite's error aborts the
    SfM child (glog's stack trace on its stderr); the command ends with one line."""
    disk = disks.mount(tmp_path / "disk", "1m")
    out = disk / "out.ply"
    argv = ["-q", "reconstruct", str(IMAGES), str(out), "--max-size", "160"]
    code, _, err = run_cli(argv, capsys)
    assert code == 1
    sfm_dir = disk / "out_work" / "sfm"
    database = sfm_dir / "database.db"
    assert one_line(err) == (
        f"error: {database}: no space left on the device while SfM wrote its database: {RESUME}"
    )
    assert not (sfm_dir / "features.done").exists() and not out.exists()
    disks.resize(disk, "256m")
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    assert out.is_file() and (sfm_dir / "features.done").is_file()
    assert not (sfm_dir / "database.db-wal").exists()  # the aborted writer's log: removed
    assert len(json.loads((sfm_dir / "sfm.json").read_text())["registered"]) == 12


def test_full_disk_before_the_depth_stage(tmp_path, capsys, disks, plane_predictor):
    scene = tmp_path / "scene"
    plane_scene(scene)
    work = disks.mount(tmp_path / "work", "1m")
    out = tmp_path / "o.ply"
    argv = ["-q", "reconstruct", "--mvsnet-scene", str(scene), str(out), "--work", str(work)]
    code, _, err = run_cli(argv, capsys)
    assert code == 1
    line = one_line(err)
    where = work / "depth"
    assert line.startswith(
        f"error: {where}: too little space left on the device for the depth maps (about 16 MiB "
        "needed, "
    )
    assert line.endswith(f"free); finished work is kept: {RESUME}")
    assert not list((work / "depth").glob("*.pfm")) and not out.exists()
    disks.resize(work, "64m")
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    assert out.is_file() and len(list((work / "depth").glob("*_conf.pfm"))) == 5


def test_full_disk_before_fusion(tmp_path, capsys, disks, plane_predictor):
    scene = tmp_path / "scene"
    plane_scene(scene)
    disk = disks.mount(tmp_path / "disk", "1m")
    out, work = disk / "o.ply", tmp_path / "work"
    argv = ["-q", "reconstruct", "--mvsnet-scene", str(scene), str(out), "--work", str(work)]
    code, _, err = run_cli(argv, capsys)
    assert code == 1
    line = one_line(err)
    assert line.startswith(
        f"error: {disk}: too little space left on the device for the point cloud (about 16 MiB "
        "needed, "
    )
    assert line.endswith(f"free); finished work is kept: {RESUME}")
    assert not out.exists() and temp_files(disk) == []
    assert len(list((work / "depth").glob("*.json"))) == 5  # the depth maps are kept
    disks.resize(disk, "64m")
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    assert out.is_file()
    assert json.loads((work / "summary.json").read_text())["depth_cached"] == 5


def test_check_free_space_margin(tmp_path, monkeypatch):
    import raymvs_cli.io.disk as disk

    assert with_margin(0) == RESERVE and with_margin(100 * 2**20) == 120 * 2**20 + RESERVE
    check_free_space(tmp_path / "not" / "yet", 1000, "x")  # the nearest existing folder counts
    free = shutil.disk_usage(tmp_path).free
    with pytest.raises(Exception, match="too little space left on the device for the photos"):
        check_free_space(tmp_path, free, "the photos")
    monkeypatch.setattr(disk, "free_bytes", lambda path: None)
    check_free_space(tmp_path, 10**18, "x")  # unknown free space: no refusal
