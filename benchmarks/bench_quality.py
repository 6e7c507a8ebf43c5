"""Depth and fused-cloud quality on held-out synthetic DTU-like scenes (millimetres, 640x512).

Usage::

    python benchmarks/bench_quality.py [--seeds 102 103 104] [--views 20] [--ref-views 4]
                                       [--depth-views 5] [--max-size N] [--preset default]
                                       [--threads 2] [--weights PATH] [--cameras both|gt]
                                       [--ray-stride N] [--conf-thresholds T ...]
                                       [--no-icp] [--reuse] [--out JSON] [--quick]

Scenes: ``generate_scene(seed, SynthConfig(views, 640, 512, texture_split="test",
scale_range=(1, 1)))`` - seeds the weights never saw (checked against the weights' recipe
metadata), photo textures held out from training, cached under ``benchmarks/_data/scenes/``.

(a) Depth: on ``--ref-views`` reference views per scene (spread over the rig), each with its
    best ``--depth-views - 1`` GT sources (``pair.txt``),
    ``raymvs_cli.mvs.inference.predict_depth``; the coarse depth (upsampled 1/4 map), the final
    ray-field depth (``l``) and the SDF zero crossing are scored with
    ``raymvs_cli.evaluation.metrics.depth_metrics`` against the exact GT depth: thresholds
    1, 2, 4 mm and 1, 2 coarse depth intervals; pixel-weighted over all views.
(b) Fused cloud: ``raymvs_cli.pipeline.reconstruct`` twice per scene, with the GT cameras
    (``mvsnet_scene=``) and from the images alone (SfM). The SfM cameras (``work/views.json``)
    are aligned to the GT cameras by a Umeyama similarity on the camera centres
    (``raymvs_cli.evaluation.align``), refined by scaled ICP of the SfM cloud against the GT
    points (``raymvs_cli.evaluation.icp``; ``--no-icp``: the centres' similarity alone), and the
    SfM cloud is mapped into GT coordinates. The centres' similarity leaves a global rotation
    that SfM errors shared by every camera cause (a principal point held at the image centre
    tilts them all alike); ICP takes it out, so the SfM row scores the shape, not the frame.
    Both alignments are scored (the SfM row and "SfM, centres"; the alignment is post-hoc, one
    reconstruction gives both), with the ICP correction per scene; the same ICP run on the
    GT-cameras cloud (reported, never applied) shows how far ICP moves a cloud already in the
    right frame. Both clouds are scored against the scene's GT points inside its bbox, DTU-style
    (``evaluate_cloud``: downsample 0.2 mm, max_dist 20 mm, thresholds 1, 2, 4 mm): accuracy,
    completeness, overall (mm), and the SfM / GT-cameras ratio of accuracy, completeness and
    overall.
    A second score, "objects", follows DTU's protocol more closely: its completeness counts the
    GT points above the table only (DTU's ground-plane mask; the table top is the plane z = 0
    of a synthetic scene, and points within ``TABLE_MARGIN`` GT voxels of it are dropped), its
    accuracy is the same. A generated table is often textureless (about a quarter of a scene's
    GT points lie on it), which no photo-consistency can reconstruct; DTU does not score it.
    "table" scores the completeness of those other GT points (the table top) alone, so the two
    regions' completeness can be compared.
    Target: SfM no more than 25 % worse, i.e. both ratios <= 1.25. ``--cameras gt`` runs the
    GT-cameras reconstruction only (half the time; enough to compare weights or filters).
    ``--conf-thresholds`` filters and fuses the same depth maps again at other confidence
    thresholds (seconds each: the depth maps are reused) and scores each cloud the same way.

Prints the tables, writes everything as JSON to ``--out`` (default
``benchmarks/results/bench_quality.json``, ``..._quick.json`` with ``--quick``). Without shipped
weights a random network is used and said so: the numbers are then meaningless (smoke test).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
from bench_depth import (  # helpers shared by the benchmark scripts
    apply_defaults,
    command_line,
    default_out,
    load_model,
    machine_info,
    make_console,
    parse_size,
    quick_help,
    set_threads,
    write_json,
)
from bench_pipeline import (
    DATA_DIR,
    cached_scene,
    held_out_check,
    make_predictor,
    pipeline_config,
    run_reconstruct,
    synth_config,
)

ABS_THRESHOLDS = (1.0, 2.0, 4.0)  # mm, depth maps and clouds
CLOUD = {"thresholds": ABS_THRESHOLDS, "max_dist": 20.0, "downsample": 0.2}  # DTU, mm
RATIO_TARGET = 1.25
TABLE_MARGIN = 4.0  # "objects" score: GT points higher than this many GT voxels above the table
MODES = ("gt_cameras", "sfm")  # the two reconstructions of part (b)
DEPTH_KEYS = {"coarse": "coarse_depth", "final": "depth", "sdf": "depth_sdf"}


def depth_keys(maps: dict[str, Any]) -> dict[str, str]:
    """Metric name -> map key of ``predict_depth``'s output: DEPTH_KEYS; with the NCC
    refinement "final" = the network's depth and "photo" = the refined one; with weights that
    have the photo search also "field" = the ray field's depth before its gate."""
    keys = dict(DEPTH_KEYS)
    if "depth_network" in maps:
        keys.update(final="depth_network", photo="depth")
    if "depth_field" in maps:
        keys["field"] = "depth_field"
    return keys


# options whose default differs in --quick smoke mode: name -> (default, quick default)
DEFAULTS = {
    "seeds": ([102, 103, 104], [102]),
    "views": (20, 8),
    "ref_views": (4, 1),
    "depth_views": (5, 3),
    "supersample": (2, 1),
    "max_size": (None, 96),
    "threads": (2, 1),
}


# ---- (a) depth maps --------------------------------------------------------------------------
def resize_nearest(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize with pixel-centre alignment (GT depth to the network size)."""
    h, w = depth.shape
    ys = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    xs = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    return depth[ys[:, None], xs[None, :]]


def coarse_interval(model, gt: np.ndarray, depth_min: float, depth_max: float) -> np.ndarray:
    """(H, W) spacing of the model's coarse depth hypotheses at the GT depth (scene units)."""
    import torch

    from raymvs_cli.models.cost_volume import hypothesis_interval

    cfg = model.config
    iv = hypothesis_interval(
        torch.from_numpy(gt)[None].double(),
        torch.tensor([depth_min], dtype=torch.float64),
        torch.tensor([depth_max], dtype=torch.float64),
        cfg.num_depth,
        cfg.depth_spacing,
    )
    return iv[0].numpy()


def evaluate_depth(
    model,
    scene_dir: Path,
    ref_views: int,
    views: int,
    max_size: int | None,
    ray_stride: int = 1,
    ncc: dict[str, Any] | None = None,
    depth_spacing: str | None = None,
    use_photo: bool = True,
    num_depth: int | None = None,
):
    """Per reference view: depth_metrics of the coarse / final / SDF depth (and of the
    NCC-refined one with ``ncc``, :class:`~raymvs_cli.mvs.ncc_refine.NccOptions` fields), and the
    time (every pixel refined; ``ray_stride`` > 1 as the presets; planes with
    ``depth_spacing``, ``num_depth`` of them; ``use_photo``: the network's photo search, with
    weights that have it)."""
    from raymvs_cli.evaluation.metrics import depth_metrics
    from raymvs_cli.io.pfm import read_pfm
    from raymvs_cli.io.scene import load_mvsnet_scene
    from raymvs_cli.mvs.depth import load_image, network_size
    from raymvs_cli.mvs.inference import predict_depth

    scene = load_mvsnet_scene(scene_dir)
    n = len(scene.views)
    refs = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(ref_views, n))})
    per_view = []
    for ref in refs:
        ids = [ref, *(j for j, _ in scene.pairs.get(ref, [])[: views - 1])]
        v = scene.views[ref]
        w, h = network_size(v.width, v.height, max_size or max(v.width, v.height))
        imgs = np.stack([load_image(scene.views[i], w, h) for i in ids])
        K = np.stack([scene.views[i].resized(w, h).K for i in ids])
        T = np.stack([scene.views[i].cam_from_world for i in ids])
        t0 = time.perf_counter()
        out = predict_depth(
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
        gt = read_pfm(scene.gt_depth_paths[ref]).astype(np.float64)
        if gt.shape != (h, w):
            gt = resize_nearest(gt, w, h)
        iv = coarse_interval(model, gt, v.depth_min, v.depth_max)  # as trained: comparable
        metrics = {
            name: depth_metrics(out[key], gt, interval=iv, abs_thresholds=ABS_THRESHOLDS)
            for name, key in depth_keys(out).items()
        }
        per_view.append(
            {
                "scene": scene_dir.name,
                "ref": ref,
                "sources": ids[1:],
                "size": [w, h],
                "interval_mm": float(np.median(iv[gt > 0])) if (gt > 0).any() else None,
                "seconds": seconds,
                "metrics": metrics,
            }
        )
    return per_view


# ---- (b) fused clouds ------------------------------------------------------------------------
def sfm_to_gt(work_dir: Path, scene_dir: Path) -> tuple[np.ndarray, dict[str, float]]:
    """Similarity gt_from_sfm from the camera centres of the SfM run (views.json) and the GT."""
    from raymvs_cli.evaluation.align import apply_similarity, decompose_similarity, umeyama
    from raymvs_cli.io.scene import load_mvsnet_scene
    from raymvs_cli.io.workdir import load_prepared

    est = {v.name: v.center for v in load_prepared(work_dir).views}
    gt = {v.name: v.center for v in load_mvsnet_scene(scene_dir).views}
    names = sorted(set(est) & set(gt))
    if len(names) < 3:
        raise ValueError(f"only {len(names)} SfM cameras match GT view names, need 3")
    src = np.stack([est[n] for n in names])
    dst = np.stack([gt[n] for n in names])
    T = umeyama(src, dst)
    res = np.linalg.norm(apply_similarity(src, T) - dst, axis=1)
    info = {
        "n_cams": len(names),
        "scale": decompose_similarity(T)[0],
        "centre_rms_mm": float(np.sqrt(np.mean(res**2))),
        "centre_max_mm": float(res.max()),
    }
    return T, info


def evaluate_clouds(
    model,
    scene_dir: Path,
    config,
    modes: tuple[str, ...] = MODES,
    conf_thresholds: tuple[float, ...] = (),
    icp: bool = True,
    reuse: bool = False,
) -> dict[str, Any]:
    """The reconstructions of one scene (``modes``: GT cameras and / or SfM) and their cloud
    scores (see the module docstring). With ``conf_thresholds``, the same depth maps are
    filtered and fused again at each confidence threshold (the depth maps and SfM are reused
    from the work folder): ``entry["by_conf_threshold"]``. With ``icp`` the SfM cloud's
    alignment is refined by ICP (``entry["alignment"]["icp"]``) and the centres' similarity
    alone is scored too (``entry["centres_only"]``); the GT-cameras cloud gets the same ICP as
    a check, not applied (``entry["icp_check"]``). With ``reuse`` the work folders of an
    earlier run keep their cameras and depth maps (filter and fusion run again)."""
    from raymvs_cli.core.errors import RaymvsError
    from raymvs_cli.evaluation.align import apply_similarity
    from raymvs_cli.evaluation.cloud import evaluate_cloud, summarize_distances
    from raymvs_cli.evaluation.icp import align_to_gt
    from raymvs_cli.io.ply import read_ply

    gt_xyz = read_ply(scene_dir / "gt" / "points.ply")["xyz"]
    meta = json.loads((scene_dir / "gt" / "meta.json").read_text())
    bbox = np.asarray(meta["bbox"])
    table_z = TABLE_MARGIN * float(meta["gt_voxel"])  # the table top is z = 0

    def above_table(xyz: np.ndarray) -> np.ndarray:
        return xyz[:, 2] > table_z

    def score(xyz: np.ndarray) -> dict[str, Any]:
        cloud, dist = evaluate_cloud(xyz, gt_xyz, bbox, return_distances=True, **CLOUD)
        # the same distances, completeness over the GT points above the table only
        on_objects = above_table(dist.gt_xyz)
        objects = replace(dist, gt_used=dist.gt_used & on_objects)
        table = replace(dist, gt_used=dist.gt_used & ~on_objects)
        region = {"downsample": CLOUD["downsample"]}
        return {
            "cloud": cloud,
            "cloud_objects": {
                **summarize_distances(objects, CLOUD["thresholds"], CLOUD["max_dist"]),
                **region,
            },
            # the other GT points: the table top, whose completeness the objects score leaves out
            "cloud_table": {
                **summarize_distances(table, CLOUD["thresholds"], CLOUD["max_dist"]),
                **region,
            },
        }

    def cloud_of(summary, ply: Path, T: np.ndarray | None) -> np.ndarray:
        """The fused points, in GT coordinates (``T``: the SfM -> GT similarity, or None)."""
        xyz = read_ply(ply)["xyz"] if summary.points else np.zeros((0, 3), np.float32)
        return xyz if T is None else apply_similarity(xyz, T)

    def refine(xyz: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """``T`` refined by ICP of ``xyz`` (the raw cloud) against the GT points in the bbox."""
        return align_to_gt(xyz, T, gt_xyz, icp=icp, bbox=bbox)

    predictor = make_predictor(model, config)
    out: dict[str, Any] = {"scene": scene_dir.name, "gt_points": len(gt_xyz)}
    for mode in modes:
        gt_cameras = mode == "gt_cameras"
        work = DATA_DIR / "runs" / "bench_quality" / f"{scene_dir.name}_{mode}"
        try:
            summary, wall, ply = run_reconstruct(
                scene_dir, work, config, predictor, gt_cameras, lambda *a: None, reuse
            )
        except RaymvsError as exc:
            out[mode] = {"error": str(exc)}
            continue
        entry: dict[str, Any] = {
            "seconds": wall,
            "registered": len(summary.registered),
            "views_fused": summary.views_fused,
            "points": summary.points,
        }
        T = None  # SfM -> GT similarity
        if not gt_cameras:
            try:
                T_centres, entry["alignment"] = sfm_to_gt(work / "work", scene_dir)
            except ValueError as exc:
                out[mode] = {**entry, "error": f"alignment failed: {exc}"}
                continue
            raw = cloud_of(summary, ply, None)
            T, entry["alignment"]["icp"] = refine(raw, T_centres)
            entry["alignment"]["gt_from_sfm"] = T.tolist()
            entry["alignment"]["gt_from_sfm_centres"] = T_centres.tolist()
            if icp:
                entry["centres_only"] = score(apply_similarity(raw, T_centres))
        elif icp and summary.points:  # ICP's own noise on a cloud already in the GT frame
            entry["icp_check"] = refine(cloud_of(summary, ply, None), np.eye(4))[1]
        entry.update(score(cloud_of(summary, ply, T)))
        for t in conf_thresholds:
            summary, wall, ply = run_reconstruct(
                scene_dir,
                work,
                config.with_overrides(conf_threshold=t),
                predictor,
                gt_cameras,
                progress=lambda *a: None,
                reuse=True,
            )
            entry.setdefault("by_conf_threshold", {})[str(t)] = {
                "seconds": wall,
                "points": summary.points,
                **score(cloud_of(summary, ply, T)),
            }
        out[mode] = entry
    gt_c, sfm_c = (out.get(m, {}).get("cloud") for m in MODES)
    if gt_c and sfm_c:
        out["ratio"] = {k: ratio(sfm_c[k], gt_c[k]) for k in RATIO_KEYS}
        centres_c = out["sfm"].get("centres_only", {}).get("cloud")
        if centres_c:
            out["ratio_centres"] = {k: ratio(centres_c[k], gt_c[k]) for k in RATIO_KEYS}
    return out


RATIO_KEYS = ("accuracy", "completeness", "overall")


def ratio(a: float, b: float) -> float:
    return a / b if b > 0 and np.isfinite(a) and np.isfinite(b) else float("nan")


# ---- driver ----------------------------------------------------------------------------------
def parse_args() -> argparse.Namespace:
    from raymvs_cli.config import PRESETS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", help="held-out scene seeds (102 103 104)")
    ap.add_argument("--views", type=int, help="views per scene (20)")
    ap.add_argument("--ref-views", type=int, help="reference views per scene for (a) (4)")
    ap.add_argument("--depth-views", type=int, help="views per depth map for (a), ref + src (5)")
    ap.add_argument("--size", default="640x512", help="image size WxH (640x512)")
    ap.add_argument("--supersample", type=int, help="renderer anti-aliasing (2)")
    ap.add_argument("--max-size", type=int, help="network input long side (full image size)")
    ap.add_argument("--preset", default="default", choices=list(PRESETS), help="preset for (b)")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="config setting (repeat)")
    ap.add_argument("--threads", type=int, help="torch / OpenCV / COLMAP threads (2)")
    ap.add_argument("--weights", help="weights file (default: the shipped weights)")
    ap.add_argument("--ray-stride", type=int, help="ray stride override (the preset's)")
    ap.add_argument(
        "--cameras",
        choices=("both", "gt"),
        default="both",
        help="(b) with GT cameras and from SfM (both), or GT cameras only (to compare weights)",
    )
    ap.add_argument(
        "--conf-thresholds",
        type=float,
        nargs="+",
        default=[],
        metavar="T",
        help="(b) also filter and fuse the same depth maps at these confidence thresholds",
    )
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="(b) keep the cameras and depth maps of the work folders of an earlier run "
        "(benchmarks/_data/runs/bench_quality; filter and fusion run again): another alignment "
        "or scoring of the same reconstructions costs minutes, not the reconstructions",
    )
    ap.add_argument(
        "--no-icp",
        dest="icp",
        action="store_false",
        help="(b) align the SfM cloud by the camera centres' similarity alone (no ICP)",
    )
    ap.add_argument("--out", type=Path, help="JSON output (default: benchmarks/results/...)")
    ap.add_argument("--quick", action="store_true", help=quick_help(DEFAULTS))
    args = ap.parse_args()
    apply_defaults(args, DEFAULTS)
    if args.depth_views < 2:
        ap.error("--depth-views must be >= 2")
    return args


def fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "n/a"
    return f"{v:.{digits}f}"


def cloud_table(scenes: list[dict], mean: dict):
    from rich.table import Table

    table = Table(title="fused cloud vs GT points (mm; DTU-style, 0.2 mm downsample, 20 mm cut)")
    columns = ("scene", "cameras", "accuracy", "completeness", "overall", "F@2mm", "points")
    for col in columns:
        table.add_column(col, justify="right")
    table.add_column("obj. comp.", justify="right")
    table.add_column("obj. overall", justify="right")
    table.add_column("table comp.", justify="right")
    table.add_column("SfM/GT acc.", justify="right")
    table.add_column("SfM/GT comp.", justify="right")
    table.add_column("SfM/GT overall", justify="right")
    table.add_column("SfM reg., rms", justify="right")
    for s in [*scenes, mean]:
        rows = []  # (label, entry, its scores, ratios)
        for mode in [m for m in MODES if m in s]:
            e = s[mode]
            if mode == "gt_cameras":
                rows.append(("GT", e, e, {}))
                continue
            icp_on = "centres_only" in e
            rows.append(("SfM, ICP" if icp_on else "SfM", e, e, s.get("ratio", {})))
            if icp_on:
                rows.append(("SfM, centres", e, e["centres_only"], s.get("ratio_centres", {})))
        first = True
        for label, e, scores, r in rows:
            c = scores.get("cloud", {})
            o = scores.get("cloud_objects", {})
            tab = scores.get("cloud_table", {})
            extra = ""
            if label != "GT" and "alignment" in e and scores is e:
                extra = f"{e['registered']}, {fmt(e['alignment']['centre_rms_mm'])} mm"
            cells = [
                (f"seed {s['seed']}" if "seed" in s else s["scene"]) if first else "",
                label,
                *(fmt(c.get(k)) for k in ("accuracy", "completeness", "overall")),
                fmt(c.get("fscore_2"), 1),
                f"{e['points']:,}" if "points" in e else e.get("error", "-")[:40],
                fmt(o.get("completeness")),
                fmt(o.get("overall")),
                fmt(tab.get("completeness")),
                *(fmt(r.get(k), 2) for k in RATIO_KEYS),
                extra,
            ]
            table.add_row(*cells)
            first = False
    return table


def icp_table(scenes: list[dict]):
    """The ICP corrections: applied to the SfM clouds, a check only on the GT-cameras ones."""
    from rich.table import Table

    table = Table(title="ICP correction of the alignment (SfM: applied; GT cameras: check only)")
    for col in ("scene", "cameras", "rotation (deg)", "translation (mm)", "scale change (%)"):
        table.add_column(col, justify="right")
    for col in ("mean dist. before -> after (mm)", "applied", "seconds"):
        table.add_column(col, justify="right")
    for s in scenes:
        for mode, label in (("gt_cameras", "GT (check)"), ("sfm", "SfM")):
            e = s.get(mode, {})
            info = e.get("icp_check") if mode == "gt_cameras" else e.get("alignment", {}).get("icp")
            if not info or not info.get("ran"):
                continue
            if "rotation_deg" not in info:
                table.add_row(f"seed {s['seed']}", label, info.get("reason", "")[:60])
                continue
            table.add_row(
                f"seed {s['seed']}",
                label,
                fmt(info["rotation_deg"], 3),
                fmt(info["translation"], 3),
                f"{100 * info['scale_change']:+.3f}",
                f"{fmt(info['mean_dist_before'], 4)} -> {fmt(info['mean_dist_after'], 4)}",
                "yes" if info["accepted"] and mode == "sfm" else ("no" if mode == "sfm" else "-"),
                fmt(info["seconds"], 1),
            )
    return table


def threshold_table(scenes: list[dict], threshold: float):
    """The clouds of the same depth maps at each confidence threshold (``--conf-thresholds``)."""
    from rich.table import Table

    table = Table(title="the same depth maps fused at other confidence thresholds (mm)")
    for col in ("scene", "cameras", "threshold", "accuracy", "completeness", "overall"):
        table.add_column(col, justify="right")
    for col in ("obj. overall", "points"):
        table.add_column(col, justify="right")
    for s in scenes:
        for mode in [m for m in MODES if m in s and "cloud" in s[m]]:
            e = s[mode]
            rows = {str(threshold): e, **e.get("by_conf_threshold", {})}
            for t, r in rows.items():
                c, o = r["cloud"], r["cloud_objects"]
                table.add_row(
                    f"seed {s['seed']}",
                    "GT" if mode == "gt_cameras" else "SfM",
                    t,
                    *(fmt(c[k]) for k in ("accuracy", "completeness", "overall")),
                    fmt(o["overall"]),
                    f"{r['points']:,}",
                )
    return table


def mean_clouds(scenes: list[dict], modes: tuple[str, ...] = MODES) -> dict[str, Any]:
    """Mean accuracy / completeness / overall / F@2 per mode over the scored scenes (those
    where every mode has a finite overall score: a failed SfM leaves no points in the box)."""
    keys = ("accuracy", "completeness", "overall", "fscore_2")
    ok = [
        s
        for s in scenes
        if all(np.isfinite(s[m].get("cloud", {}).get("overall", np.nan)) for m in modes)
    ]

    def mean_of(entries: list[dict]) -> dict[str, Any]:
        return {
            part: {k: float(np.mean([e[part][k] for e in entries])) for k in keys}
            for part in ("cloud", "cloud_objects", "cloud_table")
            if all(part in e for e in entries)
        }

    out: dict[str, Any] = {"scene": f"mean ({len(ok)})", "scenes_scored": len(ok)}
    for mode in modes:
        out[mode] = {
            **{
                part: {k: float(np.mean([s[mode][part][k] for s in ok])) for k in keys}
                if ok
                else {}
                for part in ("cloud", "cloud_objects", "cloud_table")
                if all(part in s[mode] for s in ok)
            },
            "points": int(np.mean([s[mode]["points"] for s in ok])) if ok else 0,
        }
    if ok and "sfm" in modes and all("centres_only" in s["sfm"] for s in ok):
        out["sfm"]["centres_only"] = mean_of([s["sfm"]["centres_only"] for s in ok])
    if ok and len(modes) == 2:
        gt_c, sfm_c = out["gt_cameras"]["cloud"], out["sfm"]["cloud"]
        out["ratio"] = {k: ratio(sfm_c[k], gt_c[k]) for k in RATIO_KEYS}
        if "centres_only" in out["sfm"]:
            centres_c = out["sfm"]["centres_only"]["cloud"]
            out["ratio_centres"] = {k: ratio(centres_c[k], gt_c[k]) for k in RATIO_KEYS}
        out["within_target"] = bool(
            all(np.isfinite(v) and v <= RATIO_TARGET for v in out["ratio"].values())
        )
    return out


def main() -> None:
    from raymvs_cli.core.console import setup_logging
    from raymvs_cli.evaluation.metrics import format_depth_table, merge_depth_metrics
    from raymvs_cli.mvs.predictor import predictor_options

    args = parse_args()
    setup_logging(quiet=True)
    set_threads(args.threads)
    console = make_console()
    width, height = parse_size(args.size)
    model, weights_info = load_model(args.weights)
    held_out_check(args.seeds, weights_info)
    cfg = synth_config(args.views, width, height, args.supersample)
    config = pipeline_config(args.preset, args.threads, args.max_size, args.set)
    if args.ray_stride is not None:
        config = config.with_overrides(ray_stride=args.ray_stride)
    modes = MODES if args.cameras == "both" else ("gt_cameras",)

    depth_views, clouds = [], []
    options = predictor_options(config)  # the reconstruction's refinement and planes
    for seed in args.seeds:
        with console.status(f"seed {seed}: scene, depth maps, two reconstructions"):
            scene_dir = cached_scene(seed, cfg)
            depth_views += evaluate_depth(
                model,
                scene_dir,
                args.ref_views,
                args.depth_views,
                args.max_size,
                config.depth.ray_stride,
                ncc=options.get("ncc"),
                depth_spacing=options.get("depth_spacing"),
                use_photo=options.get("use_photo", True),
                num_depth=options.get("num_depth"),
            )
            clouds.append(
                {
                    "seed": seed,
                    **evaluate_clouds(
                        model,
                        scene_dir,
                        config,
                        modes,
                        tuple(args.conf_thresholds),
                        args.icp,
                        args.reuse,
                    ),
                }
            )
    depth = {
        name: merge_depth_metrics([v["metrics"][name] for v in depth_views])
        for name in (depth_views[0]["metrics"] if depth_views else DEPTH_KEYS)
    }
    mean = mean_clouds(clouds, modes)

    console.print(format_depth_table(depth, title="depth maps vs GT (mm)"))
    intervals = [v["interval_mm"] for v in depth_views if v["interval_mm"]]
    console.print(
        f"{len(depth_views)} reference views x {args.depth_views} views, pixel-weighted; "
        f"1 interval = 1 coarse depth interval (median {fmt(float(np.median(intervals)), 2)} mm)"
        if intervals
        else "no reference view has GT depth",
        highlight=False,
    )
    console.print(cloud_table(clouds, mean))
    if args.icp:
        console.print(icp_table(clouds))
    if args.conf_thresholds:
        console.print(threshold_table(clouds, config.filter.conf_threshold))
    console.print(
        "obj.: completeness over the GT points above the table only (DTU's ground-plane mask), "
        "accuracy as in the whole-scene score",
        highlight=False,
    )
    if "ratio" in mean:
        verdict = "[green]met[/green]" if mean["within_target"] else "[red]not met[/red]"
        console.print(f"target SfM/GT <= {RATIO_TARGET} for accuracy and completeness: {verdict}")
    console.print(f"weights: {weights_info['description']}", highlight=False)
    if weights_info["random_init"]:
        console.print("[yellow]random weights: the quality numbers are meaningless[/yellow]")
    if args.quick:
        console.print("[yellow]--quick: smoke-test scenes, not a measurement[/yellow]")

    result = {
        "benchmark": "bench_quality",
        "quick": args.quick,
        "config": {
            "seeds": args.seeds,
            "synth": asdict(cfg),
            "ref_views": args.ref_views,
            "depth_views": args.depth_views,
            "max_size": args.max_size,
            "preset": args.preset,
            "settings": args.set or [],
            "cameras": args.cameras,
            "conf_thresholds": args.conf_thresholds,
            "icp": args.icp,
            "reuse": args.reuse,
            "ray_stride": config.depth.ray_stride,
            "threads": args.threads,
            "cloud_eval": CLOUD,
            "depth_abs_thresholds_mm": ABS_THRESHOLDS,
            "ratio_target": RATIO_TARGET,
            "objects_table_margin_gt_voxels": TABLE_MARGIN,
        },
        "weights": weights_info,
        "machine": machine_info(args.threads),
        "command": command_line(),
        "depth": depth,
        "depth_per_view": depth_views,
        "clouds": clouds,
        "clouds_mean": mean,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    path = write_json(args.out or default_out("bench_quality", args.quick), result)
    console.print(f"written {path}", highlight=False)


if __name__ == "__main__":
    main()
