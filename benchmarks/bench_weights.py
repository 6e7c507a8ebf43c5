"""Compare weights files on whole-image depth: held-out synthetic scenes and real photographs.

Usage::

    python benchmarks/bench_weights.py [--weights A.pt B.pt ...] [--seeds 102 103] [--views 10]
                                       [--ref-views 3] [--depth-views 5]
                                       [--real ../shared/data/templeSR ...] [--real-refs 4]
                                       [--ray-strides 1 2] [--photo]
                                       [--spacing trained|depth|inverse] [--planes N]
                                       [--threads 2] [--out JSON]

For each weights file (default: the shipped weights) and each ray stride (default 1: every pixel
refined; 3: the default preset's), with the coarse planes' ``--spacing`` (default as trained), at
the full image size (``predict_depth``; with ``--photo`` also the NCC-refined depth,
``DepthConfig``'s default refinement, as the "photo" row):

(a) held-out synthetic scenes (``bench_quality``'s scenes: test textures, millimetres): coarse,
    final and SDF depth against the exact GT depth, pixel-weighted over ``--ref-views`` reference
    views per scene, each with its best ``--depth-views - 1`` GT sources;
(b) ``--real`` MVSNet scenes without dense GT (``images/ cams/ pair.txt sparse/points3D.ply
    sparse/visibility.npy``, e.g. ``../shared/data/*``): the depth at the pixels of the sparse SIFT
    points each reference view sees, against the points' depth in that view; relative errors
    (scale-free), the share under 0.5 % and under 1 % (the geometric filter's default threshold).
    Sources are the scene's pair.txt, pruned as ``reconstruct`` does (``prune_sources``).

Prints one table per part and writes JSON (default ``benchmarks/results/bench_weights.json``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_depth import (  # helpers shared by the benchmark scripts
    command_line,
    default_out,
    load_model,
    machine_info,
    make_console,
    set_threads,
    write_json,
)
from bench_pipeline import cached_scene, held_out_check, synth_config
from bench_quality import DEPTH_KEYS, depth_keys, evaluate_depth


def read_sparse(scene_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) sparse points and (views, P) visibility of an MVSNet scene's ``sparse/``."""
    import open3d as o3d

    xyz = np.asarray(o3d.io.read_point_cloud(str(scene_dir / "sparse" / "points3D.ply")).points)
    return xyz, np.load(scene_dir / "sparse" / "visibility.npy")


def sparse_points_in_view(xyz: np.ndarray, seen: np.ndarray, view) -> tuple[np.ndarray, np.ndarray]:
    """(uv (P, 2) pixels, z (P,) depths) of the sparse points ``xyz[seen]`` in ``view``."""
    X = xyz[seen]
    T = view.cam_from_world
    Xc = X @ T[:3, :3].T + T[:3, 3]
    uv = Xc @ view.K.T
    return uv[:, :2] / uv[:, 2:], Xc[:, 2]


def evaluate_real(
    model,
    scene_dir: Path,
    refs: int,
    views: int,
    ray_stride: int = 1,
    ncc: dict[str, Any] | None = None,
    depth_spacing: str | None = None,
    use_photo: bool = True,
    num_depth: int | None = None,
) -> list[dict[str, Any]]:
    """Per reference view: relative depth error at the view's sparse points."""
    from raymvs_cli.config import ViewSelectionConfig
    from raymvs_cli.io.scene import load_mvsnet_scene
    from raymvs_cli.mvs.depth import load_image
    from raymvs_cli.mvs.inference import predict_depth
    from raymvs_cli.mvs.view_selection import prune_sources

    scene = load_mvsnet_scene(scene_dir)
    n = len(scene.views)
    cut = ViewSelectionConfig().min_relative_score
    xyz, visibility = read_sparse(scene_dir)
    out = []
    for ref in sorted({int(round(x)) for x in np.linspace(0, n - 1, min(refs, n))}):
        src = [j for j, _ in prune_sources(scene.pairs.get(ref, []), views - 1, cut)]
        ids = [ref, *src]
        v = scene.views[ref]
        imgs = np.stack([load_image(scene.views[i], v.width, v.height) for i in ids])
        K = np.stack([scene.views[i].K for i in ids])
        T = np.stack([scene.views[i].cam_from_world for i in ids])
        t0 = time.perf_counter()
        maps = predict_depth(
            model,
            imgs,
            K,
            T,
            v.depth_min,
            v.depth_max,
            ray_stride=ray_stride,
            ncc=ncc,
            depth_spacing=depth_spacing,
            use_photo=use_photo,
            num_depth=num_depth,
        )
        seconds = time.perf_counter() - t0
        uv, z = sparse_points_in_view(xyz, visibility[ref], v)
        u, w = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        inside = (u >= 0) & (u < v.width) & (w >= 0) & (w < v.height) & (z > 0)
        rel = {}
        for name, key in depth_keys(maps).items():
            d = maps[key][w[inside], u[inside]].astype(np.float64)
            rel[name] = np.abs(d - z[inside]) / z[inside]
        out.append(
            {"scene": scene_dir.name, "ref": ref, "sources": src, "seconds": seconds, "rel": rel}
        )
    return out


def merge_real(per_view: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    res = {}
    for name in per_view[0]["rel"] if per_view else DEPTH_KEYS:
        r = np.concatenate([v["rel"][name] for v in per_view]) if per_view else np.zeros(0)
        res[name] = {
            "points": int(r.size),
            "median_rel_pct": float(np.median(r) * 100) if r.size else float("nan"),
            "pct_lt_0.5pct": float((r < 0.005).mean() * 100) if r.size else float("nan"),
            "pct_lt_1pct": float((r < 0.01).mean() * 100) if r.size else float("nan"),
        }
    return res


def run_label(r: dict[str, Any]) -> str:
    return f"{Path(r['weights']['description']).name} /{r['ray_stride']}"


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--weights", nargs="+", default=[None], help="weights files (shipped)")
    ap.add_argument("--seeds", type=int, nargs="*", default=[102, 103], help="synthetic seeds")
    ap.add_argument("--views", type=int, default=10, help="views per synthetic scene (10)")
    ap.add_argument("--ref-views", type=int, default=3, help="reference views per scene (3)")
    ap.add_argument("--depth-views", type=int, default=5, help="reference + sources (5)")
    ap.add_argument("--real", type=Path, nargs="*", default=[], help="real MVSNet scenes")
    ap.add_argument("--real-refs", type=int, default=4, help="reference views per real scene")
    ap.add_argument("--ray-strides", type=int, nargs="+", default=[1], help="ray strides (1)")
    ap.add_argument(
        "--spacing",
        choices=("trained", "depth", "inverse"),
        default="trained",
        help="spacing of the coarse depth planes (trained: as the weights were trained)",
    )
    ap.add_argument(
        "--planes", type=int, default=0, help="coarse depth planes (0: as the weights were trained)"
    )
    ap.add_argument("--photo", action="store_true", help="also the NCC-refined depth ('photo')")
    ap.add_argument("--threads", type=int, default=2, help="torch / OpenCV threads (2)")
    ap.add_argument("--out", type=Path, help="JSON output (benchmarks/results/bench_weights.json)")
    return ap.parse_args()


def main() -> None:
    from rich.table import Table

    args = parse_args()
    set_threads(args.threads)
    console = make_console()
    missing = [p for p in args.real if not (p / "sparse" / "visibility.npy").is_file()]
    if missing:
        raise SystemExit(f"not a scene with sparse/visibility.npy: {', '.join(map(str, missing))}")
    results = []
    from raymvs_cli.config import DepthConfig
    from raymvs_cli.evaluation.metrics import merge_depth_metrics

    photo = DepthConfig().ncc_options() if args.photo else None
    photo = photo.to_dict() if photo else None
    use_photo = DepthConfig().photo_search  # the network as the pipeline runs it
    spacing = None if args.spacing == "trained" else args.spacing
    planes = args.planes or None
    keys = {**DEPTH_KEYS, "photo": "depth"} if photo else DEPTH_KEYS

    runs = [(w, s) for w in args.weights for s in args.ray_strides]
    for weights, stride in runs:
        model, info = load_model(weights)
        held_out_check(args.seeds, info)
        synth = []
        for seed in args.seeds:
            scene_dir = cached_scene(seed, synth_config(args.views, 640, 512))
            synth += evaluate_depth(
                model,
                scene_dir,
                args.ref_views,
                args.depth_views,
                None,
                stride,
                photo,
                spacing,
                use_photo,
                planes,
            )
        real = {
            str(p): evaluate_real(
                model,
                p,
                args.real_refs,
                args.depth_views,
                stride,
                photo,
                spacing,
                use_photo,
                planes,
            )
            for p in args.real
        }
        results.append(
            {
                "weights": info,
                "ray_stride": stride,
                "num_depth": model.planes(planes),
                "ncc": photo,
                "use_photo": use_photo,
                "depth_spacing": spacing or model.config.depth_spacing,
                "synthetic": {
                    k: merge_depth_metrics([v["metrics"][k] for v in synth]) for k in keys
                }
                if synth
                else {},
                "synthetic_views": [
                    {k: v[k] for k in ("scene", "ref", "sources", "seconds")} for v in synth
                ],
                "real": {p: merge_real(r) for p, r in real.items()},
                "real_views": {
                    p: [{k: v[k] for k in ("ref", "sources", "seconds")} for v in r]
                    for p, r in real.items()
                },
            }
        )
        console.print(f"done: {info['description']}, ray stride {stride}")

    if args.seeds:
        t = Table(title=f"held-out synthetic scenes {args.seeds}, {args.views} views, 640x512")
        for c in (
            "weights / stride",
            "depth",
            "median (mm)",
            "<1 mm",
            "<2 mm",
            "<4 mm",
            "<1 int",
            "<2 int",
        ):
            t.add_column(c)
        for r in results:
            for k in keys:
                m = r["synthetic"][k]
                t.add_row(
                    run_label(r),
                    k,
                    f"{m['median_ae']:.2f}",
                    *(f"{m[x]:.1f} %" for x in ("pct_lt_1", "pct_lt_2", "pct_lt_4")),
                    *(f"{m[x]:.1f} %" for x in ("pct_lt_1int", "pct_lt_2int")),
                )
        console.print(t)
    for p in args.real:
        t = Table(title=f"{p}: depth at the sparse SIFT points ({args.real_refs} reference views)")
        for c in (
            "weights / stride",
            "depth",
            "points",
            "median rel. error",
            "< 0.5 %",
            "< 1 %",
        ):
            t.add_column(c)
        for r in results:
            for k in keys:
                m = r["real"][str(p)][k]
                t.add_row(
                    run_label(r),
                    k,
                    str(m["points"]),
                    f"{m['median_rel_pct']:.2f} %",
                    f"{m['pct_lt_0.5pct']:.1f} %",
                    f"{m['pct_lt_1pct']:.1f} %",
                )
        console.print(t)
    out = write_json(
        args.out or default_out("bench_weights", False),
        {
            "benchmark": "bench_weights",
            "command": command_line(),
            "machine": machine_info(args.threads),
            "config": {k: v for k, v in vars(args).items() if k != "out"},
            "results": results,
        },
    )
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
