"""Synthetic data sets on disk: scenes written in MVSNet or DTU layout, in parallel, resumable.

:func:`generate_dataset` renders scenes (:func:`raymvs_cli.synthetic.generate.generate_scene`) in
worker processes and writes each in the chosen layout; a finished scene is marked done, so a
rerun renders only what is missing. :func:`seen_scene_seeds` lists the seeds a set of weights
was trained on, so that evaluation can hold them out.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
from pathlib import Path

from ..core.errors import RaymvsError
from ..core.progress import ProgressFn
from .generate import SCENE_SEED_STRIDE, Rig, SynthConfig, SynthScene, generate_scene, make_dtu_rig

LAYOUTS = ("mvsnet", "dtu")


DONE_MARKER = ".done"


def _meta_for_disk(scene: SynthScene, layout: str) -> dict:
    meta = dict(scene.meta)
    meta.pop("timings_s", None)  # keep the files byte-identical between runs
    meta["layout"] = layout
    return meta


def write_scene(
    out_dir: str | os.PathLike,
    scene: SynthScene,
    layout: str = "mvsnet",
    write_cameras: bool = True,
) -> Path:
    """Write one scene.

    ``layout="mvsnet"``: ``images/``, ``cams/``, ``pair.txt``, ``depths/`` (via
    ``io.scene.write_mvsnet_scene``) plus ``gt/points.ply`` (xyz, rgb, normals) and
    ``gt/meta.json``. ``layout="dtu"``: the DTU training layout with ``out_dir`` as the data
    set root and this scene as ``scan{meta['scan']}`` (default 1): cameras and ``pair.txt``
    (shared by all scans; ``write_cameras=False`` leaves them to another scan), images under
    every lighting, depths (see ``io.dtu``).
    """
    from ..io.atomic import atomic_write_text
    from ..io.ply import write_ply

    out = Path(out_dir)
    if layout == "mvsnet":
        from ..io.scene import write_mvsnet_scene

        cfg_num = int(scene.meta.get("config", {}).get("depth_num", 192))
        write_mvsnet_scene(out, scene.views, scene.images, scene.pairs, scene.depths, cfg_num)
        write_ply(out / "gt" / "points.ply", scene.gt_points, scene.gt_colors, scene.gt_normals)
        text = json.dumps(_meta_for_disk(scene, layout), indent=2, sort_keys=True) + "\n"
        atomic_write_text(out / "gt" / "meta.json", text)
    elif layout == "dtu":
        from ..io import dtu

        _check_dtu(len(scene.views), scene.views[0].width, scene.views[0].height, exact=False)
        scan = int(scene.meta.get("scan", 1))
        if write_cameras:
            dtu.write_dtu_cameras(out, scene.views, scene.pairs)
        lit = scene.lit_images or [scene.images]
        for v in range(len(scene.views)):
            dtu.write_dtu_sample(out, scan, v, [imgs[v] for imgs in lit], scene.depths[v])
        gt = out / "Points" / "synthetic"
        write_ply(gt / f"scan{scan}.ply", scene.gt_points, scene.gt_colors, scene.gt_normals)
        text = json.dumps(_meta_for_disk(scene, layout), indent=2, sort_keys=True) + "\n"
        atomic_write_text(gt / f"scan{scan}.json", text)
    else:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    return out


def _check_dtu(views: int, width: int, height: int, exact: bool = True) -> None:
    """The DTU layout holds 49 views (at most 49 for a single scene) of 640x512."""
    from ..io.dtu import DTU_IMAGE_SIZE, DTU_NUM_VIEWS

    bad_count = views != DTU_NUM_VIEWS if exact else not 1 <= views <= DTU_NUM_VIEWS
    if bad_count or (width, height) != DTU_IMAGE_SIZE:
        raise RaymvsError(
            f"the DTU layout needs {DTU_NUM_VIEWS} views of {DTU_IMAGE_SIZE[0]}x"
            f"{DTU_IMAGE_SIZE[1]}, got {views} views of {width}x{height}"
        )


def scene_seed(seed: int, index: int) -> int:
    """Seed of scene ``index`` of a data set generated with ``seed``: seed * 100003 + index."""
    return int(seed) * SCENE_SEED_STRIDE + int(index)


def seen_scene_seeds(recipe_data: dict, extra: list[dict] | tuple = ()) -> set[int]:
    """Seeds of the scenes weights were trained / validated on: the recipe's data sets
    (``train_seed`` / ``train_scenes``, ``val_seed`` / ``val_scenes`` of its ``[data]``) and a
    campaign stage's extra ones (``{"seed", "scenes"}`` each, the weights'
    ``extra_training_data``)."""
    sets = [
        (recipe_data[f"{split}_seed"], recipe_data[f"{split}_scenes"])
        for split in ("train", "val")
        if f"{split}_seed" in recipe_data and f"{split}_scenes" in recipe_data
    ]
    sets += [(e["seed"], e["scenes"]) for e in extra]
    return {scene_seed(seed, i) for seed, n in sets for i in range(int(n))}


def _dtu_rig_range(rig: Rig) -> list[tuple[float, float]]:
    """Shared per-view depth ranges of a DTU-layout rig (cameras are shared by all scans)."""
    out = []
    r = rig.region_mm * rig.scale
    for T in rig.cam_from_worlds:
        d = float((T[:3, :3] @ rig.center + T[:3, 3])[2])
        out.append((max(d - 1.6 * r, 0.05 * d), d + 1.8 * r))
    return out


def _job(args: tuple) -> tuple[int, str]:
    index, seed, cfg, out_dir, layout, rig = args
    scene = generate_scene(scene_seed(seed, index), cfg, rig)
    if layout == "mvsnet":
        target = Path(out_dir) / f"scene_{index:05d}"
        write_scene(target, scene, "mvsnet")
        (target / DONE_MARKER).write_text("ok\n")
    else:
        assert rig is not None
        ranges = _dtu_rig_range(rig)
        scene.views = [v.with_depth_range(*ranges[i]) for i, v in enumerate(scene.views)]
        scene.meta["scan"] = index + 1
        scene.meta["depth_range_note"] = "cams are shared by all scans: rig-wide depth ranges"
        # cameras and pair.txt are shared: the first scan's view selection stands for all
        write_scene(out_dir, scene, "dtu", write_cameras=index == 0)
        target = Path(out_dir) / "Rectified" / f"scan{index + 1}_train"
        (target / DONE_MARKER).write_text("ok\n")
    return index, str(target)


def generate_dataset(
    out_dir: str | os.PathLike,
    n_scenes: int,
    seed: int,
    cfg: SynthConfig,
    layout: str = "mvsnet",
    workers: int = 1,
    progress: ProgressFn | None = None,
    overwrite: bool = False,
) -> list[Path]:
    """Generate ``n_scenes`` scenes under ``out_dir``.

    Scene ``i`` uses seed ``seed * 100003 + i`` (:func:`scene_seed`), so a data set can be
    grown or regenerated scene by scene. ``layout="mvsnet"``: one ``scene_{i:05d}/`` per scene.
    ``layout="dtu"``: one DTU root with scan ``i + 1`` per scene, one fixed 49-view rig
    (from ``seed``, in millimetres: scale 1 like DTU) for all scans, each view rendered under
    7 lightings, rig-wide depth ranges in the shared cams, ``Cameras/pair.txt`` from scan 1's
    GT depths, and ``lists/train.txt`` / ``lists/val.txt`` (every 10th scan is val when
    there are at least 10). A scene with its ``.done`` marker (written last) is skipped unless
    ``overwrite``, so an interrupted run resumes. ``workers > 1`` renders scenes in parallel
    processes; the results are identical to ``workers=1``.

    Args:
        progress: ``progress("synthetic scenes", done, total)`` after each scene (skipped
            ones count as done), see :mod:`raymvs_cli.core.progress`.

    Returns:
        The scene directories, in scene order.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rig = None
    if layout == "dtu":
        _check_dtu(cfg.views, cfg.width, cfg.height)
        from dataclasses import replace

        cfg = replace(cfg, lightings=7) if cfg.lightings == 1 else cfg
        rig = make_dtu_rig(seed, cfg)
        scans = [i + 1 for i in range(n_scenes)]
        val = [s for s in scans if n_scenes >= 10 and s % 10 == 0]
        from ..io.atomic import atomic_write_text

        atomic_write_text(
            out / "lists" / "train.txt", "".join(f"scan{s}\n" for s in scans if s not in val)
        )
        atomic_write_text(out / "lists" / "val.txt", "".join(f"scan{s}\n" for s in val))

    def target(i: int) -> Path:
        if layout == "mvsnet":
            return out / f"scene_{i:05d}"
        return out / "Rectified" / f"scan{i + 1}_train"

    todo = []
    paths = [target(i) for i in range(n_scenes)]
    for i, p in enumerate(paths):
        if (p / DONE_MARKER).is_file() and not overwrite:
            continue
        if p.exists() and layout == "mvsnet":
            shutil.rmtree(p)
        elif (p / DONE_MARKER).is_file():
            (p / DONE_MARKER).unlink()
        todo.append((i, seed, cfg, str(out), layout, rig))
    done = n_scenes - len(todo)
    task = "synthetic scenes"
    if progress is not None:
        progress(task, done, n_scenes)
    if not todo:
        return paths
    if workers <= 1 or len(todo) == 1:
        for job in todo:
            _job(job)
            done += 1
            if progress is not None:
                progress(task, done, n_scenes)
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(workers, len(todo)), initializer=_worker_init) as pool:
            for _ in pool.imap_unordered(_job, todo):
                done += 1
                if progress is not None:
                    progress(task, done, n_scenes)
    return paths


def _worker_init() -> None:
    """Keep OpenCV from oversubscribing the cores that the worker processes share."""
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
