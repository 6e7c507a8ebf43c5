"""``--executor ray`` on this machine: 1 vs 2 local Ray workers, and Ray's start-up overhead.

Run: ``python benchmarks/bench_ray.py [--max-size 320] [--out benchmarks/results/bench_ray.json]``
(needs the extra: ``pip install 'raymvs[ray]'``).

The scene is the bundled example (``examples/tabletop``, 12 photos). A first local run makes the
cameras (SfM, cached); each timed run then starts from a copy of that work folder without its
depth maps, so it times what the executors differ in: the depth and filter tasks of the 12 views
(and fusion on the driver). Timed runs:

- ``local``: the local executor (torch on all cores, its default);
- ``local 1t``: the same with one torch thread (what each Ray worker below has: its cloud is
  the one to compare theirs with);
- ``ray x1``: a Ray instance with 1 CPU (``ray.init(num_cpus=1)``): one worker, 1 torch thread;
- ``ray x2``: a Ray instance with 2 CPUs: two workers, 1 torch thread each.

Reported: ``ray.init`` seconds (start-up of the local instance), the seconds until that many
model-holding workers are ready (a process each, torch imported, weights loaded; measured
apart, then the workers are stopped), the run's "depth + filtering" seconds (its own workers
started, all tasks done), the speed-up of 2 workers over 1, and each cloud's largest point
difference to the ``local 1t`` cloud. The machine's other load shows in the figures:
note it with them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from raymvs_cli.core.runtime import prepare_process

prepare_process()  # before torch loads, as the command line does

import torch  # noqa: E402

from raymvs_cli.config import preset
from raymvs_cli.io.ply import read_ply
from raymvs_cli.pipeline import Inputs, RunOptions, reconstruct

REPO = Path(__file__).resolve().parent.parent
PHOTOS = REPO / "examples" / "tabletop" / "images"


def _copy_without_depth(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("depth", "masks", "report.png"))
    return dst


def _workers_ready(ray, count: int, config) -> float:
    """Seconds until ``count`` model-holding workers (the shipped weights) are ready."""
    import functools

    from raymvs_cli.mvs.distributed import ViewWorker
    from raymvs_cli.mvs.predictor import default_predictor, predictor_options

    make = functools.partial(default_predictor, None, **predictor_options(config))
    t = time.perf_counter()
    actors = [
        ray.remote(ViewWorker).options(num_cpus=1).remote(make, "cpu", 1) for _ in range(count)
    ]
    ray.get([a.__ray_ready__.remote() for a in actors])
    seconds = time.perf_counter() - t
    for a in actors:
        ray.kill(a)
    while ray.available_resources().get("CPU", 0) < count:  # their CPUs back before the run
        time.sleep(0.05)
    return seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-size", type=int, default=320)
    ap.add_argument("--out", type=Path, help="also write the figures as JSON here")
    args = ap.parse_args()
    import ray

    config = preset("default").with_overrides(max_size=args.max_size)
    root = Path(tempfile.mkdtemp(prefix="raymvs-bench-ray-"))
    try:
        t0 = time.perf_counter()
        reconstruct(PHOTOS, root / "prep.ply", root / "prep_work", config, device="cpu")
        print(f"prep (SfM + a local run): {time.perf_counter() - t0:.1f} s")
        rows = {}
        threads = torch.get_num_threads()
        runs = (("local", None, threads), ("local 1t", None, 1), ("ray x1", 1, 1), ("ray x2", 2, 1))
        for name, cpus, n_threads in runs:
            work = _copy_without_depth(root / "prep_work", root / f"{name.replace(' ', '_')}_w")
            out = work.with_suffix(".ply")
            init = ready = None
            torch.set_num_threads(n_threads)
            if cpus is not None:
                t = time.perf_counter()
                ray.init(
                    num_cpus=cpus,
                    include_dashboard=False,
                    logging_level="WARNING",
                    log_to_driver=False,
                )
                init = time.perf_counter() - t
                ready = _workers_ready(ray, cpus, config)
            try:
                t = time.perf_counter()
                summary = reconstruct(
                    Inputs(images=PHOTOS),
                    out,
                    work,
                    config,
                    RunOptions(device="cpu", executor="local" if cpus is None else "ray"),
                )
                wall = time.perf_counter() - t
            finally:
                torch.set_num_threads(threads)
                if cpus is not None:
                    ray.shutdown()
            tm = summary.timings
            per_view = (
                tm["depth + filtering"]
                if cpus is not None
                else tm.get("depth", 0) + tm.get("filter", 0) + tm.get("load weights", 0)
            )
            rows[name] = {
                "torch_threads": n_threads,
                "ray_init_s": None if init is None else round(init, 2),
                "workers_ready_s": None if ready is None else round(ready, 2),
                "depth_and_filtering_s": round(per_view, 2),
                "run_s": round(wall, 2),
                "points": summary.points,
                "depth_computed": summary.depth_computed,
                "ply": str(out),
            }
        ref = read_ply(Path(rows["local 1t"]["ply"]))["xyz"]
        for row in rows.values():
            xyz = read_ply(Path(row["ply"]))["xyz"]
            same = len(xyz) == len(ref)
            row["max_point_diff"] = float(np.abs(xyz - ref).max()) if same and len(ref) else None
            del row["ply"]
        print(
            f"{'run':9s} {'threads':>7s} {'ray.init s':>10s} {'workers s':>9s} "
            f"{'depth+filter s':>14s} {'run s':>6s} {'points':>8s} {'max |dxyz| vs local 1t':>23s}"
        )
        for name, r in rows.items():
            init = "-" if r["ray_init_s"] is None else f"{r['ray_init_s']:.1f}"
            ready = "-" if r["workers_ready_s"] is None else f"{r['workers_ready_s']:.1f}"
            diff = "n/a" if r["max_point_diff"] is None else f"{r['max_point_diff']:.2e}"
            print(
                f"{name:9s} {r['torch_threads']:7d} {init:>10s} {ready:>9s} "
                f"{r['depth_and_filtering_s']:14.1f} {r['run_s']:6.1f} {r['points']:8,d} "
                f"{diff:>23s}"
            )
        one, two = rows["ray x1"], rows["ray x2"]
        speedup = one["depth_and_filtering_s"] / two["depth_and_filtering_s"]
        overhead = one["depth_and_filtering_s"] - rows["local 1t"]["depth_and_filtering_s"]
        print(
            f"2 workers vs 1: {speedup:.2f}x. Ray start-up: ray.init {one['ray_init_s']:.1f} s "
            f"(1 CPU) / {two['ray_init_s']:.1f} s (2 CPUs), workers ready "
            f"{one['workers_ready_s']:.1f} s (1) / {two['workers_ready_s']:.1f} s (2); 1 worker "
            f"vs local with 1 thread (weights load included): {overhead:+.1f} s. "
            f"{os.cpu_count()} cores"
        )
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(
                json.dumps({"max_size": args.max_size, "runs": rows, "speedup": speedup}, indent=1)
                + "\n"
            )
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
