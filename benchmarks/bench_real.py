"""Real photographs from images alone: registration, points, time, and how clean the cloud is.

Usage::

    python benchmarks/bench_real.py SCENE [SCENE ...] [--weights PATH] [--preset default]
                                    [--hull SCENE_NAME ...] [--hull-grey 20] [--threads 2]
                                    [--out JSON]

SCENE is a folder with ``images/`` (e.g. ``../shared/data/templeSR``). For each scene,
``raymvs_cli.pipeline.reconstruct`` runs from the images (SfM, default weights unless
``--weights``) into ``benchmarks/_data/runs/bench_real/<name>/``; reported: images registered,
views fused, points, wall time per stage and in all, and two renders of the cloud
(``front.png``: the automatic viewpoint of ``raymvs view``; ``camera0.png``: from the first
registered camera) to look at.

Cleanliness, for scenes photographed against a dark background (``--hull NAME``, e.g.
templeSR): the silhouette of every registered view is where its blurred grey image is above
``--hull-grey`` (dilated by 3 px); a fused point is outside the visual hull when it projects onto
the background of at least one (also: two) views. Points in free space next to the object (the
fattened depth edges of the MVSNet family) land there; points on the object do not. No dense
ground truth is needed, but it is a check, not a score: concavities and shadows inside the
silhouettes are invisible to it.

Prints a table and writes JSON (default ``benchmarks/results/bench_real.json``).
"""

from __future__ import annotations

import argparse
import resource
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_depth import (  # helpers shared by the benchmark scripts
    command_line,
    default_out,
    machine_info,
    make_console,
    set_threads,
    write_json,
)
from bench_pipeline import DATA_DIR, pipeline_config


def silhouettes(views, grey: float) -> list[np.ndarray]:
    """Per view (H, W) bool: blurred grey level above ``grey``, dilated by 3 px."""
    import cv2

    from raymvs_cli.io.images import read_image

    out = []
    for v in views:
        g = cv2.cvtColor(read_image(v.image_path), cv2.COLOR_RGB2GRAY)
        fg = (cv2.GaussianBlur(g, (5, 5), 0) > grey).astype(np.uint8)
        out.append(cv2.dilate(fg, np.ones((7, 7), np.uint8)).astype(bool))
    return out


def outside_hull(xyz: np.ndarray, views, sils: list[np.ndarray]) -> np.ndarray:
    """(N,) number of views in which each point projects onto the background."""
    count = np.zeros(len(xyz), dtype=np.int64)
    for v, sil in zip(views, sils, strict=True):
        if sil.shape != (v.height, v.width):
            raise ValueError(f"{v.name}: image {sil.shape[::-1]} but camera {v.width}x{v.height}")
        cam = xyz @ v.cam_from_world[:3, :3].T + v.cam_from_world[:3, 3]
        z = cam[:, 2]
        uv = cam[:, :2] @ v.K[:2, :2].T / np.maximum(z, 1e-12)[:, None] + v.K[:2, 2]
        u, w = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
        inside = (z > 0) & (u >= 0) & (u < v.width) & (w >= 0) & (w < v.height)
        bg = np.zeros(len(xyz), dtype=bool)
        bg[inside] = ~sil[w[inside], u[inside]]
        count += bg
    return count


def render(xyz, rgb, normals, views, out_dir: Path) -> None:
    """``front.png`` (``raymvs view``'s viewpoint from the work folder's cameras) and
    ``camera0.png`` (the first camera's)."""
    from raymvs_cli.commands.view import _cameras
    from raymvs_cli.viz.camera import RenderCamera
    from raymvs_cli.viz.render import render_png

    centres, ups = _cameras(out_dir / "work")
    render_png(out_dir / "front.png", xyz, rgb, normals, cam_centres=centres, cam_ups=ups)
    v = views[0]
    render_png(
        out_dir / "camera0.png",
        xyz,
        rgb,
        normals,
        v.width,
        v.height,
        camera=RenderCamera(v.K, v.cam_from_world, v.width, v.height),
    )


def measure(scene: Path, args: argparse.Namespace, console) -> dict[str, Any]:
    from raymvs_cli.io.ply import read_ply
    from raymvs_cli.io.workdir import load_prepared
    from raymvs_cli.pipeline import Inputs, RunOptions, reconstruct

    out_dir = DATA_DIR / "runs" / "bench_real" / scene.name
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    ply = out_dir / "fused.ply"
    config = pipeline_config(args.preset, args.threads, None, args.set)
    t0 = time.perf_counter()
    summary = reconstruct(
        Inputs(scene / "images"),
        ply,
        out_dir / "work",
        config,
        RunOptions(weights=args.weights, device="cpu"),
    )
    wall = time.perf_counter() - t0
    entry: dict[str, Any] = {
        "scene": str(scene),
        "images": len(summary.registered) + len(summary.unregistered),
        "registered": len(summary.registered),
        "views_fused": summary.views_fused,
        "points": summary.points,
        "seconds": wall,
        "timings": summary.timings,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "renders": [str(out_dir / "front.png"), str(out_dir / "camera0.png")],
    }
    if summary.points:
        cloud = read_ply(ply)
        views = load_prepared(out_dir / "work").views
        render(cloud["xyz"], cloud.get("rgb"), cloud.get("normals"), views, out_dir)
        if scene.name in args.hull:
            n_out = outside_hull(
                cloud["xyz"].astype(np.float64), views, silhouettes(views, args.hull_grey)
            )
            entry["outside_hull_pct"] = {
                "1_view": float(100 * np.mean(n_out >= 1)),
                "2_views": float(100 * np.mean(n_out >= 2)),
            }
    console.print(
        f"{scene.name}: {entry['registered']}/{entry['images']} registered, "
        f"{entry['points']:,} points, {wall:.1f} s"
    )
    return entry


def parse_args() -> argparse.Namespace:
    from raymvs_cli.config import PRESETS

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("scenes", type=Path, nargs="+", help="folders with images/")
    ap.add_argument("--weights", help="weights file (shipped default)")
    ap.add_argument("--preset", default="default", choices=sorted(PRESETS))
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="config setting (repeat)")
    ap.add_argument("--hull", nargs="*", default=[], help="scene names with a dark background")
    ap.add_argument("--hull-grey", type=float, default=20.0, help="silhouette grey level (20)")
    ap.add_argument("--threads", type=int, default=2, help="torch / OpenCV threads (2)")
    ap.add_argument("--out", type=Path, help="JSON output (benchmarks/results/bench_real.json)")
    return ap.parse_args()


def main() -> None:
    from rich.table import Table

    args = parse_args()
    set_threads(args.threads)
    missing = [str(s) for s in args.scenes if not (s / "images").is_dir()]
    if missing:
        raise SystemExit(f"no images/ folder in: {', '.join(missing)}")
    console = make_console()
    results = [measure(s, args, console) for s in args.scenes]
    table = Table(title=f"real photographs from images, preset {args.preset}")
    for col in (
        "scene",
        "registered",
        "fused",
        "points",
        "SfM s",
        "depth s",
        "total s",
        "outside hull (1 / 2 views)",
    ):
        table.add_column(col, justify="left" if col == "scene" else "right")
    for r in results:
        hull = r.get("outside_hull_pct")
        table.add_row(
            Path(r["scene"]).name,
            f"{r['registered']}/{r['images']}",
            str(r["views_fused"]),
            f"{r['points']:,}",
            f"{r['timings'].get('cameras', 0):.1f}",
            f"{r['timings'].get('depth', 0):.1f}",
            f"{r['seconds']:.1f}",
            f"{hull['1_view']:.1f} / {hull['2_views']:.1f} %" if hull else "-",
        )
    console.print(table)
    out = write_json(
        args.out or default_out("bench_real", False),
        {
            "command": command_line(),
            "machine": machine_info(args.threads),
            "weights": args.weights or "shipped default",
            "preset": args.preset,
            "settings": args.set or [],
            "hull_grey": args.hull_grey,
            "results": results,
        },
    )
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
