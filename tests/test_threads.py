"""Thread pools (raymvs_cli/core/threads.py): the OpenMP waiting policy set before torch loads, the
thread count from --threads / OMP_NUM_THREADS."""

import os
import subprocess
import sys

import click
import pytest
import torch
from click.testing import CliRunner

from raymvs_cli.commands._config import threads_option
from raymvs_cli.core.threads import colmap_threads, requested_threads

PROBE = "import os, sys; {first}import raymvs_cli; {prepare}print(os.environ.get('GOMP_SPINCOUNT'))"
PREPARE = "from raymvs_cli.core.runtime import prepare_process; prepare_process(); "


def _spin(env_set: dict[str, str], torch_first: bool = False, prepare: bool = True) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    env.update(env_set)
    code = PROBE.format(
        first="import torch; " if torch_first else "", prepare=PREPARE if prepare else ""
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_importing_raymvs_changes_nothing_in_the_process():
    assert _spin({}, prepare=False) == "None"


def test_the_cli_prepares_the_process_before_torch_loads():
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    code = (
        "import os, sys\n"
        "from raymvs_cli.cli import main\n"
        "try:\n    main(['--version'])\nexcept SystemExit:\n    pass\n"
        "print(os.environ.get('GOMP_SPINCOUNT'), 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-2:] == ["1000", "False"]


def test_prepare_process_shortens_the_idle_spin_unless_the_user_chose():
    assert _spin({}) == "1000"
    assert _spin({"GOMP_SPINCOUNT": "50"}) == "50"  # the user's choice wins
    assert _spin({"OMP_WAIT_POLICY": "ACTIVE"}) == "None"  # a chosen policy is left alone
    assert _spin({}, torch_first=True) == "None"  # too late: the runtime has loaded


def test_requested_threads_come_from_omp_num_threads(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert requested_threads() is None and colmap_threads(-1) == -1
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert requested_threads() == 3 and colmap_threads(-1) == 3
    assert colmap_threads(5) == 5  # an explicit setting wins
    for bad in ("0", "x", ""):
        monkeypatch.setenv("OMP_NUM_THREADS", bad)
        assert requested_threads() is None


def test_threads_option_sets_every_pool(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    seen = {}

    @click.command()
    @threads_option
    def command():
        seen["torch"] = torch.get_num_threads()
        seen["env"] = os.environ.get("OMP_NUM_THREADS")

    before = torch.get_num_threads()
    try:
        result = CliRunner().invoke(command, ["--threads", "1"])
        assert result.exit_code == 0, result.output
        assert seen == {"torch": 1, "env": "1"}
        result = CliRunner().invoke(command, ["--threads", "0"])
        assert result.exit_code == 2 and "--threads" in result.output
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("name", ["reconstruct", "depth", "train"])
def test_commands_take_threads(name):
    from raymvs_cli.cli import cli

    result = CliRunner().invoke(cli, [name, "--help"])
    assert result.exit_code == 0 and "--threads" in result.output
