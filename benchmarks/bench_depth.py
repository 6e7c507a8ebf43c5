"""Depth inference speed and memory per reference view on the CPU, split by network stage.

Usage::

    python benchmarks/bench_depth.py [--sizes 640x512,1600x1200] [--views 5] [--repeat 3]
                                     [--threads 2] [--bf16] [--ray-chunk 1024]
                                     [--weights PATH] [--out JSON] [--quick]
                                     [--preset default [--set KEY=VALUE] [--scene DIR]
                                      [--refs 0,16,32]] [--competitor N]

For each image size a fresh subprocess of this script builds a RayMVSNet (the shipped weights,
or a randomly initialised one when they do not exist yet: speed does not depend on the
weights), renders ``--views`` photos of a random-texture tilted plane at depth 500-900 (mm)
seen by a small-baseline rig (reference + sources on a 60 mm circle, all looking at the plane
centre), runs one warm-up pass and then ``--repeat`` timed passes of
``models.sparse_rays.predict_full_image`` (every pixel, no gate), split by stage:

1. ``extract_features``: the feature net;
2. ``coarse_stage``: cost volume, UNet3D, soft-argmax depth;
3. ``ray_stage`` over chunks of ``--ray-chunk`` rays plus the assembly of the maps: the ray stage.

With ``--preset`` the timed call is what ``reconstruct`` runs per view instead:
``inference.predict_depth`` with the preset's ``mvs.predictor.predictor_options`` (coarse-confidence
gate, ray stride, NCC refinement), split into features / coarse / ray / ncc / other (the
assembly and the gate's bookkeeping), with a fresh feature cache per pass (a reconstruction
reuses each image's features about ``views`` times: its features share is the most it can cost).
``--scene DIR`` (an MVSNet-layout scene, e.g. a ``bench_quality`` render) takes the photos,
cameras and depth range of its reference views ``--refs`` and their best ``--views - 1``
sources from ``pair.txt``, resized to each ``--sizes`` entry, instead of the plane (the gate and
the NCC's acceptance depend on what the photos show).

``--competitor N`` runs N CPU-bound processes beside the measurement, from before the warm-up to
the end: a user running other work during a reconstruction. ``--competitor-kind loop`` (default)
is a single-threaded busy loop, ``torch`` another torch program with its own default thread
pool. ``--threads 0`` leaves the thread pools as raymvs sets them itself.

Reported per size: parameter count, median seconds per reference view and per stage, peak RSS
of the subprocess (``ru_maxrss``, so sizes do not pollute each other).
``--bf16`` times under bfloat16 autocast and also reports the depth difference to an fp32 pass,
in units of the coarse depth interval. The table goes to stdout, the numbers to ``--out``
(default ``benchmarks/results/bench_depth.json``, ``bench_depth_quick.json`` with ``--quick``).

The small helpers at the end of the file (machine info, model loading, JSON output) are shared
by the other benchmark scripts of this folder.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from raymvs_cli.core.runtime import prepare_process

prepare_process()  # before torch loads, as the command line does (every script imports this one)

from raymvs_cli.io.jsonable import jsonable
from raymvs_cli.synthetic.cameras import look_at as synth_look_at  # noqa: E402

RESULTS_DIR = Path(__file__).resolve().parent / "results"
DEPTH_RANGE = (500.0, 900.0)  # mm, DTU-like
PLANE_DEPTH = 700.0  # mm, depth of the plane centre seen by the reference camera
BASELINE = 60.0  # mm, radius of the circle of source cameras around the reference
# options whose default differs in --quick smoke mode: name -> (default, quick default)
DEFAULTS = {
    "sizes": ("640x512,1600x1200", "128x96"),
    "views": (5, 3),
    "repeat": (3, 2),
    "threads": (2, 1),
}


# ---- the synthetic input: cameras and random-texture photos of a plane ----------------------
def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) cam_from_world of a camera at ``center`` looking at ``target`` (y down)."""
    return synth_look_at(center, target, up=np.array([0.0, -1.0, 0.0]))


def random_texture(size: int, rng: np.random.Generator) -> np.ndarray:
    """(size, size, 3) uint8 multi-scale noise (blobs from 1 to ~30 texels)."""
    import cv2

    acc = np.zeros((size, size, 3), np.float32)
    for sigma, weight in ((0.0, 0.5), (2.0, 1.0), (8.0, 1.0), (30.0, 1.0)):
        noise = rng.standard_normal((size, size, 3)).astype(np.float32)
        if sigma > 0:
            noise = cv2.GaussianBlur(noise, (0, 0), sigma)
        acc += weight * noise / max(float(noise.std()), 1e-6)
    acc = (acc - acc.mean()) / acc.std()
    return np.clip(128 + 45 * acc, 0, 255).astype(np.uint8)


def plane_rig(
    width: int, height: int, views: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Photos of a tilted random-texture plane from a small-baseline rig.

    Returns:
        images (V, H, W, 3) uint8, K (V, 3, 3), cam_from_world (V, 4, 4) (float32 arrays);
        view 0 is the reference at the origin, the sources sit on a ``BASELINE`` circle.
    """
    import cv2

    rng = np.random.default_rng(seed)
    f = 1.8 * width  # DTU: fx = 2892 px at 1600 px width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.0, PLANE_DEPTH])
    angles = np.linspace(0, 2 * np.pi, max(views - 1, 1), endpoint=False)
    centers = [np.zeros(3)] + [
        BASELINE * np.array([np.cos(a), np.sin(a), 0.0]) for a in angles[: views - 1]
    ]
    Ts = [look_at(c, target) for c in centers]
    # plane through the target, tilted 25 degrees about x and 10 about y: depth ~ 600-800
    normal = np.array([np.sin(np.radians(10)), -np.sin(np.radians(25)), -1.0])
    normal /= np.linalg.norm(normal)
    e1 = np.cross([0.0, 1.0, 0.0], normal)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    extent = 2.5 * PLANE_DEPTH * (width / 2) / f + 2 * BASELINE  # mm the texture must cover
    tex_size = int(min(2048, max(256, 2 * width)))
    tex = random_texture(tex_size, rng)
    s = extent / tex_size  # mm per texel
    A = np.array([[s, 0, -extent / 2], [0, s, -extent / 2], [0, 0, 1.0]])  # texel -> (u, v)
    images = []
    for T in Ts:
        R, t = T[:3, :3], T[:3, 3]
        H = K @ np.stack([R @ e1, R @ e2, R @ target + t], 1) @ A  # texel -> pixel
        images.append(
            cv2.warpPerspective(
                tex, H, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
            )
        )
    Ks = np.repeat(K[None], views, 0)
    return np.stack(images), Ks.astype(np.float32), np.stack(Ts).astype(np.float32)


# ---- one size, in its own process ------------------------------------------------------------
DEVICE = {"type": "cpu"}  # the child's --device: timings wait for a GPU's queued work


def now() -> float:
    """perf_counter after the device's queued work (``torch.cuda.synchronize`` on a GPU)."""
    if DEVICE["type"] == "cuda":
        import torch

        torch.cuda.synchronize()
    return time.perf_counter()


def timed(spent: dict[str, float], stage: str, fn):
    """``fn`` wrapped to add the seconds of each call to ``spent[stage]``."""

    def run(*args, **kwargs):
        t = now()
        try:
            return fn(*args, **kwargs)
        finally:
            spent[stage] += now() - t

    return run


def staged_forward(model, images, K, cam_from_world, depth_min, depth_max, ray_chunk: int):
    """``predict_full_image`` for all pixels (no gate, stride 1), timed by stage: the model's
    ``extract_features`` and ``coarse_stage`` calls are timed where they run, the ray stage is
    the rest (its chunks and the assembly of the maps).

    Args: as ``RayMVSNet.forward`` (images (B, V, 3, H, W), K (B, V, 3, 3), cam_from_world
    (B, V, 4, 4), depth_min / depth_max (B,)).
    Returns: (depth (B, H, W), {"features", "coarse", "ray"} seconds).
    """
    from raymvs_cli.mvs.sparse_rays import predict_full_image

    spent = {"features": 0.0, "coarse": 0.0}
    model.extract_features = timed(spent, "features", model.extract_features)
    model.coarse_stage = timed(spent, "coarse", model.coarse_stage)
    try:
        t0 = now()
        maps = predict_full_image(
            model, images, K, cam_from_world, depth_min, depth_max, ray_chunk=ray_chunk
        )
        total = now() - t0
    finally:
        del model.extract_features, model.coarse_stage  # back to the class's methods
    return maps["depth"], {**spent, "ray": total - sum(spent.values())}


def gpu_peak_mib() -> float | None:
    """Peak GPU memory allocated by torch in this process, MiB (None without CUDA)."""
    import torch

    if not torch.cuda.is_available():
        return None
    return torch.cuda.max_memory_allocated() / 2**20


def max_rss_mib() -> float:
    """Peak resident set size of this process so far, MiB (Linux: ru_maxrss is in KiB)."""
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / 1024 if sys.platform != "darwin" else kib / 2**20


def measure_size(
    width: int,
    height: int,
    views: int,
    repeat: int,
    threads: int,
    weights: str | None,
    bf16: bool,
    ray_chunk: int,
    device: str = "cpu",
) -> dict[str, Any]:
    """All numbers of one size (run in a fresh process; see the module docstring)."""
    import torch

    from raymvs_cli.models.cost_volume import hypothesis_interval
    from raymvs_cli.mvs.sparse_rays import predict_full_image

    set_threads(threads)
    DEVICE["type"] = torch.device(device).type
    model, weights_info = load_model(weights, device)
    params = sum(p.numel() for p in model.parameters())
    imgs, K, T = plane_rig(width, height, views)
    images = torch.from_numpy(imgs.transpose(0, 3, 1, 2).astype(np.float32) / 255.0)[None]
    images = images.to(device)
    K, T = torch.from_numpy(K)[None].to(device), torch.from_numpy(T)[None].to(device)
    dmin = torch.tensor([DEPTH_RANGE[0]], device=device)
    dmax = torch.tensor([DEPTH_RANGE[1]], device=device)
    rss_setup = max_rss_mib()

    def autocast():
        return torch.autocast(DEVICE["type"], dtype=torch.bfloat16, enabled=bf16)

    with torch.inference_mode():
        t0 = now()
        with autocast():
            predict_full_image(model, images, K, T, dmin, dmax, ray_chunk=ray_chunk)
        warmup = now() - t0
        runs, depth = [], None
        for _ in range(repeat):
            with autocast():
                depth, stages = staged_forward(model, images, K, T, dmin, dmax, ray_chunk)
            runs.append({**stages, "total": sum(stages.values())})
        rss_peak = max_rss_mib()
        bf16_diff = None
        if bf16:
            fp32, _ = staged_forward(model, images, K, T, dmin, dmax, ray_chunk)
            cfg = model.config
            interval = hypothesis_interval(fp32, dmin, dmax, cfg.num_depth, cfg.depth_spacing)
            rel = ((depth.float() - fp32).abs() / interval).flatten()
            bf16_diff = {
                "max_intervals": float(rel.max()),
                "p99_intervals": float(torch.quantile(rel, 0.99)),
                "mean_intervals": float(rel.mean()),
                "interval_mm": float(interval.flatten()[0]),
            }
    median = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    return {
        "size": [width, height],
        "views": views,
        "torch_threads": torch.get_num_threads(),
        "params": int(params),
        "weights": weights_info,
        "warmup_s": warmup,
        "runs_s": runs,
        "median_s": median,
        "rss_after_setup_mib": rss_setup,
        "rss_peak_mib": rss_peak,
        "gpu_peak_mib": gpu_peak_mib(),
        "device": device,
        "bf16_vs_fp32": bf16_diff,
    }


# ---- the default preset's per-view call (--preset) -------------------------------------------
COMPETITORS = {
    "loop": "while True: pass",
    # another torch program with its default thread pool (one thread per core) and OpenMP's
    # default idle spin: small matrix products and elementwise work, as a training run would do
    "torch": (
        "import torch\na = torch.randn(256, 256)\nwhile True:\n    b = torch.relu(a @ a) + 1"
    ),
}
"""What ``--competitor-kind`` runs beside the measurement."""


@contextlib.contextmanager
def competitors(n: int, kind: str = "loop"):
    """``n`` CPU-bound processes (:data:`COMPETITORS`) for the duration of the block."""
    # a program of the user's: OpenMP's defaults, not the settings raymvs makes for itself
    drop = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_NUM_THREADS")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", COMPETITORS[kind]], stdin=subprocess.DEVNULL, env=env
        )
        for _ in range(n)
    ]
    if n:
        time.sleep(3.0)  # let them start (torch takes a second or two to import)
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def scene_inputs(scene_dir: Path, ref: int, views: int, width: int, height: int):
    """Reference ``ref`` of an MVSNet-layout scene and its best ``views - 1`` sources (pair.txt),
    photos resized to width x height: (images (V, H, W, 3) uint8, K (V, 3, 3),
    cam_from_world (V, 4, 4), (depth_min, depth_max))."""
    from raymvs_cli.io.scene import load_mvsnet_scene
    from raymvs_cli.mvs.depth import load_image

    scene = load_mvsnet_scene(scene_dir)
    if not 0 <= ref < len(scene.views):
        raise SystemExit(f"--refs: view {ref} not in {scene_dir} ({len(scene.views)} views)")
    chosen = [scene.views[i] for i in [ref, *(j for j, _ in scene.pairs[ref][: views - 1])]]
    images = np.stack([load_image(v, width, height) for v in chosen])
    small = [v.resized(width, height) for v in chosen]
    K = np.stack([v.K for v in small]).astype(np.float32)
    T = np.stack([v.cam_from_world for v in small]).astype(np.float32)
    return images, K, T, (float(chosen[0].depth_min), float(chosen[0].depth_max))


def staged_predict(model, images, K, cam_from_world, depth_min, depth_max, options):
    """``inference.predict_depth`` with ``options``, timed by stage (the model's
    ``extract_features`` / ``coarse_stage`` / ``ray_stage`` and ``inference.ncc_refine`` where
    they run; "other" is the rest). Returns (result maps, seconds per stage)."""
    import raymvs_cli.mvs.inference as inference

    spent = {"features": 0.0, "coarse": 0.0, "ray": 0.0, "ncc": 0.0}
    model.extract_features = timed(spent, "features", model.extract_features)
    model.coarse_stage = timed(spent, "coarse", model.coarse_stage)
    model.ray_stage = timed(spent, "ray", model.ray_stage)
    ncc = inference.ncc_refine
    inference.ncc_refine = timed(spent, "ncc", ncc)
    try:
        t0 = now()
        out = inference.predict_depth(
            model, images, K, cam_from_world, depth_min, depth_max, **options
        )
        total = now() - t0
    finally:
        del model.extract_features, model.coarse_stage, model.ray_stage
        inference.ncc_refine = ncc
    return out, {**spent, "other": total - sum(spent.values())}


def measure_preset(args: argparse.Namespace, width: int, height: int) -> dict[str, Any]:
    """The preset's per-view call at one size (fresh process; see the module docstring)."""
    import torch

    from raymvs_cli.config import preset
    from raymvs_cli.mvs.predictor import predictor_options

    if args.threads > 0:
        set_threads(args.threads)
    DEVICE["type"] = torch.device(args.device).type
    model, weights_info = load_model(args.weights, args.device)
    # the model reconstruct's predictor runs (mvs.predictor.model_predictor): batch norms folded,
    # where the revision under test has that (an older one in an A/B run does not)
    import raymvs_cli.mvs.inference as inference

    if hasattr(inference, "fold_batch_norms"):
        model = inference.fold_batch_norms(model)
    config = preset(args.preset).with_settings(args.set or [])
    options = predictor_options(config)
    if args.scene:
        refs = [int(r) for r in args.refs.split(",")]
        inputs = [scene_inputs(args.scene, r, args.views, width, height) for r in refs]
    else:
        refs = [0]
        imgs, K, T = plane_rig(width, height, args.views)
        inputs = [(imgs, K, T, DEPTH_RANGE)]
    rss_setup = max_rss_mib()
    runs, accepted = [], []
    with competitors(args.competitor, args.competitor_kind), torch.inference_mode():
        t0 = now()
        imgs, K, T, (lo, hi) = inputs[0]
        inference_out = staged_predict(model, imgs, K, T, lo, hi, options)  # warm-up
        warmup = now() - t0
        for _ in range(args.repeat):
            for imgs, K, T, (lo, hi) in inputs:
                out, stages = staged_predict(model, imgs, K, T, lo, hi, options)
                runs.append({**stages, "total": sum(stages.values())})
                if "ncc_refined" in out:
                    accepted.append(float(out["ncc_refined"].mean()))
        del inference_out
    median = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    return {
        "size": [width, height],
        "views": args.views,
        "preset": args.preset,
        "settings": args.set or [],
        "options": options,
        "scene": str(args.scene) if args.scene else None,
        "refs": refs,
        "competitor": args.competitor,
        "competitor_kind": args.competitor_kind,
        "torch_threads": torch.get_num_threads(),
        "params": int(sum(p.numel() for p in model.parameters())),
        "weights": weights_info,
        "warmup_s": warmup,
        "runs_s": runs,
        "median_s": median,
        "ncc_accepted_share": float(np.mean(accepted)) if accepted else None,
        "rss_after_setup_mib": rss_setup,
        "rss_peak_mib": max_rss_mib(),
        "gpu_peak_mib": gpu_peak_mib(),
        "device": args.device,
        "bf16_vs_fp32": None,
    }


# ---- driver ----------------------------------------------------------------------------------
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", help="comma-separated WxH sizes (640x512,1600x1200)")
    ap.add_argument("--views", type=int, help="reference + sources (5)")
    ap.add_argument("--repeat", type=int, help="timed passes after one warm-up (3)")
    ap.add_argument("--threads", type=int, help="torch CPU threads (2)")
    ap.add_argument("--bf16", action="store_true", help="bfloat16 autocast (+ diff to fp32)")
    ap.add_argument("--ray-chunk", type=int, default=1024, help="rays per ray-stage chunk (1024)")
    ap.add_argument("--weights", help="weights file (default: the shipped weights)")
    ap.add_argument("--out", type=Path, help="JSON output (default: benchmarks/results/...)")
    ap.add_argument("--quick", action="store_true", help=quick_help(DEFAULTS))
    ap.add_argument("--preset", help="time the preset's predict_depth call (e.g. default)")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="with --preset (repeat)")
    ap.add_argument("--scene", type=Path, help="with --preset: MVSNet-layout scene folder")
    ap.add_argument("--refs", default="0,16,32", help="with --scene: reference views (0,16,32)")
    ap.add_argument("--competitor", type=int, default=0, help="CPU-bound processes beside it")
    ap.add_argument(
        "--competitor-kind", choices=list(COMPETITORS), default="loop", help="what they run"
    )
    ap.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    ap.add_argument("--_child", help=argparse.SUPPRESS)  # WxH: measure one size, write JSON
    args = ap.parse_args(argv)
    apply_defaults(args, DEFAULTS)
    if args.views < 2:
        ap.error("--views must be >= 2 (a reference and at least one source)")
    if (args.set or args.scene) and not args.preset:
        ap.error("--set and --scene go with --preset")
    if args.preset and args.bf16:
        ap.error("--bf16 times the network stages alone (without --preset)")
    return args


def run_child(args: argparse.Namespace, size: str) -> dict[str, Any]:
    """Measure one size in a fresh subprocess of this script."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "size.json"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", size, "--out", str(out)]
        cmd += ["--views", str(args.views), "--repeat", str(args.repeat)]
        cmd += ["--threads", str(args.threads), "--ray-chunk", str(args.ray_chunk)]
        cmd += ["--bf16"] if args.bf16 else []
        cmd += ["--weights", args.weights] if args.weights else []
        cmd += ["--competitor", str(args.competitor), "--competitor-kind", args.competitor_kind]
        cmd += ["--device", args.device]
        if args.preset:
            cmd += ["--preset", args.preset, "--refs", args.refs]
            cmd += [f"--set={kv}" for kv in args.set or []]
            cmd += ["--scene", str(args.scene)] if args.scene else []
        env = dict(os.environ, **(thread_env(args.threads) if args.threads > 0 else {}))
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            tail = "\n".join(proc.stderr.strip().splitlines()[-15:])
            return {"size": size, "error": f"exit status {proc.returncode}: {tail}"}
        return json.loads(out.read_text())


def main() -> None:
    args = parse_args()
    if args._child:
        w, h = parse_size(args._child)
        if args.preset:
            result = measure_preset(args, w, h)
        else:
            result = measure_size(
                w,
                h,
                args.views,
                args.repeat,
                args.threads,
                args.weights,
                args.bf16,
                args.ray_chunk,
                args.device,
            )
        args.out.write_text(json.dumps(jsonable(result)))
        return

    from rich.table import Table

    if args.threads > 0:
        set_threads(args.threads)
    console = make_console()
    sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    for s in sizes:
        parse_size(s)  # fail before any work
    rows = []
    for s in sizes:
        with console.status(f"{s}: {args.views} views, {args.repeat} timed passes"):
            rows.append(run_child(args, s))
    ok = [r for r in rows if "error" not in r]
    weights_info = ok[0]["weights"] if ok else {}

    threads = f"{args.threads} thread(s)" if args.threads > 0 else "raymvs's own threads"
    title = (
        f"RayMVSNet depth per reference view: {args.views} views, {args.device}, {threads}"
        + (", bf16 autocast" if args.bf16 else ", fp32")
        + (f", preset {args.preset} (predict_depth)" if args.preset else "")
        + (
            f", {args.competitor} competing {args.competitor_kind} process(es)"
            if args.competitor
            else ""
        )
    )
    table = Table(title=title)
    stages = (
        ("features", "coarse", "ray", "ncc", "other")
        if args.preset
        else ("features", "coarse", "ray")
    )
    for col in ("size", "params", "s / view", *stages, "peak RSS"):
        table.add_column(col, justify="right")
    if args.bf16:
        table.add_column("bf16 max diff", justify="right")
    for r in rows:
        if "error" in r:
            console.print(f"[red]{r['size']}: failed[/red]\n{r['error']}")
            continue
        m = r["median_s"]
        cells = [
            "x".join(map(str, r["size"])),
            f"{r['params']:,}",
            f"{m['total']:.2f} s",
            *(f"{m[k]:.2f} s ({100 * m[k] / m['total']:.0f}%)" for k in stages),
            f"{r['rss_peak_mib']:,.0f} MiB",
        ]
        if args.bf16:
            cells.append(f"{r['bf16_vs_fp32']['max_intervals']:.3g} int.")
        table.add_row(*cells)
    console.print(table)
    console.print(
        f"median of {args.repeat} passes after a warm-up; each size in a fresh process; "
        f"ray chunk {args.ray_chunk}; weights: {weights_info.get('description', '?')}",
        highlight=False,
    )
    if args.quick:
        console.print("[yellow]--quick: smoke-test sizes, not a measurement[/yellow]")

    result = {
        "benchmark": "bench_depth",
        "quick": args.quick,
        "config": {
            "sizes": sizes,
            "views": args.views,
            "repeat": args.repeat,
            "threads": args.threads,
            "bf16": args.bf16,
            "ray_chunk": args.ray_chunk,
            "preset": args.preset,
            "settings": args.set or [],
            "scene": str(args.scene) if args.scene else None,
            "refs": args.refs if args.scene else None,
            "competitor": args.competitor,
            "competitor_kind": args.competitor_kind,
            "device": args.device,
            "depth_range_mm": list(DEPTH_RANGE),
            "baseline_mm": BASELINE,
        },
        "weights": weights_info,
        "machine": machine_info(args.threads),
        "command": command_line(),
        "rows": rows,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    path = write_json(args.out or default_out("bench_depth", args.quick), result)
    console.print(f"written {path}", highlight=False)
    if len(ok) < len(rows):
        raise SystemExit(1)


# ---- helpers shared by the benchmark scripts -------------------------------------------------
def parse_size(text: str) -> tuple[int, int]:
    """``"640x512"`` -> (640, 512)."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"size must look like 640x512, got {text!r}") from None
    if w < 16 or h < 16:
        raise SystemExit(f"size must be at least 16x16, got {text!r}")
    return w, h


def apply_defaults(args: argparse.Namespace, defaults: dict[str, tuple[Any, Any]]) -> None:
    """Fill the options left unset (None) with their normal or ``--quick`` default."""
    for name, (normal, quick) in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, quick if args.quick else normal)


def quick_help(defaults: dict[str, tuple[Any, Any]]) -> str:
    """``--help`` text of ``--quick``: the defaults it changes."""

    def show(v: Any) -> str:
        return " ".join(map(str, v)) if isinstance(v, list) else str(v)

    changed = ", ".join(f"--{k.replace('_', '-')} {show(q)}" for k, (_, q) in defaults.items())
    return f"smoke mode (seconds, not a measurement): defaults {changed}"


def thread_env(threads: int) -> dict[str, str]:
    """Environment that caps the OpenMP / MKL / OpenBLAS pools of a subprocess."""
    n = str(threads)
    return {"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n}


def set_threads(threads: int) -> None:
    """Cap torch's and OpenCV's thread pools in this process."""
    import cv2
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


def load_model(weights: str | None, device: str = "cpu"):
    """(RayMVSNet in eval mode, info dict).

    ``weights=None``: the shipped default weights, or - when that file does not exist yet - a
    randomly initialised network (seed 0), said so in ``info["description"]``. An explicit path
    that cannot be loaded is an error.
    """
    import torch

    from raymvs_cli.models.raymvsnet import RayMVSNet
    from raymvs_cli.weights import DEFAULT_WEIGHTS, load_weights

    if weights is None and not DEFAULT_WEIGHTS.is_file():
        torch.manual_seed(0)
        model = RayMVSNet().to(device).eval()
        info = {
            "path": None,
            "random_init": True,
            "description": f"RANDOM INIT (no shipped weights at {DEFAULT_WEIGHTS})",
            "meta": {},
        }
        return model, info
    model, meta = load_weights(weights, device)
    keep = ("path", "train_seed", "val_seed", "steps", "torch", "recipe")
    info = {
        "path": str(meta.get("path", weights)),
        "random_init": False,
        "description": str(meta.get("path", weights)),
        "meta": {k: meta[k] for k in keep if k in meta},
        "recipe_data": dict(meta.get("recipe_config", {}).get("data", {})),
        "extra_training_data": list(meta.get("extra_training_data", [])),
    }
    return model, info


def make_console():
    """A rich console on stdout, 140 columns wide when not a terminal (tables stay unwrapped)."""
    from rich.console import Console

    return Console(width=None if sys.stdout.isatty() else 140)


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (platform.processor() elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(threads: int) -> dict[str, Any]:
    """CPU model, cores, versions, threads and the load at the time of the run."""
    import torch

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        usable = os.cpu_count()
    return {
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "threads": threads,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def command_line() -> str:
    """The exact command line of this run (interpreter included)."""
    return shlex.join(getattr(sys, "orig_argv", [sys.executable, *sys.argv]))


def default_out(script: str, quick: bool) -> Path:
    """``benchmarks/results/<script>.json`` (``<script>_quick.json`` for smoke runs)."""
    return RESULTS_DIR / f"{script}{'_quick' if quick else ''}.json"


def write_json(path: Path, result: dict) -> Path:
    """Write ``result`` as indented JSON (parents created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(result), indent=2) + "\n")
    return path


if __name__ == "__main__":
    main()
