"""A/B timing: one benchmark script run on a git revision's code and on the working tree's,
alternately, back to back on this machine.

Usage::

    python benchmarks/ab.py REV [--rounds 2] -- bench_depth.py --preset default --sizes 640x512
    python benchmarks/ab.py REV -- bench_pipeline.py --mvsnet-scene --views 12

Steps:

1. Check out REV (any git revision: a commit, ``main``, ``HEAD~3``) into a detached worktree
   under ``benchmarks/_data/ab/`` (git-ignored; reused by later runs).
2. ``--rounds`` times, A then B: run the *working tree's* benchmark script with ``PYTHONPATH``
   set to the side's checkout, so ``import raymvs_cli`` (code and shipped weights) is the side's
   and everything else - the script, its inputs, its options - is the same. Alternating the
   sides spreads the machine's drift over both.
3. Print, per row of the benchmark's output (sizes of ``bench_depth``, the run of
   ``bench_pipeline``), the median over rounds of every stage time on each side and B / A; write
   all runs to ``--out`` (default ``benchmarks/results/ab_<script>.json``).

Only the benchmark scripts of this folder are supported (their JSON has ``rows[*].median_s``
or ``run.timings_s``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

USER_ENV = dict(os.environ)
"""The environment as given, before bench_depth imports this tree's raymvs_cli (whose import sets
``OMP_WAIT_POLICY``): each side's processes start from it, so side A runs as its own code would."""

from bench_depth import command_line, machine_info, make_console, write_json  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
AB_DIR = HERE / "_data" / "ab"


def worktree(rev: str) -> tuple[Path, str]:
    """(checkout folder, full commit hash) of ``rev``, created on first use."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--verify", f"{rev}^{{commit}}"],
            cwd=ROOT,
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except subprocess.CalledProcessError:
        raise SystemExit(f"{rev!r} is not a git revision of {ROOT}") from None
    path = AB_DIR / sha[:12]
    if not (path / "raymvs_cli").is_dir():
        AB_DIR.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "worktree", "prune"], cwd=ROOT, check=True)
        subprocess.run(
            ["git", "worktree", "add", "--detach", "--force", str(path), sha],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
    return path, sha


SITECUSTOMIZE = """# written by benchmarks/ab.py: let PYTHONPATH choose which raymvs_cli is imported
import sys
sys.meta_path[:] = [f for f in sys.meta_path
                    if not getattr(f, "__module__", "").startswith("__editable__")]
"""


def run_side(code_root: Path, script: Path, args: list[str], out: Path) -> dict[str, Any]:
    """One run of ``script args --out out`` importing raymvs_cli from ``code_root``.

    An editable install (``pip install -e``) maps ``raymvs_cli`` to its checkout with an import
    hook that outranks ``PYTHONPATH``; a ``sitecustomize`` on the path (inherited by the
    script's own subprocesses) removes that hook, so ``PYTHONPATH`` decides."""
    site = AB_DIR / "_site"
    site.mkdir(parents=True, exist_ok=True)
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    env = dict(USER_ENV, PYTHONPATH=os.pathsep.join([str(site), str(code_root), str(HERE)]))
    probe = subprocess.run(
        [sys.executable, "-c", "import raymvs_cli; print(raymvs_cli.__file__)"],
        env=env,
        cwd=site,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    if not Path(probe).resolve().is_relative_to(code_root.resolve()):
        raise SystemExit(f"PYTHONPATH={code_root} still imports raymvs_cli from {probe}")
    proc = subprocess.run([sys.executable, str(script), *args, "--out", str(out)], env=env)
    if proc.returncode != 0:
        raise SystemExit(f"{script.name} on {code_root} failed (exit status {proc.returncode})")
    return json.loads(out.read_text())


def stage_times(result: dict[str, Any]) -> list[tuple[str, dict[str, float]]]:
    """(row label, {stage: seconds}) of one benchmark output."""
    if "rows" in result:
        return [
            ("x".join(map(str, r["size"])), r["median_s"])
            for r in result["rows"]
            if "median_s" in r
        ]
    run = result.get("run", result)  # bench_pipeline: {"run": {"timings_s": ...}}
    if "timings_s" in run:
        times = dict(run["timings_s"])
        times["total"] = run.get("total_s", sum(times.values()))
        times["depth per view"] = run.get("depth_s_per_view", float("nan"))
        return [(Path(run.get("scene", "run")).name, times)]
    raise SystemExit("the benchmark's JSON has neither rows[*].median_s nor (run.)timings_s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rev", help="git revision of side A (B is the working tree)")
    ap.add_argument("--rounds", type=int, default=2, help="A/B alternations (2)")
    ap.add_argument("--out", type=Path, help="JSON output (default benchmarks/results/ab_*.json)")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    ap.epilog = "then -- SCRIPT [its options]"
    args = ap.parse_args(argv[:cut])
    bench = argv[cut + 1 :]
    if not bench:
        ap.error("give the benchmark after --, e.g. -- bench_depth.py --preset default")
    script = HERE / bench[0]
    if not script.is_file() or script.name == Path(__file__).name:
        ap.error(f"{bench[0]}: not a benchmark script of {HERE}")
    a_root, sha = worktree(args.rev)
    sides = {"A": a_root, "B": ROOT}
    runs: dict[str, list[dict[str, Any]]] = {"A": [], "B": []}
    for i in range(args.rounds):
        for side, root in sides.items():
            print(f"--- round {i + 1}/{args.rounds}, side {side} ({root})", flush=True)
            out = AB_DIR / f"{script.stem}_{side}_{i}.json"
            runs[side].append(run_side(root, script, bench[1:], out))

    from rich.table import Table

    console = make_console()
    table = Table(title=f"A = {args.rev} ({sha[:10]}), B = working tree: {script.name}")
    for col in ("row", "stage", "A s", "B s", "B / A"):
        table.add_column(col, justify="right")
    summary = []
    labels = [label for label, _ in stage_times(runs["A"][0])]
    for r, label in enumerate(labels):
        a_stages = [stage_times(x)[r][1] for x in runs["A"]]
        b_stages = [stage_times(x)[r][1] for x in runs["B"]]
        for stage in a_stages[0]:
            a = float(np.median([s[stage] for s in a_stages]))
            b = float(np.median([s.get(stage, np.nan) for s in b_stages]))
            ratio = b / a if a > 0 else float("nan")
            table.add_row(label, stage, f"{a:.3f}", f"{b:.3f}", f"{ratio:.2f}")
            summary.append({"row": label, "stage": stage, "a_s": a, "b_s": b, "b_over_a": ratio})
        for stage in b_stages[0].keys() - a_stages[0].keys():
            b = float(np.median([s[stage] for s in b_stages]))
            table.add_row(label, stage, "-", f"{b:.3f}", "-")
    console.print(table)
    console.print(f"median over {args.rounds} round(s), sides alternated", highlight=False)
    path = write_json(
        args.out or HERE / "results" / f"ab_{script.stem}.json",
        {
            "benchmark": "ab",
            "rev": args.rev,
            "sha": sha,
            "script": script.name,
            "script_args": bench[1:],
            "rounds": args.rounds,
            "summary": summary,
            "runs": runs,
            "machine": machine_info(0),
            "command": command_line(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        },
    )
    console.print(f"written {path}", highlight=False)


if __name__ == "__main__":
    main()
