"""SfM's native stages in a child process (raymvs_cli.sfm.native): the same cameras as in this
process, one line when the child aborts or is killed, stop signals stopping the child too."""

from __future__ import annotations

import errno
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from test_reliability import error_lines, wait_for

from raymvs_cli.config import preset
from raymvs_cli.core.errors import RaymvsError
from raymvs_cli.sfm import native
from raymvs_cli.sfm.run import run_sfm

REPO = Path(__file__).resolve().parents[1]
IMAGES = REPO / "examples" / "tabletop" / "images"
FULL_DISK = (
    "no space left on the device while SfM wrote its database: free some space and rerun the "
    "command to resume"
)


def sfm_child(parent: int) -> int | None:
    """The pid of ``parent``'s SfM child process, if it runs."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == parent and b"raymvs_cli.sfm.child" in cmdline:
            return int(entry.name)
    return None


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def reconstruct(out: Path, **kwargs) -> subprocess.Popen:
    argv = [sys.executable, "-m", "raymvs_cli.cli", "-q", "reconstruct", str(IMAGES), str(out)]
    return subprocess.Popen(
        argv + ["--max-size", "160"],
        cwd=out.parent,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def start_and_wait_for_extraction(out: Path, **kwargs) -> tuple[subprocess.Popen, int]:
    """A reconstruct command whose SfM child is extracting features, and the child's pid."""
    proc = reconstruct(out, **kwargs)
    sfm_dir = out.parent / f"{out.stem}_work" / "sfm"
    wait_for(
        lambda: (sfm_dir / "database.db").exists() or proc.poll() is not None, 120, "extraction"
    )
    assert proc.poll() is None and not (sfm_dir / "features.done").exists()
    child = sfm_child(proc.pid)
    assert child is not None and alive(child)
    return proc, child


needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")


@pytest.mark.slow
def test_isolated_and_in_process_sfm_give_the_same_cameras(tmp_path, monkeypatch):
    """The bundled example as ``reconstruct --max-size 160`` runs its SfM: the child process
    writes the same record and the same models, byte for byte, as the in-process stages; its
    progress (the mapper's registrations) and COLMAP's log come through."""
    config = preset("default").sfm.with_overrides(undistort_max_size=160)
    events = []
    isolated = run_sfm(IMAGES, tmp_path / "a", config, progress=lambda *e: events.append(e))
    monkeypatch.setenv(native.ISOLATION_ENV, "0")
    here = run_sfm(IMAGES, tmp_path / "b", config)
    a, b = tmp_path / "a" / "sfm", tmp_path / "b" / "sfm"
    for name in ("sfm.json", "matches.done", "features.done"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    for model in ("sparse", "dense/sparse"):
        files = sorted(p.name for p in (a / model).iterdir())
        assert "images.bin" in files and files == sorted(p.name for p in (b / model).iterdir())
        for name in files:
            assert (a / model / name).read_bytes() == (b / model / name).read_bytes(), name
    assert [v.name for v in isolated.views] == [v.name for v in here.views]
    registering = [e for e in events if e[0] == "SfM: registering images"]
    assert registering[-1] == ("SfM: registering images", 12, 12)
    assert len({e[1] for e in registering}) > 3  # one event per registered image
    for sfm_dir in (a, b):
        (log,) = sfm_dir.glob("colmap.log.*")  # one COLMAP log per run
        text = log.read_text()
        assert "=== Feature extraction ===" in text and "undistort" in text.lower()


def test_a_python_error_in_the_child_is_raised_as_it_was(tmp_path):
    with pytest.raises(RaymvsError, match="cannot read COLMAP model"):
        paths = {"model_dir": tmp_path / "none", "images_dir": tmp_path, "out_dir": tmp_path}
        native.run_stage("undistort", tmp_path, **paths)


def test_how_a_child_ends_becomes_one_line(tmp_path):
    kwargs = {"database": "/w/sfm/database.db", "out_dir": "/w/sfm/dense"}
    abort = (
        "terminate called after throwing an instance of 'std::runtime_error'\n"
        "  what():  [database_sqlite.cc:1737] SQLite error: database or disk is full\n"
        '*** Aborted at 1798148964 (unix time) try "date -d @1798148964"\n'
        "*** SIGABRT (@0x6ddd) received by PID 28125; stack trace: ***\n"
    )
    error = native._ended("extract", kwargs, -signal.SIGABRT, abort, tmp_path)
    assert str(error) == f"/w/sfm/database.db: {FULL_DISK}"
    other = abort.replace("SQLite error: database or disk is full", "Check failed: x == y")
    error = native._ended("map", kwargs, -signal.SIGABRT, other, tmp_path)
    assert str(error) == (
        f"SfM mapping aborted: [database_sqlite.cc:1737] Check failed: x == y (COLMAP log: "
        f"{tmp_path})"
    )
    segv = "*** SIGSEGV (@0x0) received by PID 1 (TID 0x7f) from PID 0; stack trace: ***\n"
    error = native._ended("undistort", kwargs, -signal.SIGSEGV, segv, tmp_path)
    assert "SfM undistortion was ended by SIGSEGV" in str(error)
    raised = {"type": "OSError", "message": "", "errno": errno.ENOSPC, "strerror": "No space"}
    error = native._raised("undistort", kwargs, raised | {"filename": "/w/x.jpg"})
    assert str(error) == (
        "/w/sfm/dense: no space left on the device while SfM wrote the undistorted photos: "
        "free some space and rerun the command to resume"
    )
    error = native._raised("match", kwargs, {"type": "ValueError", "message": "bad pair"})
    assert str(error) == "SfM matching failed: ValueError: bad pair"


@needs_proc
@pytest.mark.slow
def test_a_child_killed_mid_stage_is_one_line_and_the_rerun_resumes(tmp_path):
    out = tmp_path / "out.ply"
    proc, child = start_and_wait_for_extraction(out)
    try:
        subprocess.run(["kill", "-KILL", str(child)], check=True)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 1, err
    assert error_lines(err) == [
        "error: SfM feature extraction was ended by SIGKILL (out of memory?); finished work is "
        "kept: rerun the command to resume"
    ], err
    sfm_dir = tmp_path / "out_work" / "sfm"
    assert not (sfm_dir / "features.done").exists() and not out.exists()
    rerun = reconstruct(out)
    _, err = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, err
    assert out.is_file() and (sfm_dir / "features.done").is_file()
    assert len(json.loads((sfm_dir / "sfm.json").read_text())["registered"]) == 12


@needs_proc
@pytest.mark.parametrize(
    ("sig", "to_group"), [(signal.SIGINT, True), (signal.SIGHUP, False), (signal.SIGTERM, False)]
)
def test_a_stop_signal_stops_the_child_too(tmp_path, sig, to_group):
    """Ctrl-C (SIGINT to the terminal's process group, the child included), or SIGHUP / SIGTERM
    to the command alone: one line, 128 + the signal, the child gone."""
    out = tmp_path / "out.ply"
    proc, child = start_and_wait_for_extraction(out, start_new_session=True)
    try:
        if to_group:
            subprocess.run(["kill", f"-{sig.name[3:]}", "--", f"-{proc.pid}"], check=True)
        else:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig, err
    assert error_lines(err) == [
        f"interrupted ({sig.name}): finished work is kept; rerun the command to resume"
    ], err
    assert "Aborted at" not in err and "stack trace" not in err
    wait_for(lambda: not alive(child), 10, "the child to end")
    assert not (tmp_path / "out_work" / "sfm" / "features.done").exists()


@needs_proc
def test_a_killed_command_takes_its_child_along(tmp_path):
    """SIGKILL to the command (no handler runs): the child sees its stdin close and ends, so no
    orphan goes on writing the work folder the next run takes over."""
    proc, child = start_and_wait_for_extraction(tmp_path / "out.ply")
    try:
        proc.kill()
        proc.communicate(timeout=30)
        wait_for(lambda: not alive(child), 10, "the orphaned child to end")
    finally:
        proc.kill()
        if alive(child):
            subprocess.run(["kill", "-KILL", str(child)], check=False)
