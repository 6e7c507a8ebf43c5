"""Speed of the synthetic renderer: one scene of N views (default 49 at 640x512, supersample 2).

Usage::

    python benchmarks/bench_synth.py [--views 49] [--size 640x512] [--supersample 2]
                                     [--seeds 0 1 2] [--layout dtu]

Prints a table (per scene: world build, rendering, pairs + GT cloud, wall total, process CPU
time, seconds per view, GT points) and writes it as JSON to
``benchmarks/results/bench_synth.json``. The target is under 60 s per 49-view 640x512 scene on
a 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=49)
    parser.add_argument("--size", default="640x512")
    parser.add_argument("--supersample", type=int, default=2)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--layout", default="dtu")
    parser.add_argument("--no-gt-points", action="store_true")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()

    from raymvs_cli.synthetic.generate import SynthConfig, generate_scene

    width, height = (int(x) for x in args.size.lower().split("x"))
    cfg = SynthConfig(
        views=args.views,
        width=width,
        height=height,
        supersample=args.supersample,
        layout=args.layout,
        gt_points=not args.no_gt_points,
    )
    generate_scene(12345, SynthConfig(views=1, width=32, height=32))  # imports, caches
    rows = []
    for seed in args.seeds:
        t0, c0 = time.perf_counter(), time.process_time()
        scene = generate_scene(seed, cfg)
        total = time.perf_counter() - t0
        cpu = time.process_time() - c0
        tm = scene.meta["timings_s"]
        rows.append(
            {
                "seed": seed,
                "world_s": tm["world"],
                "render_s": tm["render"],
                "pairs_gt_s": tm["pairs_gt"],
                "total_s": round(total, 3),
                "cpu_s": round(cpu, 3),
                "s_per_view": round(total / args.views, 3),
                "gt_points": int(len(scene.gt_points)),
                "objects": len(scene.meta["objects"]),
                "backdrop": scene.meta["backdrop"],
            }
        )
    header = f"{'seed':>5} {'world':>7} {'render':>8} {'pairs+gt':>9} {'total':>8} {'cpu':>8}"
    header += f" {'s/view':>7}"
    header += f" {'gt pts':>9} {'objs':>5}  backdrop"
    print(f"synthetic scene: {args.views} views {width}x{height}, supersample {args.supersample}")
    print(header)
    for r in rows:
        print(
            f"{r['seed']:>5} {r['world_s']:>7.2f} {r['render_s']:>8.2f} {r['pairs_gt_s']:>9.2f} "
            f"{r['total_s']:>8.2f} {r['cpu_s']:>8.2f} {r['s_per_view']:>7.3f} {r['gt_points']:>9} "
            f"{r['objects']:>5}  {r['backdrop']}"
        )
    worst = max(r["total_s"] for r in rows)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"worst total {worst:.1f} s wall (target < 60 s for 49 views at 640x512); cpu = process")
    print(f"CPU time (all threads); 1-min load average at the end: {load:.2f} - other processes")
    print("on the machine inflate the wall times")
    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "bench_synth",
        "config": {
            "views": args.views,
            "size": [width, height],
            "supersample": args.supersample,
            "layout": args.layout,
            "gt_points": not args.no_gt_points,
        },  # fmt: skip
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "rows": rows,
        "worst_total_s": worst,
        "load_average_1min": load,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    path = args.out / "bench_synth.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"written {path}")


if __name__ == "__main__":
    main()
