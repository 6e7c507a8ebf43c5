"""Reliability: clean stops on any signal, bit-identical reruns, one run per folder, full disks."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _pipeline_helpers import PlanePredictor, plane_scene
from test_pipeline_errors import run_cli

from raymvs_cli.io.lock import LOCK_NAME, folder_lock
from raymvs_cli.io.pfm import read_pfm
from raymvs_cli.mvs import predictor as predictor_stage

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
EXAMPLE = REPO / "examples" / "tabletop"


def error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.strip()]


def temp_files(folder: Path) -> list[Path]:
    """Files an atomic writer left behind (``.NAME.tmp-XXXX``)."""
    return [p for p in folder.rglob(".*.tmp-*")]


def wait_for(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


# ---- stop signals ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("sig", "mode"),
    [
        (signal.SIGTERM, "python"),
        (signal.SIGHUP, "python"),
        (signal.SIGINT, "python"),
        (signal.SIGTERM, "native"),
    ],
)
def test_stop_signal_during_depth_is_one_line_and_resumable(tmp_path, sig, mode):
    scene = tmp_path / "scene"
    plane_scene(scene)
    out, marker = tmp_path / "out.ply", tmp_path / "blocked"
    driver = [sys.executable, str(TESTS / "_stop_driver.py"), str(scene), str(out), str(marker)]
    proc = subprocess.Popen(
        driver + [mode], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        wait_for(lambda: marker.exists() or proc.poll() is not None, 60, "the blocked predictor")
        assert proc.poll() is None, proc.communicate()
        t0 = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig, err
    lines = error_lines(err)
    assert lines == [
        f"interrupted ({signal.Signals(sig).name}): finished work is kept; rerun the command "
        "to resume"
    ], err
    assert "Aborted at" not in err and "stack trace" not in err
    if mode == "native":  # the watcher ended the process after its grace period
        assert time.monotonic() - t0 < 20
    work = tmp_path / "out_work"
    assert not out.exists() and temp_files(tmp_path) == []
    assert (work / "depth" / "00000000.pfm").is_file()  # the first view was finished
    # the rerun resumes (the first view's map is reused) and finishes
    rerun = subprocess.run(driver + ["none"], cwd=tmp_path, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert json.loads((work / "summary.json").read_text())["depth_cached"] >= 1
    assert out.is_file()


def test_sigterm_during_sfm_is_one_line_without_a_native_stack_trace(tmp_path):
    """pycolmap installs glog's failure-signal handler (SIGTERM: 'Aborted at ... stack trace');
    a running command takes SIGTERM back."""
    images = tmp_path / "images"
    images.mkdir()
    for p in sorted((EXAMPLE / "images").iterdir()):
        (images / p.name).write_bytes(p.read_bytes())
    argv = [sys.executable, "-m", "raymvs_cli.cli", "reconstruct", str(images)]
    argv += [str(tmp_path / "out.ply"), "--max-size", "64"]
    proc = subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    database = tmp_path / "out_work" / "sfm" / "database.db"
    try:
        wait_for(lambda: database.exists() or proc.poll() is not None, 60, "SfM to start")
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        _, err_bytes = proc.communicate(timeout=30)
    finally:
        proc.kill()
    err = err_bytes.decode("utf-8", "replace")
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "Aborted at" not in err and "stack trace" not in err and "SIGTERM received" not in err
    assert error_lines(err)[-1].startswith("interrupted (SIGTERM)"), err
    assert not (tmp_path / "out.ply").exists()


# ---- determinism -------------------------------------------------------------------------------
def reconstruct_cmd(out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "raymvs_cli.cli",
        "-q",
        "reconstruct",
        "--mvsnet-scene",
        str(EXAMPLE),
        str(out),
        "--max-size",
        "128",
        "--set",
        "save_png=false",
    ]


def test_straight_and_killed_then_resumed_runs_give_the_same_bytes(tmp_path):
    """The shipped network on the bundled example: two straight runs and a run killed (SIGKILL)
    after a few depth maps and resumed write byte-identical PLYs: the feature cache computes
    every image's features alone (a batch of five gives features ~5e-7 off those of a batch of
    one), so a resumed run sees the same features as a straight one."""
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    a, b, c = (tmp_path / n / "cloud.ply" for n in "abc")
    for out in (a, b):
        subprocess.run(reconstruct_cmd(out), check=True, env=env, capture_output=True)
    assert a.read_bytes() == b.read_bytes()

    depth = c.parent / "cloud_work" / "depth"
    proc = subprocess.Popen(reconstruct_cmd(c), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        wait_for(lambda: len(list(depth.glob("*.json"))) >= 3 or proc.poll() is not None, 120,
                 "three depth maps")  # fmt: skip
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    kept = len(list(depth.glob("*.json")))
    assert 3 <= kept < 12, "the run was not stopped in its depth stage"
    subprocess.run(reconstruct_cmd(c), check=True, env=env, capture_output=True)
    summary = json.loads((c.parent / "cloud_work" / "summary.json").read_text())
    assert summary["depth_cached"] >= 3
    assert c.read_bytes() == a.read_bytes()


# ---- one run per folder ------------------------------------------------------------------------
def test_a_second_run_on_a_folder_in_use_refuses_with_one_line(tmp_path, capsys, monkeypatch):
    scene = tmp_path / "scene"
    plane_scene(scene)
    monkeypatch.setattr(
        predictor_stage, "default_predictor", lambda w, d, **kw: PlanePredictor([0, 0, 1], 5)
    )
    work = tmp_path / "work"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom raymvs_cli.io.lock import folder_lock\n"
         f"with folder_lock({str(work)!r}):\n    print('locked', flush=True)\n    time.sleep(60)"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        argv = ["-q", "reconstruct", "--mvsnet-scene", str(scene), str(tmp_path / "o.ply")]
        code, _, err = run_cli(argv + ["--work", str(work)], capsys)
        assert code == 1
        assert len(error_lines(err)) == 1, err
        assert "in use by another raymvs run" in err and f"pid {holder.pid}" in err
        assert not (tmp_path / "o.ply").exists() and not (work / "depth").exists()
    finally:
        holder.kill()
        holder.wait()
    # the holder was killed without releasing anything: its lock file is taken over
    assert json.loads((work / LOCK_NAME).read_text())["pid"] == holder.pid
    code, _, err = run_cli(argv + ["--work", str(work)], capsys)
    assert code == 0, err
    assert "taking over the lock" in err and str(holder.pid) in err
    assert (tmp_path / "o.ply").is_file()
    assert (work / LOCK_NAME).read_text() == ""  # released at the end


def test_folder_lock_is_exclusive_within_a_process_too(tmp_path):
    with folder_lock(tmp_path / "w"):
        with pytest.raises(Exception, match="in use by another raymvs run"):
            with folder_lock(tmp_path / "w"):
                pass
    with folder_lock(tmp_path / "w"):  # released
        pass


# ---- full disk ---------------------------------------------------------------------------------
def test_disk_full_is_one_line_keeps_finished_work_and_resumes(tmp_path, capsys, monkeypatch):
    scene = tmp_path / "scene"
    plane_scene(scene)
    monkeypatch.setattr(
        predictor_stage, "default_predictor", lambda w, d, **kw: PlanePredictor([0, 0, 1], 5)
    )
    import raymvs_cli.io.pfm as pfm
    from raymvs_cli.io.atomic import atomic_write

    real_write = pfm.atomic_write_bytes
    writes = []

    def full_disk(path, data):  # each view writes 3 PFMs: coarse, confidence, depth
        writes.append(path)
        if len(writes) == 8:  # the third view's confidence map: the disk fills up mid-write
            with atomic_write(path) as tmp:
                tmp.write_bytes(data[:10])
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp))
        return real_write(path, data)

    monkeypatch.setattr(pfm, "atomic_write_bytes", full_disk)
    out = tmp_path / "o.ply"
    argv = ["-q", "reconstruct", "--mvsnet-scene", str(scene), str(out), "--set", "save_png=false"]
    code, _, err = run_cli(argv, capsys)
    assert code == 1
    lines = error_lines(err)
    assert len(lines) == 1 and "no space left on the device" in lines[0], err
    assert "rerun the command to resume" in lines[0]
    work = tmp_path / "o_work"
    assert not out.exists() and temp_files(tmp_path) == []
    done = sorted(p.name for p in (work / "depth").glob("*.json"))
    assert done == ["00000000.json", "00000001.json"]
    for name in ("00000000", "00000001"):
        assert np.isfinite(read_pfm(work / "depth" / f"{name}.pfm")).all()
    # space freed: the rerun reuses both finished maps
    monkeypatch.setattr(pfm, "atomic_write_bytes", real_write)
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    summary = json.loads((work / "summary.json").read_text())
    assert summary["depth_cached"] == 2 and out.is_file()
