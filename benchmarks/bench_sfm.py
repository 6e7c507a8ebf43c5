"""SfM time per stage, registered views and camera accuracy against ground truth, per photo count.

Usage::

    python benchmarks/bench_sfm.py [--seed 102] [--views 25 50 100] [--size 640x512]
                                   [--layout dtu] [--supersample 2] [--threads 2]
                                   [--pairing auto] [--guided auto]
                                   [--max-image-size N] [--max-features N]
                                   [--retrieval-neighbors N] [--retrieval-sequential N]
                                   [--retrieval-words N] [--set KEY=VALUE ...]
                                   [--mappers incremental global] [--no-gt-points]
                                   [--real [SCENE ...]] [--out JSON]

    # 12 MP photos (rendered once, cached; rendering them takes a while)
    python benchmarks/bench_sfm.py --views 11 --size 4000x3000 --supersample 1
    # A/B of one lever: run twice, e.g. --guided on (every pair guided, the old default) vs auto
    # incremental vs global mapping of the same photos, one row each
    python benchmarks/bench_sfm.py --views 100 300 --size 320x240 --supersample 1 \
        --no-gt-points --mappers incremental global --real

Steps, per ``--views`` entry N (and per real scene of ``--real``, default
``../shared/data/fountain11``: photos with their true cameras in the MVSNet layout, skipped when
absent; ``--real`` alone: none):

1. Render the synthetic scene ``generate_scene(seed, SynthConfig(N, width, height, layout,
   texture_split="test", scale_range=(1, 1)))`` (millimetres) and cache it in the MVSNet layout
   under ``benchmarks/_data/scenes/`` (``bench_pipeline.cached_scene``: the same cache, so the
   49-view 640x512 scene of the other benchmarks is reused). Above 2 MP or with
   ``--no-gt-points`` without the GT point cloud (``GT_POINTS_MAX_PIXELS``), which the
   accuracy step does not use.
2. In a fresh subprocess (thread pools capped at ``--threads``, so its peak RSS is SfM's alone):
   ``raymvs_cli.sfm.run_sfm`` on the scene's ``images/`` into an emptied work folder under
   ``benchmarks/_data/runs/``, with the SfM options of the command line (the defaults of
   ``SfMConfig`` otherwise; the photos undistorted to the depth stage's default size, 1600 px,
   as ``reconstruct`` does: ``--set undistort_max_size=0`` for full size); with ``--mappers``
   once per mapper (``SfMConfig.mapper``), each from scratch. Stage times come
   from run_sfm's progress events: a stage lasts from its first to its last event
   (extraction, retrieval, matching, guided matching, mapping, undistortion; a stage that runs
   twice, such as mapping in auto guided mode, is summed).
3. Accuracy of the registered cameras (COLMAP's model before undistortion, in the photos'
   pixels):
   - camera centres: the similarity (scale, rotation, translation) that best maps the SfM
     centres onto the GT ones in the least-squares sense (Umeyama 1991), then each centre's
     distance to its GT centre, in mm and in % of the GT rig's size (mean distance of the GT
     centres from their centroid);
   - camera orientations: the rotation error (degrees) after the best global rotation (the
     chordal mean of the per-camera ``R_gt^T R_sfm``: what is left of each camera's orientation
     once the frame is fitted to the orientations themselves), and, labelled "after the
     centres' similarity", under the rotation of the centres' fit; the angle between the two
     global rotations is how far the centres' fit tilts the frame (what a cloud aligned by the
     camera centres alone carries, and what ICP of the cloud takes out);
   - intrinsics: each registered camera's focal length against the truth's (the mean of fx and
     fy), in px and %, and its principal point against the truth's (COLMAP's convention, first
     pixel centre at 0.5), in px;
   - reprojection of GT points: per registered view up to 2,000 random pixels with GT depth,
     unprojected with the GT camera, mapped into the SfM frame by the inverse similarity and
     projected by the SfM camera (its distortion included); the distance to the pixel they came
     from, in pixels (median and 90th percentile over all views). For this the similarity is
     fitted to the cameras' poses (each centre and the points one rig size along its axes): a
     fit to the centres alone has a rotation as uncertain as the centres.
4. A table on stdout; JSON to ``--out`` (default ``benchmarks/results/bench_sfm.json``) with the
   options, the per-stage times, the pair counts and the errors.

Timings are only comparable on an idle machine and the same ``--threads``; the accuracy numbers
do not depend on the load (SfM is seeded).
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

DEFAULT_REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "fountain11"
GT_POINTS_MAX_PIXELS = 2_000_000
"""Larger renders skip the scene's GT point cloud: rendering 50 views at 12 MP with it ran out of
24 GiB of memory after 9 minutes, and the accuracy here uses the GT depth maps only."""

# progress task prefix -> stage name (first match wins)
STAGES = (
    ("checking images", "checking"),
    ("SfM: upright", "upright"),
    ("SfM: extracting", "extraction"),
    ("SfM: selecting pairs", "retrieval"),
    ("SfM: matching (guided", "matching_guided"),
    ("SfM: matching", "matching"),
    ("SfM: registering", "mapping"),
    ("SfM: undistorting", "undistortion"),
)
REPORTED = ("extraction", "retrieval", "matching", "matching_guided", "mapping", "undistortion")


# ---- geometry ---------------------------------------------------------------------------------
def similarity_fit(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising ``sum |s R src_i + t - dst_i|^2`` (Umeyama 1991).

    Args:
        src, dst: (N, 3) corresponding points, N >= 3 not collinear.
    Returns:
        s (scale), R (3, 3) rotation (det +1), t (3,).
    """
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)  # (3, 3) cross-covariance dst x src
    u, sing, vt = np.linalg.svd(cov)
    flip = np.eye(3)
    flip[2, 2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0  # a rotation, no mirror
    rot = u @ flip @ vt
    var_s = (a**2).sum(1).mean()
    scale = float(np.trace(np.diag(sing) @ flip) / var_s)
    return scale, rot, mu_d - scale * rot @ mu_s


def pose_points(cam_from_world: np.ndarray, length: float) -> np.ndarray:
    """(4, 3): a camera's centre and the points ``length`` along its x, y and z axes."""
    r, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    centre = -r.T @ t
    return np.concatenate([centre[None], centre + length * r])  # rows of r: the camera axes


def rotation_angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation closest to the 3x3 matrix ``m`` in the Frobenius norm (SVD projection)."""
    u, _, vt = np.linalg.svd(m)
    flip = np.eye(3)
    flip[2, 2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ flip @ vt


def stats(values, scale: float = 1.0) -> dict[str, float]:
    """Median and max of ``values`` times ``scale`` (absolute values)."""
    a = np.abs(np.asarray(values, dtype=np.float64)) * scale
    return {"median": float(np.median(a)), "max": float(a.max())}


def intrinsics_errors(rec, images, gt) -> dict[str, Any]:
    """Focal-length and principal-point errors of the registered cameras against GT ``K``."""
    f_err, f_pct, pp_err, models = [], [], [], set()
    for name, img, _ in images:
        cam = rec.cameras[img.camera_id]
        K = gt[name][1].K
        f_true = 0.5 * (K[0, 0] + K[1, 1])
        f_err.append(float(cam.mean_focal_length()) - f_true)
        f_pct.append(100 * f_err[-1] / f_true)
        pp = np.array([cam.principal_point_x, cam.principal_point_y])
        pp_err.append(float(np.linalg.norm(pp - (K[:2, 2] + 0.5))))  # raymvs: centres at 0
        models.add(str(cam.model_name if isinstance(cam.model_name, str) else cam.model))
    return {
        "camera_models": sorted(models),
        "focal_error_px": {**stats(f_err), "mean_signed": float(np.mean(f_err))},
        "focal_error_pct": stats(f_pct),
        "principal_point_error_px": stats(pp_err),
    }


def camera_errors(model_dir: Path, scene_dir: Path, seed: int = 0) -> dict[str, Any]:
    """Centre, rotation and GT-point reprojection errors of a COLMAP model (module step 3)."""
    import pycolmap

    from raymvs_cli.io.pfm import read_pfm
    from raymvs_cli.io.scene import load_mvsnet_scene

    scene = load_mvsnet_scene(scene_dir)
    gt = {v.name: (i, v) for i, v in enumerate(scene.views)}
    rec = pycolmap.Reconstruction(str(model_dir))
    images = []
    for img in rec.images.values():
        has_pose = img.has_pose() if callable(img.has_pose) else img.has_pose
        if has_pose:
            pose = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
            images.append((Path(img.name).stem, img, np.asarray(pose.matrix())))
    images.sort(key=lambda x: x[0])
    if len(images) < 3:
        return {"registered": len(images)}
    est_c = np.stack([-m[:, :3].T @ m[:, 3] for _, _, m in images])
    gt_c = np.stack([gt[name][1].center for name, _, _ in images])
    s, rot, t = similarity_fit(est_c, gt_c)
    centre_err = np.linalg.norm(s * est_c @ rot.T + t - gt_c, axis=1)
    rig = float(np.linalg.norm(gt_c - gt_c.mean(0), axis=1).mean())
    rot_err = [rotation_angle_deg(gt[name][1].R @ (m[:, :3] @ rot.T).T) for name, _, m in images]
    # the best global rotation: R_sfm = R_gt Q for every camera if only the frame differed
    per_cam = [gt[name][1].R.T @ m[:, :3] for name, _, m in images]
    best = nearest_rotation(np.mean(per_cam, axis=0))
    rot_err_best = [rotation_angle_deg(q @ best.T) for q in per_cam]
    # the GT points are mapped by a similarity fitted to the cameras' poses, not their centres
    # alone (a centre-only fit's rotation is as uncertain as the centres, ~0.3 deg at 0.5 %
    # centre error, which alone moves points by pixels): per camera its centre and the points
    # one rig size ahead of it along its three axes
    s_p, rot_p, t_p = similarity_fit(
        np.concatenate([pose_points(m, rig / s) for _, _, m in images]),
        np.concatenate([pose_points(gt[name][1].cam_from_world, rig) for name, _, _ in images]),
    )
    rng = np.random.default_rng(seed)
    reproj = []
    for name, img, m in images:
        index, view = gt[name]
        depth_path = scene.gt_depth_paths.get(index)
        if depth_path is None:
            continue
        depth = read_pfm(depth_path)
        vv, uu = np.nonzero(depth > 0)
        if len(uu) == 0:
            continue
        pick = rng.choice(len(uu), size=min(2000, len(uu)), replace=False)
        u, v = uu[pick].astype(np.float64), vv[pick].astype(np.float64)
        z = depth[vv[pick], uu[pick]].astype(np.float64)
        cam = np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(view.K).T * z[:, None]
        world_gt = (cam - view.t) @ view.R  # raymvs: pixel centres at integers
        world_est = (world_gt - t_p) @ rot_p / s_p  # inverse similarity: SfM frame
        cam_est = world_est @ m[:, :3].T + m[:, 3]
        ok = cam_est[:, 2] > 0
        xy = np.asarray(rec.cameras[img.camera_id].img_from_cam(cam_est[ok]))
        target = np.stack([u[ok], v[ok]], 1) + 0.5  # COLMAP: first pixel centre at 0.5
        err = np.linalg.norm(xy - target, axis=1)
        reproj.append(np.where(np.isfinite(err), err, np.inf))
    all_err = np.concatenate(reproj) if reproj else np.zeros(0)
    return {
        "registered": len(images),
        "similarity_scale": s,
        "rig_size_mm": rig,
        "centre_error_mm": {
            "median": float(np.median(centre_err)),
            "mean": float(centre_err.mean()),
            "max": float(centre_err.max()),
        },
        "centre_error_pct_of_rig": {
            "median": float(100 * np.median(centre_err) / rig),
            "max": float(100 * centre_err.max() / rig),
        },
        # after the centres' similarity
        "rotation_error_deg": {"median": float(np.median(rot_err)), "max": float(max(rot_err))},
        "rotation_error_best_rotation_deg": stats(rot_err_best),
        "centres_vs_orientations_deg": rotation_angle_deg(rot @ best.T),
        **intrinsics_errors(rec, images, gt),
        "gt_reprojection_px": {
            "median": float(np.median(all_err)) if len(all_err) else None,
            "p90": float(np.percentile(all_err, 90)) if len(all_err) else None,
            "points": int(len(all_err)),
        },
    }


# ---- one measurement (subprocess) -------------------------------------------------------------
class StageClock:
    """Progress callback that times run_sfm's stages from its events."""

    def __init__(self) -> None:
        self.events: list[tuple[float, str]] = []

    def __call__(self, task: str, done: int = 0, total: int | None = None) -> None:
        self.events.append((time.perf_counter(), task))

    def stages(self) -> dict[str, float]:
        out: dict[str, float] = {}
        run_start = None
        for k, (when, task) in enumerate(self.events):
            if run_start is None:
                run_start = when
            last = k + 1 == len(self.events) or self.events[k + 1][1] != task
            if last:
                name = next((n for p, n in STAGES if task.startswith(p)), "other")
                out[name] = out.get(name, 0.0) + when - run_start
                run_start = None
        return out


def measure(args: argparse.Namespace) -> dict[str, Any]:
    """run_sfm on one scene with the options in ``args`` (the child process's work)."""
    from raymvs_cli.config import DepthConfig, SfMConfig
    from raymvs_cli.sfm.run import run_sfm

    # undistorted as reconstruct does: to the depth stage's size
    base = SfMConfig(num_threads=args.threads, undistort_max_size=DepthConfig().max_size)
    config = base.with_settings(sfm_settings(args))
    scene_dir = Path(args.scene)
    work = DATA_DIR / "runs" / f"bench_sfm_{scene_dir.name}"
    if work.exists():
        shutil.rmtree(work)
    clock = StageClock()
    t0 = time.perf_counter()
    result = run_sfm(
        scene_dir / "images", work, config, overwrite=True, device="cpu", progress=clock
    )
    total = time.perf_counter() - t0
    sfm_dir = work / "sfm"
    done = json.loads((sfm_dir / "matches.done").read_text())
    pairs_file = sfm_dir / "match_pairs.txt"
    n = len(result.registered) + len(result.unregistered)
    matched_pairs = (
        sum(1 for line in pairs_file.read_text().splitlines() if line)
        if pairs_file.is_file()
        else (n * (n - 1) // 2 if done.get("pairing") == "exhaustive" else None)
    )
    import resource

    return {
        "scene": str(scene_dir),
        "views": n,
        "registered": len(result.registered),
        "unregistered": result.unregistered,
        "sparse_points": result.points.num_points,
        "seconds": {"total": total, **clock.stages()},
        "matching": {**done, "pairs": matched_pairs},
        "config": config.to_dict(),
        "accuracy": camera_errors(sfm_dir / "sparse", scene_dir),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        # COLMAP's native stages run in a child process (raymvs_cli.sfm.native)
        "peak_rss_children_mib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    }


# ---- driver -----------------------------------------------------------------------------------
def sfm_settings(args: argparse.Namespace) -> list[str]:
    """The SfMConfig ``KEY=VALUE`` settings of the command line."""
    out = []
    guided = {"auto": "none", "on": "true", "off": "false"}
    named = {
        "pairing": args.pairing,
        "guided_matching": None if args.guided is None else guided[args.guided],
        "max_image_size": args.max_image_size,
        "max_num_features": args.max_features,
        "retrieval_neighbors": args.retrieval_neighbors,
        "retrieval_sequential": args.retrieval_sequential,
        "retrieval_words": args.retrieval_words,
    }
    out += [f"{k}={v}" for k, v in named.items() if v is not None]
    return out + list(args.set or [])


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=102)
    p.add_argument(
        "--views", type=int, nargs="*", default=[25, 49], help="rendered scenes (none: no value)"
    )
    p.add_argument("--size", default="640x512")
    p.add_argument("--layout", default="dtu", choices=("dtu", "orbit", "forward"))
    p.add_argument("--supersample", type=int, default=2, help="anti-aliasing of the render")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--pairing", choices=("auto", "exhaustive", "retrieval", "sequential"))
    p.add_argument("--guided", choices=("auto", "on", "off"), help="guided_matching")
    p.add_argument("--max-image-size", type=int)
    p.add_argument("--max-features", type=int, help="max_num_features")
    p.add_argument("--retrieval-neighbors", type=int)
    p.add_argument("--retrieval-sequential", type=int)
    p.add_argument("--retrieval-words", type=int)
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="any SfMConfig field")
    p.add_argument(
        "--mappers",
        nargs="*",
        choices=("auto", "incremental", "global"),
        help="one run per mapper (SfMConfig.mapper) of each scene",
    )
    p.add_argument("--no-gt-points", action="store_true", help="render without GT point cloud")
    p.add_argument(
        "--real",
        nargs="*",
        type=Path,
        default=[DEFAULT_REAL],
        metavar="SCENE",
        help="real scenes with true cameras, MVSNet layout (default: ../shared/data/fountain11, "
        "skipped when absent; no value: none)",
    )
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--scene", help=argparse.SUPPRESS)  # child mode: measure this scene
    return p.parse_args(argv)


def main() -> None:
    args = parse_args()
    if args.scene:  # child
        print("RESULT " + json.dumps(measure(args)), flush=True)
        return
    from raymvs_cli.config import SfMConfig

    SfMConfig().with_settings(sfm_settings(args))  # a typo fails before any rendering
    width, height = parse_size(args.size)
    rows = []
    for n in args.views:
        cfg = synth_config(n, width, height, args.supersample, args.layout)
        if args.no_gt_points or width * height > GT_POINTS_MAX_PIXELS:  # GT depths suffice
            cfg = replace(cfg, gt_points=False)
        scene_dir = cached_scene(args.seed, cfg)
        for mapper in args.mappers or [None]:
            rows.append(run_child(scene_dir, args.threads, {"views": n}, mapper))
    for scene_dir in args.real:
        if not ((scene_dir / "images").is_dir() and (scene_dir / "cams").is_dir()):
            print(f"{scene_dir}: no images/ and cams/ there, skipped", flush=True)
            rows.append({"scene": str(scene_dir), "skipped": "not found"})
            continue
        for mapper in args.mappers or [None]:
            rows.append(run_child(scene_dir.resolve(), args.threads, {"real": True}, mapper))
    out = args.out or default_out("bench_sfm", False)
    result = {
        "command": command_line(),
        "machine": machine_info(args.threads),
        "settings": sfm_settings(args),
        "size": [width, height],
        "runs": rows,
    }
    print(f"wrote {write_json(out, result)}")


def run_child(
    scene_dir: Path, threads: int, tags: dict[str, Any], mapper: str | None = None
) -> dict[str, Any]:
    """:func:`measure` of ``scene_dir`` (with ``mapper`` when given) in a fresh subprocess; its
    row (printed), or an error."""
    env = {**os.environ, **thread_env(threads)}
    cmd = [sys.executable, __file__, "--scene", str(scene_dir), *sys.argv[1:]]
    if mapper is not None:
        cmd += ["--set", f"mapper={mapper}"]
        tags = {**tags, "mapper": mapper}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-3000:])
        return {**tags, "scene": str(scene_dir), "error": proc.returncode}
    row = {**json.loads(line[len("RESULT ") :]), **tags}
    print_row(row)
    return row


def print_row(r: dict[str, Any]) -> None:
    sec, acc = r["seconds"], r["accuracy"]
    stages = "  ".join(f"{k} {sec[k]:.1f}" for k in REPORTED if k in sec)
    centre = acc.get("centre_error_pct_of_rig", {})
    rep = acc.get("gt_reprojection_px", {})
    mapper = f" [{r['mapper']}]" if "mapper" in r else ""
    print(
        f"{r['views']:4d} views{mapper}: registered {r['registered']}/{r['views']}, "
        f"{r['matching'].get('pairs')} pairs ({r['matching'].get('pairing')}, guided "
        f"{r['matching'].get('guided')}), total {sec['total']:.1f} s [{stages}]; "
        f"centre error median {centre.get('median', float('nan')):.3f} % / max "
        f"{centre.get('max', float('nan')):.3f} % of the rig, rotation median "
        f"{acc.get('rotation_error_deg', {}).get('median', float('nan')):.3f} deg, "
        f"GT reprojection median {rep.get('median') or float('nan'):.3f} px",
        flush=True,
    )
    if "rotation_error_best_rotation_deg" not in acc:
        return
    nan = float("nan")
    best, centres = acc["rotation_error_best_rotation_deg"], acc["rotation_error_deg"]
    f_px, f_pct = acc["focal_error_px"], acc["focal_error_pct"]
    pp = acc["principal_point_error_px"]
    print(
        f"     {Path(r['scene']).name}: rotation error median / max {best['median']:.3f} / "
        f"{best['max']:.3f} deg after the best global rotation, {centres['median']:.3f} / "
        f"{centres['max']:.3f} deg after the centres' similarity (the two frames "
        f"{acc.get('centres_vs_orientations_deg', nan):.3f} deg apart); focal error median "
        f"{f_px['median']:.2f} px ({f_pct['median']:.3f} %), max {f_px['max']:.2f} px; principal "
        f"point error median {pp['median']:.2f} px, max {pp['max']:.2f} px "
        f"({', '.join(acc['camera_models'])})",
        flush=True,
    )


if __name__ == "__main__":
    main()
