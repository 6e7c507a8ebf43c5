"""How precise can the ray stage be? RayMVSNet's ray stage from oracle sampling centres.

Usage::

    python benchmarks/bench_ceiling.py [--weights A.pt ...] [--seeds 102 103 104 105]
                                       [--views 10] [--ref-views 3] [--depth-views 5]
                                       [--rays 20000] [--spacing inverse] [--threads 2]
                                       [--out JSON]

On held-out synthetic scenes (``bench_quality``'s settings: test textures, millimetres,
640x512) and for ``--ref-views`` reference views per scene (each with its best
``--depth-views - 1`` GT sources), the coarse stage runs on the whole image, then the ray stage
on ``--rays`` random pixels with GT depth, with its K samples centred on:

- ``coarse``: the coarse depth (what inference does);
- ``oracle_1``: the GT depth + uniform noise in +-1 coarse interval;
- ``oracle_0.5``: the GT depth + uniform noise in +-0.5 interval;
- ``oracle_0``: the GT depth itself.

For each, the error of the ray stage's depth (``l``) and of the SDF zero crossing against the GT,
beside the error of the centre it started from: the share within 1 / 2 / 4 mm, within 0.25 / 0.5
/ 1 interval, and the median in mm and intervals. The oracle rows separate "the coarse stage is
too poor" from "the ray stage cannot resolve sub-interval depth": if the ray stage from a centre
within +-1 interval does not get well under an interval, more coarse accuracy will not help it.
Intervals are the coarse planes' local spacing (``--spacing``, default the inference spacing).
Writes JSON (default ``benchmarks/results/bench_ceiling.json``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_depth import (
    command_line,
    load_model,
    machine_info,
    make_console,
    set_threads,
    write_json,
)
from bench_pipeline import cached_scene, held_out_check, synth_config

MODES = {"coarse": None, "oracle_1": 1.0, "oracle_0.5": 0.5, "oracle_0": 0.0}
MM = (1.0, 2.0, 4.0)
INTERVALS = (0.25, 0.5, 1.0)


def view_rays(
    model, scene_dir: Path, ref_views: int, views: int, rays: int, spacing: str, seed: int
):
    """Per reference view: {mode: {"centre", "final", "sdf": |error| mm, "interval": mm}}."""
    import torch

    from raymvs_cli.io.pfm import read_pfm
    from raymvs_cli.io.scene import load_mvsnet_scene
    from raymvs_cli.models.cost_volume import hypothesis_interval
    from raymvs_cli.models.raymvsnet import RayViews
    from raymvs_cli.mvs.depth import load_image
    from raymvs_cli.mvs.feature_cache import extract_per_view

    scene = load_mvsnet_scene(scene_dir)
    n = len(scene.views)
    refs = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(ref_views, n))})
    out = []
    for ref in refs:
        ids = [ref, *(j for j, _ in scene.pairs.get(ref, [])[: views - 1])]
        v = scene.views[ref]
        imgs = np.stack([load_image(scene.views[i], v.width, v.height) for i in ids])
        images = torch.from_numpy(imgs.transpose(0, 3, 1, 2).astype(np.float32) / 255.0)[None]
        K = torch.tensor(np.stack([scene.views[i].K for i in ids]), dtype=torch.float32)[None]
        T = torch.tensor(
            np.stack([scene.views[i].cam_from_world for i in ids]), dtype=torch.float32
        )[None]
        dmin = torch.tensor([float(v.depth_min)])
        dmax = torch.tensor([float(v.depth_max)])
        gt = torch.from_numpy(read_pfm(scene.gt_depth_paths[ref]).astype(np.float32))
        H, W = gt.shape
        g = torch.Generator().manual_seed(seed * 1000 + ref)
        valid = ((gt > dmin) & (gt < dmax)).reshape(-1).nonzero().squeeze(1)
        pick = valid[torch.randperm(len(valid), generator=g)[:rays]]
        uv = torch.stack([pick % W, pick // W], -1).float()[None]
        gt_r = gt.reshape(-1)[pick][None]
        interval = hypothesis_interval(gt_r, dmin, dmax, model.config.num_depth, spacing)
        noise = torch.rand(gt_r.shape, generator=g) * 2 - 1
        per_mode = {}
        with torch.inference_mode():
            feats = extract_per_view(model, model.pad_images(images))
            coarse = model.coarse_stage(feats["quarter"], K, T, dmin, dmax, spacing)
            for mode, amp in MODES.items():
                centre = None if amp is None else gt_r + amp * noise * interval
                views = RayViews(feats["full"], K, T, dmin, dmax, feats.get("grey"))
                res = model.ray_stage(views, coarse, uv, center=centre, depth_spacing=spacing)
                start = res["coarse_depth"] if centre is None else centre
                per_mode[mode] = {
                    "centre": (start - gt_r).abs()[0].numpy(),
                    "final": (res["depth"] - gt_r).abs()[0].numpy(),
                    "sdf": (res["depth_sdf"] - gt_r).abs()[0].numpy(),
                    "interval": interval[0].numpy(),
                }
        out.append({"scene": scene_dir.name, "ref": ref, "modes": per_mode})
    return out


def summarise(err: np.ndarray, interval: np.ndarray) -> dict[str, float]:
    rel = err / interval
    res = {f"pct_lt_{t:g}mm": float(100 * np.mean(err < t)) for t in MM}
    res.update({f"pct_lt_{t:g}int": float(100 * np.mean(rel < t)) for t in INTERVALS})
    res.update(median_mm=float(np.median(err)), median_int=float(np.median(rel)), n=int(err.size))
    return res


def main() -> None:
    from rich.table import Table

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", nargs="+", default=[None], help="weights files (shipped)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[102, 103, 104, 105])
    ap.add_argument("--views", type=int, default=10, help="views per scene (10)")
    ap.add_argument("--ref-views", type=int, default=3, help="reference views per scene (3)")
    ap.add_argument("--depth-views", type=int, default=5, help="ref + sources (5)")
    ap.add_argument("--rays", type=int, default=20000, help="rays per reference view (20000)")
    ap.add_argument("--spacing", choices=("depth", "inverse"), default="inverse")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_ceiling.json"))
    args = ap.parse_args()
    set_threads(args.threads)
    console = make_console()
    results = []
    for weights in args.weights:
        model, info = load_model(weights)
        held_out_check(args.seeds, info)
        t0 = time.perf_counter()
        per_view: list[dict[str, Any]] = []
        for seed in args.seeds:
            scene_dir = cached_scene(seed, synth_config(args.views, 640, 512))
            per_view += view_rays(
                model, scene_dir, args.ref_views, args.depth_views, args.rays, args.spacing, seed
            )
        table = Table(title=f"ray stage from oracle centres: {info.get('description', weights)}")
        for c in ("centre", "depth", "< 1 mm", "< 2 mm", "< 0.25 int", "< 0.5 int", "< 1 int",
                  "median mm", "median int"):  # fmt: skip
            table.add_column(c, justify="right")
        summary: dict[str, Any] = {}
        for mode in MODES:
            interval = np.concatenate([v["modes"][mode]["interval"] for v in per_view])
            summary[mode] = {}
            for key in ("centre", "final", "sdf"):
                err = np.concatenate([v["modes"][mode][key] for v in per_view])
                s = summary[mode][key] = summarise(err, interval)
                table.add_row(
                    mode if key == "centre" else "",
                    key,
                    f"{s['pct_lt_1mm']:.1f}",
                    f"{s['pct_lt_2mm']:.1f}",
                    f"{s['pct_lt_0.25int']:.1f}",
                    f"{s['pct_lt_0.5int']:.1f}",
                    f"{s['pct_lt_1int']:.1f}",
                    f"{s['median_mm']:.2f}",
                    f"{s['median_int']:.3f}",
                )
        console.print(table)
        interval = np.concatenate([v["modes"]["coarse"]["interval"] for v in per_view])
        console.print(f"median coarse interval at the GT depth: {np.median(interval):.2f} mm")
        results.append(
            {"weights": info, "summary": summary, "seconds": time.perf_counter() - t0,
             "median_interval_mm": float(np.median(interval))}
        )  # fmt: skip
    write_json(
        args.out,
        {"command": command_line(), "machine": machine_info(args.threads), "args": vars(args)
         | {"out": str(args.out)}, "results": results},
    )  # fmt: skip
    console.print(f"written {args.out}")


if __name__ == "__main__":
    main()
