"""Time filtering + fusion per view at 640x512 with 4 source views (target: < 0.2 s).

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_filter_fusion.py [--threads N] [--repeat R]``.
The depth maps are exact renderings of a tilted plane, so most pixels pass the filter (the
worst case for fusion).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from raymvs_cli.core.runtime import prepare_process

prepare_process()  # before torch loads, as the command line does

import torch  # noqa: E402

from raymvs_cli.config import preset
from raymvs_cli.core.types import View
from raymvs_cli.mvs.filtering import filter_view
from raymvs_cli.mvs.fusion import depth_to_points
from raymvs_cli.synthetic.cameras import look_at as synth_look_at

W, H = 640, 512


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) cam_from_world of a camera at ``center`` looking at ``target`` (y down)."""
    return synth_look_at(center, target, up=np.array([0.0, -1.0, 0.0]))


def plane_depth(K, T, n, c):
    Tw = np.linalg.inv(T)
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ Tw[:3, :3].T
    return ((c - n @ Tw[:3, 3]) / (rays @ n)).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 255.5], [0, 0, 1]])
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    c = n @ [0, 0, 5.0]
    centers = [
        np.array([0.0, 0, 0]),
        *[
            np.array([np.cos(a), np.sin(a), 0]) * 0.5
            for a in np.linspace(0, 2 * np.pi, 4, endpoint=False)
        ],
    ]
    views = [
        View(f"{i}", None, K, look_at(ctr, [0, 0, 5.0]), W, H) for i, ctr in enumerate(centers)
    ]
    maps = {
        i: (plane_depth(K, v.cam_from_world, n, c), np.ones((H, W), np.float32))
        for i, v in enumerate(views)
    }
    image = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    cfg = preset("default")
    times_f, times_u = [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        fv = filter_view(0, views, [1, 2, 3, 4], maps.__getitem__, cfg.filter)
        t1 = time.perf_counter()
        cloud = depth_to_points(fv.depth, fv.mask, image, K, views[0].cam_from_world)
        t2 = time.perf_counter()
        times_f.append(t1 - t0)
        times_u.append(t2 - t1)
    f, u = np.median(times_f), np.median(times_u)
    print(
        f"{W}x{H}, 4 sources, {args.threads} thread(s): filter {f * 1e3:.1f} ms, "
        f"fusion {u * 1e3:.1f} ms, total {(f + u) * 1e3:.1f} ms; kept {fv.kept} px, "
        f"{len(cloud)} points"
    )


if __name__ == "__main__":
    main()
