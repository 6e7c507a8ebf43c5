"""The reconstruction pipeline: photos -> SfM -> view selection -> depth -> filtering -> fusion.

:func:`reconstruct` chains the stages; each stage caches its result in the work folder, so an
interrupted run resumes where it stopped. The work folder is meant to be inspected::

    work/sfm/            COLMAP database, sparse model, undistorted photos + model, COLMAP log
    work/colmap_model/   with ``colmap_model``: its photos undistorted (if not pinhole)
    work/pairs.txt       ranked neighbour views per reference view (MVSNet format, ids = view
                         indices): the first ``num_src`` are its depth sources, the first
                         ``check_sources`` check its depth map in the filter
    work/views.json      the views (name, photo, K, cam_from_world, depth range) and pairs
    work/depth/          {name}.pfm, {name}_conf.pfm + colourised PNGs per view
    work/masks/          {name}_mask.png: pixels kept by the consistency filter
    work/input_masks/    with ``masks_dir``: each view's mask in its geometry (undistorted)
    work/frames/         with a video: the frames taken from it (frame_000000.jpg, ...)
    work/report.png      contact sheet: photo, depth, confidence, kept pixels per view + cloud
    work/summary.json    timings per stage, points per view, (un)registered images

Cameras come from SfM on the photos, from an existing COLMAP model (``colmap_model``) or from
an MVSNet scene (``mvsnet_scene``: cams + pair.txt, SfM skipped). ``images_dir`` may be a video
instead of a folder: its sharpest frames become the photos (:mod:`raymvs_cli.io.video`), matched
sequentially. With ``masks_dir`` (:mod:`raymvs_cli.io.masks`) the masked pixels of each photo get
no SfM features and no depth, so they are never fused.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .config import ReconstructConfig
from .core.errors import RaymvsError
from .core.progress import ProgressFn, no_progress
from .core.types import View
from .io.atomic import atomic_write_text
from .io.images import IMAGE_EXTENSIONS, list_images
from .io.lock import folder_lock
from .io.masks import VIEW_MASKS, check_masks, view_masks_of_photos
from .io.mvsnet import write_pair
from .mvs.depth import Predictor
from .mvs.depth_range import with_depth_ranges
from .mvs.executors import EXECUTORS, LocalExecutor, ViewWork, supplied_predictor
from .mvs.fusion import fuse_views
from .mvs.view_selection import prune_sources, select_views

log = logging.getLogger(__name__)


@dataclass
class PreparedViews:
    """Calibrated views with depth ranges and source views (input of the depth stage).

    Attributes:
        views: views with depth ranges; ``pairs`` index into this list.
        pairs: ``{ref index: [(src index, score), ...]}`` best first (at most num_src).
        registered, unregistered, skipped: input image names (SfM only).
        gt_depth_paths: ``{view index: GT depth PFM}`` (MVSNet scenes with ``depths/``).
        source: where the cameras came from: "sfm", "colmap-model" or "mvsnet-scene".
        masks: ``{view name: mask PNG}`` in each view's geometry (with masks only).
    """

    views: list[View]
    pairs: dict[int, list[tuple[int, float]]]
    registered: list[str] = field(default_factory=list)
    unregistered: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    gt_depth_paths: dict[int, Path] = field(default_factory=dict)
    source: str = "sfm"
    masks: dict[str, Path] = field(default_factory=dict)


@dataclass
class RunSummary:
    """What a :func:`reconstruct` run did (also written to ``work/summary.json``)."""

    out_ply: str
    work_dir: str
    source: str
    registered: list[str]
    unregistered: list[str]
    skipped_images: list[str]
    views: int
    views_fused: int
    points: int
    points_per_view: dict[str, int]
    depth_computed: int
    depth_cached: int
    timings: dict[str, float]
    config: dict = field(default_factory=dict)
    report: str | None = None
    """The contact sheet ``work/report.png`` (None if it could not be made)."""
    masks: str | None = None
    """The masks folder, when the photos were masked."""
    video: str | None = None
    """The clip the photos were taken from (the frames are in ``work/frames``)."""

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"


# ---- checks done before any long work -------------------------------------------------------
def check_writable(path: str | os.PathLike, what: str, is_dir: bool = False) -> None:
    """Raise RaymvsError now if ``path`` (a file, or a folder with ``is_dir``) cannot be written.

    Creates nothing: the first existing ancestor must be a writable folder.
    """
    path = Path(path)
    if path.exists():
        if is_dir and not path.is_dir():
            raise RaymvsError(f"{path}: {what} exists and is not a folder")
        if not is_dir and path.is_dir():
            raise RaymvsError(f"{path}: {what} is a folder, expected a file path")
    parent = path if is_dir and path.is_dir() else path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise RaymvsError(f"{path}: cannot write the {what} ({parent} is not a folder)")
    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".raymvs-write-test-"):
            pass
    except OSError as exc:
        raise RaymvsError(
            f"{path}: cannot write the {what} ({parent}: {exc.strerror or exc})"
        ) from None


def default_predictor(weights: str | os.PathLike | None, device: str, **options: Any) -> Predictor:
    """:func:`model_predictor` of the model of ``weights`` (None = shipped default weights)."""
    from .weights import load_weights

    model, meta = load_weights(weights, device)
    log.info("weights: %s", meta.get("path", weights))
    return model_predictor(model, **options)


def model_predictor(model: Any, **options: Any) -> Predictor:
    """``predict_depth`` bound to a loaded model and to ``options`` (``predict_depth`` keywords,
    see ``predictor_options``), with a feature cache: each image's 2D U-Net features are
    computed once, not once per reference view it serves (as reference or source). The
    predictor runs a copy of the model with its batch norms folded into the convolutions
    (``inference.fold_batch_norms``: the same function, faster)."""
    from .mvs.feature_cache import FeatureCache
    from .mvs.inference import fold_batch_norms, predict_depth
    from .native.kernels import compile_mode

    compile_mode()  # a bad RAYMVS_COMPILE is an error before any work, not at the first view
    return functools.partial(
        predict_depth, fold_batch_norms(model), feature_cache=FeatureCache(), **options
    )


def weights_digest(weights: str | os.PathLike | None) -> str:
    """SHA-256 (16 hex digits) of a weights file (None = the shipped weights): the identity
    under which depth maps are cached."""
    from .weights import DEFAULT_WEIGHTS

    path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def ray_gate(config: ReconstructConfig) -> float:
    """Coarse confidence below which the depth stage skips the ray stage: ``ray_min_confidence``
    or, unset, the confidence filter's threshold (no pixel that could pass it is skipped)."""
    gate = config.depth.ray_min_confidence
    return config.filter.conf_threshold if gate is None else gate


def predictor_options(config: ReconstructConfig) -> dict[str, Any]:
    """The ``predict_depth`` keywords of a configuration, the one place they are made (used by
    ``reconstruct`` and ``raymvs depth``): the coarse-confidence gate, the ray-stage stride, the
    depth planes' spacing and number, and the NCC refinement."""
    options: dict[str, Any] = {
        "min_confidence": ray_gate(config),
        "ray_stride": config.depth.ray_stride,
        "depth_spacing": config.depth.depth_spacing,
    }
    if config.depth.depth_planes:
        options["num_depth"] = config.depth.depth_planes
    ncc = config.depth.ncc_options()
    if ncc is not None:
        options["ncc"] = ncc.to_dict()
        options["ncc_from"] = config.depth.ncc_from
    return options


def ranked_neighbours(config: ReconstructConfig) -> int:
    """Neighbours ranked per view: the depth sources first, then the further views the filter
    checks with (never fewer checking views than depth sources)."""
    return max(config.view_selection.num_src, config.filter.check_sources)


def resolve_device(device: str) -> str:
    """ "auto" -> "cuda" if available else "cpu" (RaymvsError for cuda without a GPU)."""
    from .weights import resolve_device as _resolve

    return str(_resolve(device))


def _inside(path: Path, folder: Path) -> bool:
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def input_masks(
    images_dir: str | os.PathLike | None,
    masks_dir: str | os.PathLike,
    colmap_model: str | os.PathLike | None = None,
    mvsnet_scene: str | os.PathLike | None = None,
) -> dict[str, Path]:
    """``{image name: mask file}`` for the photos a run would use, each mask read and checked
    (``masks.check_masks``), before any work.

    Image names are relative to the photo folder (an MVSNet scene's ``images/``): the photos
    SfM lists, a COLMAP model's registered images, or a scene's photos.
    Raises:
        RaymvsError: see ``masks.check_masks``; also a masks folder inside the photo folder
            (whose photos are searched recursively).
    """
    masks_dir = Path(masks_dir)
    if mvsnet_scene is not None:
        folder = Path(mvsnet_scene) / "images"
        photos = {}
        if folder.is_dir():
            photos = {p.name: p for p in list_images(folder) if p.stem.isdigit()}
    else:
        from .sfm import run as sfm

        if images_dir is None:
            raise RaymvsError("an image folder is needed (or an MVSNet scene)")
        folder = Path(images_dir)
        if colmap_model is not None:
            names = sfm.registered_image_names(colmap_model)
            photos = {name: folder / name for name in names}
        else:
            photos = sfm.list_photos(folder)
    if masks_dir.is_dir() and folder.is_dir():
        if masks_dir.resolve() == folder.resolve():
            raise RaymvsError(f"{masks_dir}: the masks folder is the photo folder; use another")
        if mvsnet_scene is None and _inside(masks_dir, folder):
            raise RaymvsError(
                f"{masks_dir}: the masks folder is inside the photo folder {folder}, whose "
                "images SfM searches recursively; move it out"
            )
    return check_masks(masks_dir, photos)


# ---- stage 1: cameras, depth ranges, source views -------------------------------------------
def prepare_views(
    images_dir: str | os.PathLike | None,
    work_dir: str | os.PathLike,
    config: ReconstructConfig,
    colmap_model: str | os.PathLike | None = None,
    mvsnet_scene: str | os.PathLike | None = None,
    overwrite: bool = False,
    device: str = "cpu",
    progress: ProgressFn = no_progress,
    masks: dict[str, Path] | None = None,
    sfm_inputs: dict | None = None,
) -> PreparedViews:
    """Cameras (SfM, COLMAP model or MVSNet scene), depth ranges and source views.

    Writes ``work/pairs.txt`` and ``work/views.json``; with ``masks`` (:func:`input_masks`),
    each view's mask in its geometry into ``work/input_masks`` (SfM also extracts no features
    where they are zero). ``sfm_inputs``: more identity of the photos for the SfM cache (a
    clip's frames).
    """
    work_dir = Path(work_dir)
    mask_dir = work_dir / VIEW_MASKS
    num_src = ranked_neighbours(config)
    if mvsnet_scene is not None:
        from .io.scene import load_mvsnet_scene

        scene = load_mvsnet_scene(mvsnet_scene)
        vs = config.view_selection
        pairs = {
            i: prune_sources(scene.pairs.get(i, []), num_src, vs.min_relative_score)
            for i in range(len(scene.views))
        }
        names = [v.name for v in scene.views]
        prepared = PreparedViews(
            scene.views, pairs, names, gt_depth_paths=scene.gt_depth_paths, source="mvsnet-scene"
        )
        if masks:
            prepared.masks = view_masks_of_photos(scene.views, masks, mask_dir)
    else:
        from .sfm import run as sfm

        if images_dir is None:
            raise RaymvsError("an image folder is needed (or an MVSNet scene)")
        if colmap_model is not None:
            undistorted = work_dir / "colmap_model" / "dense"
            result = sfm.load_colmap_model(colmap_model, images_dir, undistorted)
            source = "colmap-model"
            distorted_model = Path(colmap_model)
        else:
            result = sfm.run_sfm(
                images_dir,
                work_dir,
                replace(config.sfm, undistort_max_size=config.depth.max_size),
                overwrite,
                device,
                progress,
                masks=masks,
                inputs=sfm_inputs,
            )
            source = "sfm"
            distorted_model = work_dir / "sfm" / "sparse"
        view_masks: dict[str, Path] = {}
        if masks:
            undistorted_model = None if result.model_dir == distorted_model else result.model_dir
            view_masks = sfm.undistort_masks(
                distorted_model, undistorted_model, images_dir, masks, mask_dir, progress
            )
        views = with_depth_ranges(result.views, result.points, config.depth_range)
        pairs = select_views(
            views, result.points, config.view_selection.with_overrides(num_src=num_src)
        )
        prepared = PreparedViews(
            views,
            pairs,
            result.registered,
            result.unregistered,
            result.skipped,
            source=source,
            masks=view_masks,
        )
    write_pair(work_dir / "pairs.txt", prepared.pairs)
    atomic_write_text(work_dir / "views.json", views_to_json(prepared))
    return prepared


def views_to_json(prepared: PreparedViews) -> str:
    extra = {"masks": {k: str(p) for k, p in prepared.masks.items()}} if prepared.masks else {}
    views = [
        {
            "name": v.name,
            "image": None if v.image_path is None else str(v.image_path),
            "width": v.width,
            "height": v.height,
            "K": v.K.tolist(),
            "cam_from_world": v.cam_from_world.tolist(),
            "depth_min": v.depth_min,
            "depth_max": v.depth_max,
        }
        for v in prepared.views
    ]
    return (
        json.dumps(
            {
                "source": prepared.source,
                "views": views,
                "pairs": {str(i): [[j, s] for j, s in p] for i, p in prepared.pairs.items()},
                "gt_depths": {str(i): str(p) for i, p in prepared.gt_depth_paths.items()},
                "registered": prepared.registered,
                "unregistered": prepared.unregistered,
                "skipped": prepared.skipped,
                **extra,
            },
            indent=1,
        )
        + "\n"
    )


def load_prepared(work_dir: str | os.PathLike) -> PreparedViews:
    """The views of a previous run from ``work/views.json``."""
    path = Path(work_dir) / "views.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        views = [
            View(
                d["name"],
                None if d["image"] is None else Path(d["image"]),
                np.array(d["K"]),
                np.array(d["cam_from_world"]),
                d["width"],
                d["height"],
                d["depth_min"],
                d["depth_max"],
            )
            for d in data["views"]
        ]
        pairs = {int(i): [(int(j), float(s)) for j, s in p] for i, p in data["pairs"].items()}
        gt = {int(i): Path(p) for i, p in data.get("gt_depths", {}).items()}
        masks = {str(k): Path(p) for k, p in data.get("masks", {}).items()}
    except FileNotFoundError:
        raise RaymvsError(f"{path}: not found (is {work_dir} a raymvs work folder?)") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RaymvsError(f"{path}: unreadable work-folder index ({exc})") from None
    return PreparedViews(
        views,
        pairs,
        data.get("registered", []),
        data.get("unregistered", []),
        data.get("skipped", []),
        gt,
        data.get("source", "sfm"),
        masks,
    )


# ---- the whole pipeline ---------------------------------------------------------------------
class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t0


def reconstruct(
    images_dir: str | os.PathLike | None,
    out_ply: str | os.PathLike,
    work_dir: str | os.PathLike,
    config: ReconstructConfig,
    weights: str | os.PathLike | None = None,
    device: str = "auto",
    colmap_model: str | os.PathLike | None = None,
    mvsnet_scene: str | os.PathLike | None = None,
    overwrite: bool = False,
    predictor: Predictor | None = None,
    progress: ProgressFn = no_progress,
    masks_dir: str | os.PathLike | None = None,
    fps: float = 2.0,
    max_frames: int = 200,
    executor: str = "local",
    ray_address: str | None = None,
    cpus_per_task: int = 1,
) -> RunSummary:
    """Photos (or cameras) -> fused coloured point cloud ``out_ply``.

    Args:
        images_dir: photo folder (with ``colmap_model``: the model's images), or a video
            (its sharpest frames, ``fps`` per second and at most ``max_frames``, become the
            photos; matched sequentially); None with ``mvsnet_scene``.
        out_ply: output point cloud (written atomically at the end).
        work_dir: cache / inspection folder (see the module docstring).
        config: pipeline configuration (``config.preset(...)``).
        weights: RayMVSNet weights file (None = shipped default).
        device: "auto", "cpu" or "cuda".
        colmap_model: use this COLMAP model instead of running SfM.
        mvsnet_scene: use this MVSNet scene's cams and pair.txt instead of SfM.
        overwrite: recompute cached SfM and depth maps.
        predictor: depth predictor (default: RayMVSNet with ``weights``); see depth.Predictor.
        progress: progress callback.
        masks_dir: one mask per photo (:mod:`raymvs_cli.io.masks`): masked pixels get no SfM
            features and no depth, so they are never fused.
        fps, max_frames: frames taken from a video (:func:`raymvs_cli.io.video.extract_frames`).
        executor: where the per-view depth and filter tasks run (:mod:`raymvs_cli.mvs.executors`):
            "local" (this process) or "ray" (a Ray cluster, the extra ``raymvs[ray]``; the
            work folder must be on storage every node sees).
        ray_address: with "ray": the cluster to join (None: ``RAY_ADDRESS``, else a Ray
            instance started for the run on this machine; an initialised Ray is used as is).
        cpus_per_task: with "ray": CPUs per depth worker (its torch threads) on a cluster
            without GPUs.
    Raises:
        RaymvsError: bad input (bad masks included), unwritable output or an executor that
            cannot run (checked before the long work).
    """
    from .io.video import MIN_FRAMES, check_video, is_video

    runner = make_executor(executor, ray_address, cpus_per_task)
    out_ply, work_dir = Path(out_ply), Path(work_dir)
    check_writable(out_ply, "output point cloud")
    check_writable(work_dir, "work folder", is_dir=True)
    video = None
    if images_dir is not None and Path(images_dir).is_file():
        if Path(images_dir).suffix.lower() in IMAGE_EXTENSIONS:
            raise RaymvsError(
                f"{images_dir}: a single photo; IMAGES is a folder of photos or a video"
            )
        if not is_video(images_dir):
            raise RaymvsError(f"{images_dir}: not a video")
        if colmap_model is not None:
            raise RaymvsError(f"{images_dir}: a video cannot be used with a COLMAP model")
        if masks_dir is not None:
            raise RaymvsError(
                f"{images_dir}: masks cannot be used with a video (there are no photo names "
                "to match them to)"
            )
        if not fps > 0:
            raise RaymvsError(f"fps must be positive, got {fps:g}")
        if max_frames < MIN_FRAMES:
            raise RaymvsError(f"max_frames must be at least {MIN_FRAMES}, got {max_frames}")
        video, images_dir = Path(images_dir), None
        check_video(video)
    photo_masks = None
    if masks_dir is not None:
        photo_masks = input_masks(images_dir, masks_dir, colmap_model, mvsnet_scene)
    with folder_lock(work_dir, "work folder"):
        return _reconstruct(
            images_dir,
            out_ply,
            work_dir,
            config,
            weights,
            device,
            colmap_model,
            mvsnet_scene,
            overwrite,
            predictor,
            progress,
            photo_masks,
            masks_dir,
            (video, fps, max_frames),
            runner,
        )


def make_executor(name: str, ray_address: str | None = None, cpus_per_task: int = 1):
    """The executor called ``name`` (see :data:`raymvs_cli.mvs.executors.EXECUTORS`).

    Raises:
        RaymvsError: an unknown name, or "ray" without Ray installed (the extra's name).
    """
    if name == "local":
        return LocalExecutor()
    if name == "ray":
        from .mvs.distributed import RayExecutor

        return RayExecutor(ray_address, cpus_per_task)
    raise RaymvsError(f"unknown executor {name!r}; expected one of {', '.join(EXECUTORS)}")


def _reconstruct(
    images_dir,
    out_ply: Path,
    work_dir: Path,
    config: ReconstructConfig,
    weights,
    device: str,
    colmap_model,
    mvsnet_scene,
    overwrite: bool,
    predictor: Predictor | None,
    progress: ProgressFn,
    photo_masks: dict[str, Path] | None = None,
    masks_dir=None,
    clip: tuple[Path | None, float, int] = (None, 2.0, 200),
    runner=None,
) -> RunSummary:
    """:func:`reconstruct` with the work folder locked."""
    timer = _Timer()
    video, fps, max_frames = clip
    runner = LocalExecutor() if runner is None else runner
    local = isinstance(runner, LocalExecutor)
    # SfM runs here; the depth tasks run here too, or on a cluster's workers, which choose
    # their device from the request (a GPU on the workers, none here: "cuda" is theirs)
    dev = resolve_device(device if local or device != "cuda" else "auto")
    task_device = dev if local else device
    fingerprint: dict[str, Any] = {"predictor": "supplied by the caller"}
    if predictor is not None:
        make_predictor = functools.partial(supplied_predictor, predictor)
    else:
        options = predictor_options(config)
        if local:
            with timer("load weights"):
                predictor = default_predictor(weights, dev, **options)
            make_predictor = functools.partial(supplied_predictor, predictor)
        else:  # each worker loads the weights once; a bad file is an error before any work
            from .weights import read_weights_file

            if weights is not None:
                read_weights_file(weights)
                weights = Path(weights).resolve()  # the workers' current folder is not ours
            make_predictor = functools.partial(default_predictor, weights, **options)
        fingerprint = {"weights_sha256": weights_digest(weights), **options}
    work_dir.mkdir(parents=True, exist_ok=True)
    sfm_inputs = None
    if video is not None:
        from .io.video import extract_frames, frames_identity

        images_dir = work_dir / "frames"
        with timer("frames"):
            extract_frames(video, images_dir, fps, max_frames, progress)
        sfm_inputs = {"frames": frames_identity(images_dir)}
        # frames of a clip overlap with their neighbours in time: sequential matching
        config = config.with_overrides(exhaustive_max_images=0)

    with timer("cameras"):
        prepared = prepare_views(
            images_dir,
            work_dir,
            config,
            colmap_model,
            mvsnet_scene,
            overwrite,
            dev,
            progress,
            photo_masks,
            sfm_inputs,
        )
    views = prepared.views
    sources = {
        i: [j for j, _ in p[: config.view_selection.num_src]] for i, p in prepared.pairs.items()
    }
    checks = {i: [j for j, _ in p[: ranked_neighbours(config)]] for i, p in prepared.pairs.items()}
    work = ViewWork(
        views,
        sources,
        checks,
        work_dir / "depth",
        work_dir / "masks",
        config,
        fingerprint,
        prepared.masks or None,
        overwrite,
    )
    result = runner.run(work, make_predictor, task_device, progress, timer)
    stats, points_per_view, clouds = result.stats, result.points_per_view, result.clouds
    with timer("fusion"):
        n_points = fuse_views(clouds, out_ply, config.fusion)
    log.info("wrote %s: %d points from %d views", out_ply, n_points, len(clouds))
    if n_points == 0:
        log.warning(
            "no point survived filtering (confidence >= %g and %d consistent views); the "
            "depth maps and masks in %s show where it failed",
            config.filter.conf_threshold,
            config.filter.min_consistent,
            work_dir,
        )
    views_fused = sum(1 for n in points_per_view.values() if n > 0)
    with timer("report"):
        report = _report(
            work_dir,
            prepared,
            images_dir,
            points_per_view,
            out_ply if n_points else None,
            [
                f"raymvs reconstruct: {out_ply.name}",
                f"{n_points:,} points from {views_fused} of {len(views)} views",
                *_report_lines(prepared, masks_dir, video, images_dir),
                "times: " + ", ".join(f"{k} {v:.1f} s" for k, v in timer.seconds.items()),
            ],
        )
    summary = RunSummary(
        out_ply=str(out_ply),
        work_dir=str(work_dir),
        source=prepared.source,
        registered=prepared.registered,
        unregistered=prepared.unregistered,
        skipped_images=prepared.skipped,
        views=len(views),
        views_fused=views_fused,
        points=n_points,
        points_per_view=points_per_view,
        depth_computed=len(stats.computed),
        depth_cached=len(stats.cached),
        timings={k: round(v, 3) for k, v in timer.seconds.items()},
        config=config.to_dict(),
        report=None if report is None else str(report),
        masks=None if masks_dir is None else str(masks_dir),
        video=None if video is None else str(video),
    )
    atomic_write_text(work_dir / "summary.json", summary.to_json())
    return summary


def _report_lines(prepared: PreparedViews, masks_dir, video, images_dir) -> list[str]:
    """The contact sheet's summary lines on the cameras, masks and video."""
    lines = []
    if prepared.source == "sfm":
        n = len(prepared.registered) + len(prepared.unregistered)
        lines.append(f"cameras: SfM, {len(prepared.registered)} of {n} photos registered")
    else:
        lines.append(f"cameras: {prepared.source}")
    if prepared.unregistered:
        shown = ", ".join(prepared.unregistered[:4])
        more = (
            f" and {len(prepared.unregistered) - 4} more" if len(prepared.unregistered) > 4 else ""
        )
        lines.append(f"not registered: {shown}{more}")
    if prepared.skipped:
        lines.append(f"unreadable: {len(prepared.skipped)} photo(s)")
    if masks_dir is not None:
        lines.append(f"masks: {masks_dir}")
    if video is not None:
        n_frames = len(list(Path(images_dir).glob("frame_*.jpg")))
        lines.append(f"video: {Path(video).name}, {n_frames} frames")
    return lines


def _report(work_dir, prepared, images_dir, points_per_view, cloud_ply, lines) -> Path | None:
    """``work/report.png`` (:func:`raymvs_cli.report.make_report`); None, with a warning, when
    it cannot be made (the cloud is written by then: a failed report does not fail the run)."""
    from .io.ply import read_ply
    from .report import make_report

    unregistered = {}
    if images_dir is not None:
        unregistered = {name: Path(images_dir) / name for name in prepared.unregistered}
    try:
        cloud = read_ply(cloud_ply) if cloud_ply is not None else None
        return make_report(
            work_dir,
            prepared.views,
            points_per_view,
            unregistered,
            cloud,
            lines,
            prepared.masks,
        )
    except (RaymvsError, ValueError, cv2.error) as exc:
        log.warning("no report.png: %s", exc)
        return None
