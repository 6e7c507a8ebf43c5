"""Incremental vs global mapping of the same matched photos per photo count: time, views, cameras.

Usage::

    python benchmarks/bench_sfm_scale.py [--views 100 300 1000] [--size 320x240] [--seed 102]
                                         [--max-features 2048] [--threads 2]
                                         [--first incremental] [--timeout 900] [--out JSON]

Per ``--views`` entry N:

1. The synthetic scene of ``bench_sfm.py`` (``--seed``, DTU-like layout, held-out textures,
   millimetres) rendered at ``--size`` without anti-aliasing and without the GT point cloud
   (the accuracy uses the GT depths), cached under ``benchmarks/_data/scenes/``.
2. In a fresh subprocess (thread pools capped at ``--threads``): ``run_sfm`` with the mapper
   ``--first``, guided matching off, at most ``--max-features`` SIFT features per photo, the
   default pairing (retrieval from 60 photos on), seeded (the mapper on one thread). Its
   stage times (``bench_sfm.StageClock``: extraction, retrieval, matching, mapping) and the
   accuracy of its cameras (``bench_sfm.camera_errors``: rotation error after the best global
   rotation, centre error after the best similarity in % of the rig's size, focal error, GT
   reprojection error).
3. In one more fresh subprocess per other mapper: ``raymvs_cli.sfm.mapping.map_images`` (the
   stage run_sfm runs) on that same database, capped at ``--timeout`` seconds; its time,
   registered views and accuracy.
4. Per mapper the exponent b of ``mapping time = a N^b``, fitted in log-log to the counts
   measured; a table on stdout, JSON to ``--out`` (default
   ``benchmarks/results/bench_sfm_scale.json``).

Times depend on the machine's load; the registered views and the errors do not (seeded).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from bench_depth import (
    command_line,
    default_out,
    machine_info,
    parse_size,
    thread_env,
    write_json,
)
from bench_pipeline import DATA_DIR, cached_scene, synth_config
from bench_sfm import StageClock, camera_errors

MAPPERS = ("incremental", "global")


def sfm_config(args: argparse.Namespace, mapper: str, width: int):
    from raymvs_cli.config import SfMConfig

    return SfMConfig(
        num_threads=args.threads,
        guided_matching=False,
        max_num_features=args.max_features,
        undistort_max_size=width,
        mapper=mapper,
    )


def accuracy(model_dir: Path, scene_dir: Path) -> dict[str, Any]:
    """The headline errors of ``bench_sfm.camera_errors``."""
    e = camera_errors(model_dir, scene_dir)
    if "rotation_error_best_rotation_deg" not in e:
        return {"registered": e["registered"]}
    return {
        "registered": e["registered"],
        "rotation_deg": e["rotation_error_best_rotation_deg"],
        "centre_pct_of_rig": e["centre_error_pct_of_rig"],
        "focal_pct": e["focal_error_pct"],
        "gt_reprojection_px": e["gt_reprojection_px"],
    }


def child_sfm(args: argparse.Namespace) -> dict[str, Any]:
    """Step 2 in this process."""
    from raymvs_cli.sfm.run import run_sfm

    scene, work = Path(args.scene), Path(args.work)
    width = parse_size(args.size)[0]
    clock = StageClock()
    t0 = time.perf_counter()
    result = run_sfm(
        scene / "images", work, sfm_config(args, args.mapper, width), overwrite=True,
        progress=clock,
    )  # fmt: skip
    pairs = work / "sfm" / "match_pairs.txt"
    return {
        "mapper": args.mapper,
        "seconds": {"total": time.perf_counter() - t0, **clock.stages()},
        "views": len(result.registered) + len(result.unregistered),
        "pairs": len(pairs.read_text().splitlines()) if pairs.is_file() else None,
        "pairing": json.loads((work / "sfm" / "matches.done").read_text())["pairing"],
        **accuracy(work / "sfm" / "sparse", scene),
    }


def child_map(args: argparse.Namespace) -> dict[str, Any]:
    """Step 3 in this process: ``args.mapper`` on the database of step 2."""
    from raymvs_cli.sfm.mapping import map_images

    scene, sfm_dir = Path(args.scene), Path(args.work) / "sfm"
    images = sfm_dir / "upright" if (sfm_dir / "upright").is_dir() else scene / "images"
    out = sfm_dir / f"mapped_{args.mapper}"
    names = sorted(p.name for p in (scene / "images").iterdir())
    config = sfm_config(args, args.mapper, parse_size(args.size)[0])
    t0 = time.perf_counter()
    map_images(sfm_dir / "database.db", images, sfm_dir / "bench", config, len(names), out)
    seconds = time.perf_counter() - t0
    return {"mapper": args.mapper, "seconds": {"mapping": seconds}, **accuracy(out, scene)}


def run_child(mode: str, scene: Path, work: Path, mapper: str, args) -> dict[str, Any]:
    """A child step in a fresh subprocess (``--timeout``); its row, or why there is none."""
    cmd = [sys.executable, __file__, *sys.argv[1:], "--child", mode, "--scene", str(scene)]
    cmd += ["--work", str(work), "--mapper", mapper]
    env = {**os.environ, **thread_env(args.threads)}
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
    except subprocess.TimeoutExpired:
        return {"mapper": mapper, "error": f"over {args.timeout} s"}
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        sys.stderr.write(proc.stdout[-2000:] + proc.stderr[-2000:])
        return {"mapper": mapper, "error": f"exit {proc.returncode}"}
    return json.loads(line[len("RESULT ") :])


def growth(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Per mapper the exponent b of mapping seconds = a N^b (least squares in log-log)."""
    out = {}
    for mapper in MAPPERS:
        pts = [
            (r["views"], r["seconds"]["mapping"])
            for r in rows
            if r.get("mapper") == mapper and "seconds" in r
        ]
        if len({n for n, _ in pts}) >= 2:
            n, s = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            out[mapper] = float(np.polyfit(n, s, 1)[0])
    return out


def print_row(r: dict[str, Any]) -> None:
    if "error" in r:
        print(f"{r.get('views', '?'):>5} views [{r['mapper']}]: {r['error']}", flush=True)
        return
    sec = r["seconds"]
    stages = "  ".join(
        f"{k} {sec[k]:.1f}" for k in ("extraction", "matching", "mapping") if k in sec
    )
    rot, centre = r.get("rotation_deg", {}), r.get("centre_pct_of_rig", {})
    rep = r.get("gt_reprojection_px", {})
    print(
        f"{r['views']:>5} views [{r['mapper']}]: registered {r['registered']}, [{stages}] s; "
        f"rotation median/max {rot.get('median', np.nan):.3f}/{rot.get('max', np.nan):.2f} deg, "
        f"centre median/max {centre.get('median', np.nan):.2f}/{centre.get('max', np.nan):.1f} "
        f"% of the rig, focal {r.get('focal_pct', {}).get('median', np.nan):.2f} %, GT "
        f"reprojection median {rep.get('median') or np.nan:.2f} px",
        flush=True,
    )


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--views", type=int, nargs="+", default=[100, 300])
    p.add_argument("--size", default="320x240")
    p.add_argument("--seed", type=int, default=102)
    p.add_argument("--max-features", type=int, default=2048)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--first", choices=MAPPERS, default="incremental", help="run_sfm's mapper")
    p.add_argument("--timeout", type=int, default=900, help="seconds per child step")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--child", choices=("sfm", "map"), help=argparse.SUPPRESS)
    p.add_argument("--scene", help=argparse.SUPPRESS)
    p.add_argument("--work", help=argparse.SUPPRESS)
    p.add_argument("--mapper", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main() -> None:
    args = parse_args()
    if args.child:
        row = (child_sfm if args.child == "sfm" else child_map)(args)
        print("RESULT " + json.dumps(row), flush=True)
        return
    width, height = parse_size(args.size)
    rows = []
    for n in args.views:
        cfg = replace(synth_config(n, width, height, 1, "dtu"), gt_points=False)
        scene = cached_scene(args.seed, cfg)
        work = DATA_DIR / "runs" / f"bench_sfm_scale_{scene.name}"
        if work.exists():
            shutil.rmtree(work)
        first = {"views": n, **run_child("sfm", scene, work, args.first, args)}
        print_row(first)
        rows.append(first)
        for mapper in (m for m in MAPPERS if m != args.first and "error" not in first):
            row = {"views": n, **run_child("map", scene, work, mapper, args)}
            print_row(row)
            rows.append(row)
    exponents = growth(rows)
    print("mapping time ~ N^b: " + ", ".join(f"{m} b = {b:.2f}" for m, b in exponents.items()))
    result = {
        "command": command_line(),
        "machine": machine_info(args.threads),
        "rows": rows,
        "mapping_time_exponent": exponents,
    }
    print(f"wrote {write_json(args.out or default_out('bench_sfm_scale', False), result)}")


if __name__ == "__main__":
    main()
