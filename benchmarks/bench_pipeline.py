"""Time per pipeline stage on a synthetic DTU-like scene, reconstructed from its images alone.

Usage::

    python benchmarks/bench_pipeline.py [--seed 101] [--views 49] [--size 640x512]
                                        [--max-size N] [--preset default] [--mvsnet-scene]
                                        [--threads 2] [--weights PATH] [--out JSON] [--quick]

Steps:

1. Render the scene with ``generate_scene(seed, SynthConfig(views, width, height,
   texture_split="test", scale_range=(1, 1)))`` (DTU-like rig, millimetres) and cache it in the
   MVSNet layout under ``benchmarks/_data/scenes/`` (git-ignored); later runs reuse it.
2. In a fresh subprocess (so its peak RSS is the pipeline's alone): load the network, then
   ``raymvs_cli.pipeline.reconstruct`` from ``images/`` (SfM) - or, with ``--mvsnet-scene``,
   from the scene's GT cameras and ``pair.txt`` - into a freshly emptied work folder under
   ``benchmarks/_data/runs/``, with every thread pool capped at ``--threads``.
3. Report ``RunSummary.timings`` per stage (cameras = SfM or reading the GT cameras, depth,
   filter, fusion), the per-view depth and filtering + fusion times, the total, fused points,
   registered views and the subprocess's peak RSS; print a table, write JSON to ``--out``
   (default ``benchmarks/results/bench_pipeline.json``, ``..._quick.json`` with ``--quick``).

Without shipped weights the network is randomly initialised (said in the output): the stage
times of SfM and depth do not depend on the weights, but filtering keeps few or no pixels, so
the filter / fusion times and the point count are only meaningful with trained weights.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from bench_depth import (  # helpers shared by the benchmark scripts
    apply_defaults,
    command_line,
    default_out,
    load_model,
    machine_info,
    make_console,
    max_rss_mib,
    parse_size,
    quick_help,
    set_threads,
    thread_env,
    write_json,
)

DATA_DIR = Path(__file__).resolve().parent / "_data"
DONE = ".done"
# options whose default differs in --quick smoke mode: name -> (default, quick default)
# (SfM needs 640x512 photos of these scenes; the quick run shrinks the network input instead)
DEFAULTS = {
    "views": (49, 8),
    "size": ("640x512", "640x512"),
    "supersample": (2, 1),
    "max_size": (None, 96),
    "threads": (2, 1),
}


# ---- shared with bench_quality.py -----------------------------------------------------------
def synth_config(views: int, width: int, height: int, supersample: int = 2, layout: str = "dtu"):
    """The DTU-like held-out scene settings: test textures, millimetres (scale 1)."""
    from raymvs_cli.synthetic.generate import SynthConfig

    return SynthConfig(
        views=views,
        width=width,
        height=height,
        layout=layout,
        supersample=supersample,
        texture_split="test",
        scale_range=(1.0, 1.0),
    )


def cached_scene(seed: int, cfg) -> Path:
    """The scene folder (MVSNet layout + ``gt/``) of ``generate_scene(seed, cfg)``, rendered on
    first use under ``benchmarks/_data/scenes/`` (keyed by seed and the whole config)."""
    from raymvs_cli.synthetic.dataset import write_scene
    from raymvs_cli.synthetic.generate import generate_scene

    digest = hashlib.sha1(json.dumps(asdict(cfg), sort_keys=True).encode()).hexdigest()[:8]
    root = DATA_DIR / "scenes" / f"seed{seed}_{cfg.views}v_{cfg.width}x{cfg.height}_{digest}"
    if (root / DONE).is_file():
        return root
    if root.exists():
        shutil.rmtree(root)  # an interrupted render
    scene = generate_scene(seed, cfg)
    write_scene(root, scene, "mvsnet")
    (root / DONE).write_text(json.dumps({"seed": seed, "config": asdict(cfg)}, indent=1) + "\n")
    return root


def held_out_check(seeds: list[int], weights_info: dict) -> None:
    """Exit if a seed is one of the weights' training / validation scenes (recipe metadata)."""
    try:
        from raymvs_cli.synthetic.dataset import seen_scene_seeds
    except ImportError:  # an older revision in an A/B run (ab.py): the B side checks the seed
        return
    seen = seen_scene_seeds(
        weights_info.get("recipe_data") or {}, weights_info.get("extra_training_data", [])
    )
    clash = sorted(set(seeds) & seen)
    if clash:
        raise SystemExit(f"seed(s) {clash} were used to train / validate the weights")


def pipeline_config(
    preset_name: str, threads: int, max_size: int | None, settings: list[str] | None = None
):
    """The preset with COLMAP's threads capped, the optional network size and ``KEY=VALUE``
    settings (as ``reconstruct --set``)."""
    from raymvs_cli.config import preset

    overrides: dict[str, Any] = {"num_threads": threads}
    if max_size is not None:
        overrides["max_size"] = max_size
    return preset(preset_name).with_overrides(**overrides).with_settings(settings or [])


def run_reconstruct(
    scene_dir: Path,
    work: Path,
    config,
    predictor,
    gt_cameras: bool,
    progress,
    reuse: bool = False,
):
    """``reconstruct`` of a cached scene into the emptied ``work`` folder; with ``reuse`` the
    folder's cameras and depth maps are kept and reused where they still match (another filter
    or fusion setting then costs only the filtering and fusion).

    Returns (RunSummary, wall seconds, output PLY path).
    """
    from raymvs_cli.pipeline import Inputs, RunOptions, reconstruct

    out_ply = work / "fused.ply"
    if not reuse and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    out_ply.unlink(missing_ok=True)
    t0 = time.perf_counter()
    inputs = Inputs(mvsnet_scene=scene_dir) if gt_cameras else Inputs(scene_dir / "images")
    options = RunOptions(device="cpu", overwrite=not reuse, predictor=predictor, progress=progress)
    summary = reconstruct(inputs, out_ply, work / "work", config, options)
    return summary, time.perf_counter() - t0, out_ply


def make_predictor(model, config):
    """The predictor ``reconstruct`` builds itself, for an already loaded model: the config's
    coarse-confidence gate and ray stride (``mvs.predictor.predictor_options``), feature cache."""
    from raymvs_cli.mvs.predictor import model_predictor, predictor_options

    return model_predictor(model, **predictor_options(config))


# ---- the measurement (in a subprocess) ------------------------------------------------------
def measure(args: argparse.Namespace, scene_dir: Path) -> dict[str, Any]:
    from raymvs_cli.core.console import RichProgress, setup_logging
    from raymvs_cli.core.errors import RaymvsError

    setup_logging(quiet=True)
    set_threads(args.threads)
    t0 = time.perf_counter()
    model, weights_info = load_model(args.weights)
    load_s = time.perf_counter() - t0
    config = pipeline_config(args.preset, args.threads, args.max_size, args.set)
    mode = "gt-cameras" if args.mvsnet_scene else "sfm"
    work = DATA_DIR / "runs" / "bench_pipeline" / f"{scene_dir.name}_{mode}"
    try:
        with RichProgress() as progress:
            summary, wall, _ = run_reconstruct(
                scene_dir, work, config, make_predictor(model, config), args.mvsnet_scene, progress
            )
    except RaymvsError as exc:
        return {"scene": str(scene_dir), "mode": mode, "weights": weights_info, "error": str(exc)}
    t = summary.timings
    n_depth = summary.depth_computed + summary.depth_cached
    n_filtered = len(summary.points_per_view)
    return {
        "scene": str(scene_dir),
        "work_dir": str(work),
        "mode": mode,
        "weights": weights_info,
        "load_weights_s": load_s,
        "timings_s": t,
        "total_s": wall,
        "depth_s_per_view": t.get("depth", 0.0) / max(summary.depth_computed, 1),
        "filter_fusion_s_per_view": (t.get("filter", 0.0) + t.get("fusion", 0.0))
        / max(n_filtered, 1),
        "views": summary.views,
        "registered": len(summary.registered) if mode == "sfm" else summary.views,
        "unregistered": summary.unregistered,
        "views_with_depth": n_depth,
        "views_fused": summary.views_fused,
        "points": summary.points,
        "rss_peak_mib": max_rss_mib(),
        "summary": json.loads(summary.to_json()),
    }


# ---- driver ---------------------------------------------------------------------------------
def parse_args() -> argparse.Namespace:
    from raymvs_cli.config import PRESETS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=102, help="scene seed (held out from training)")
    ap.add_argument("--views", type=int, help="views of the scene (49)")
    ap.add_argument("--size", help="image size WxH (640x512)")
    ap.add_argument("--supersample", type=int, help="renderer anti-aliasing (2)")
    ap.add_argument("--max-size", type=int, help="network input long side (preset: 1600)")
    ap.add_argument("--preset", default="default", choices=list(PRESETS), help="pipeline preset")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="config setting (repeat)")
    ap.add_argument(
        "--mvsnet-scene", action="store_true", help="use the GT cameras + pair.txt, not SfM"
    )
    ap.add_argument("--threads", type=int, help="torch / OpenCV / COLMAP threads (2)")
    ap.add_argument("--weights", help="weights file (default: the shipped weights)")
    ap.add_argument("--out", type=Path, help="JSON output (default: benchmarks/results/...)")
    ap.add_argument("--quick", action="store_true", help=quick_help(DEFAULTS))
    ap.add_argument("--_child", help=argparse.SUPPRESS)  # scene dir: measure, write JSON
    args = ap.parse_args()
    apply_defaults(args, DEFAULTS)
    return args


def child_command(args: argparse.Namespace, scene_dir: Path, out: Path) -> list[str]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", str(scene_dir)]
    cmd += ["--out", str(out), "--threads", str(args.threads), "--preset", args.preset]
    cmd += ["--views", str(args.views), "--size", args.size]
    cmd += ["--supersample", str(args.supersample)]
    cmd += ["--max-size", str(args.max_size)] if args.max_size is not None else []
    cmd += ["--mvsnet-scene"] if args.mvsnet_scene else []
    cmd += ["--weights", args.weights] if args.weights else []
    return cmd


def main() -> None:
    args = parse_args()
    if args._child:
        write_json(args.out, measure(args, Path(args._child)))
        return

    from rich.table import Table

    set_threads(args.threads)
    console = make_console()
    width, height = parse_size(args.size)
    _, weights_info = load_model(args.weights)
    held_out_check([args.seed], weights_info)
    cfg = synth_config(args.views, width, height, args.supersample)
    t0 = time.perf_counter()
    with console.status(f"scene seed {args.seed}: {args.views} views {width}x{height}"):
        scene_dir = cached_scene(args.seed, cfg)
    scene_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.json"
        env = dict(os.environ, **thread_env(args.threads))
        proc = subprocess.run(child_command(args, scene_dir, out), env=env)
        if proc.returncode != 0:
            raise SystemExit(f"the reconstruction subprocess failed (exit {proc.returncode})")
        run = json.loads(out.read_text())
    result = {
        "benchmark": "bench_pipeline",
        "quick": args.quick,
        "config": {
            "seed": args.seed,
            "synth": asdict(cfg),
            "max_size": args.max_size,
            "preset": args.preset,
            "settings": args.set or [],
            "mvsnet_scene": args.mvsnet_scene,
            "threads": args.threads,
        },
        "scene_render_or_load_s": scene_s,
        "machine": machine_info(args.threads),
        "command": command_line(),
        "run": run,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    path = write_json(args.out or default_out("bench_pipeline", args.quick), result)
    if "error" in run:
        console.print(f"[red]reconstruction failed:[/red] {run['error']}", highlight=False)
        console.print(f"written {path}", highlight=False)
        raise SystemExit(1)

    t = run["timings_s"]
    cams = "cameras (GT)" if args.mvsnet_scene else "cameras (SfM)"
    table = Table(title=f"raymvs pipeline: {scene_dir.name}, {run['mode']}, {args.threads} thr.")
    table.add_column("item", style="bold")
    table.add_column("value", justify="right")
    table.add_row("load weights", f"{run['load_weights_s']:.2f} s")
    table.add_row(cams, f"{t.get('cameras', 0):.1f} s")
    table.add_row("depth", f"{t.get('depth', 0):.1f} s ({run['depth_s_per_view']:.2f} s / view)")
    table.add_row("filter", f"{t.get('filter', 0):.2f} s")
    table.add_row("fusion", f"{t.get('fusion', 0):.2f} s")
    table.add_row("filter + fusion per view", f"{run['filter_fusion_s_per_view']:.3f} s")
    table.add_row("total (reconstruct)", f"{run['total_s']:.1f} s")
    table.add_row("registered / views", f"{run['registered']} / {args.views}")
    table.add_row("views fused", f"{run['views_fused']} / {run['views']}")
    table.add_row("points", f"{run['points']:,}")
    table.add_row("peak RSS", f"{run['rss_peak_mib']:,.0f} MiB")
    console.print(table)
    console.print(f"weights: {run['weights']['description']}", highlight=False)
    if run["weights"]["random_init"]:
        console.print(
            "[yellow]random weights: filter / fusion times and points are not meaningful[/yellow]"
        )
    if args.quick:
        console.print("[yellow]--quick: smoke-test scene, not a measurement[/yellow]")
    console.print(f"written {path}", highlight=False)


if __name__ == "__main__":
    main()
