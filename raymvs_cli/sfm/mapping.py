"""Incremental mapping: COLMAP's mapper on the matched database, the principal points after it.

:func:`map_images` is a native stage (:mod:`raymvs_cli.sfm.native` runs it in a child process):
it maps, keeps the model with the most registered images, optionally refines the principal
points (:func:`refine_principal_points`) and writes the model. With ``seed >= 0`` the mapper is
seeded and runs on one thread, so the same matches give the same model.

``config`` is an :class:`~raymvs_cli.config.SfMConfig` or any object with its attributes.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pycolmap

from ..core.errors import RaymvsError
from ..core.progress import ProgressFn, no_progress
from ..core.threads import colmap_threads
from .colmap import num_registered, posed_images
from .photos import MIN_IMAGES

if TYPE_CHECKING:
    from ..config import SfMConfig

log = logging.getLogger(__name__)

MAX_PRINCIPAL_SHIFT = 0.04
"""The final bundle adjustment's principal points are kept only if none moved by more than this
share of its image's long side (a photo cropped off-centre rarely goes further). A walk around
an object at one height leaves the vertical coordinate unconstrained: on such a test rig it
drifts by a quarter of the image, the focal length with it."""


def mapping_options(config: SfMConfig) -> pycolmap.IncrementalPipelineOptions:
    """COLMAP's incremental mapping options for ``config``."""
    options = pycolmap.IncrementalPipelineOptions()
    options.min_model_size = MIN_IMAGES
    # with a seed, one thread: multi-threaded bundle adjustment sums in a varying order, and
    # one flipped decision (a point kept or not) changes the whole model; on 49 views one
    # thread maps as fast
    options.num_threads = 1 if config.seed >= 0 else colmap_threads(config.num_threads)
    if config.seed >= 0:
        options.random_seed = config.seed
    options.ba_global_frames_ratio = config.global_ba_growth
    options.ba_global_points_ratio = config.global_ba_growth
    options.ba_refine_principal_point = config.refine_principal_point == "mapping"
    return options


def final_adjustment_options(config: SfMConfig) -> pycolmap.BundleAdjustmentOptions:
    """Options of the global bundle adjustment after mapping (``refine_principal_point`` =
    "final"): every camera's focal length, distortion and principal point with the poses and
    points; one thread with a seed, as the mapper."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = True
    options.refine_extra_params = True
    options.refine_principal_point = True
    options.print_summary = False
    options.ceres.solver_options.num_threads = (
        1 if config.seed >= 0 else colmap_threads(config.num_threads)
    )
    return options


def refine_principal_points(rec, config: SfMConfig):
    """One global bundle adjustment of ``rec`` that also moves the principal points (the
    mapper keeps them at the image centre, where a few views of a growing model cannot pin
    them; the whole model may). Returns the adjusted model, or ``rec`` unchanged when a
    principal point moved further than :data:`MAX_PRINCIPAL_SHIFT` allows (ill-posed)."""
    adjusted = pycolmap.Reconstruction(rec)
    pycolmap.bundle_adjustment(adjusted, final_adjustment_options(config))
    worst = 0.0
    for cid, cam in adjusted.cameras.items():
        old = rec.cameras[cid]
        shift = np.hypot(
            cam.principal_point_x - old.principal_point_x,
            cam.principal_point_y - old.principal_point_y,
        )
        worst = max(worst, shift / max(cam.width, cam.height))
        log.info(
            "SfM: camera %d's principal point (%.1f, %.1f) -> (%.1f, %.1f) px, focal %.1f -> %.1f",
            cid,
            old.principal_point_x,
            old.principal_point_y,
            cam.principal_point_x,
            cam.principal_point_y,
            old.mean_focal_length(),
            cam.mean_focal_length(),
        )
    if worst > MAX_PRINCIPAL_SHIFT:
        log.warning(
            "SfM: the principal point is not determined by these views (it moved by %.0f %% of "
            "the image); kept at the image centre",
            100 * worst,
        )
        return rec
    return adjusted


def no_model_error(images_dir: str | os.PathLike, sfm_dir: str | os.PathLike) -> RaymvsError:
    """The error of a mapping that found no model at all."""
    return RaymvsError(
        f"{images_dir}: SfM registered no images (no initial image pair found; are the "
        f"photos overlapping and textured? COLMAP log: {sfm_dir})"
    )


def map_images(
    database: str | os.PathLike,
    images_dir: str | os.PathLike,
    sfm_dir: str | os.PathLike,
    config: SfMConfig,
    num_images: int,
    out_dir: str | os.PathLike,
    required: bool = True,
    refine: bool = False,
    progress: ProgressFn = no_progress,
) -> list[str] | None:
    """Incremental mapping; the model with the most registered images, its principal points
    refined with ``refine``, is written to ``out_dir`` (every model COLMAP found goes to
    ``sfm_dir/models``).

    Returns:
        the names of the registered images, sorted; None when there is no model and not
        ``required``.
    Raises:
        RaymvsError: no model when ``required``.
    """
    sfm_dir, out_dir = Path(sfm_dir), Path(out_dir)
    models_dir = sfm_dir / "models"
    if models_dir.exists():
        shutil.rmtree(models_dir)
    models_dir.mkdir(parents=True)
    registered = [0]
    task = "SfM: registering images"
    progress(task, 0, num_images)

    def on_first_pair() -> None:
        registered[0] = 2
        progress(task, registered[0], num_images)

    def on_next_image() -> None:
        registered[0] = min(registered[0] + 1, num_images)
        progress(task, registered[0], num_images)

    models = pycolmap.incremental_mapping(
        str(database),
        str(images_dir),
        str(models_dir),
        options=mapping_options(config),
        initial_image_pair_callback=on_first_pair,
        next_image_callback=on_next_image,
    )
    if not models:
        if not required:
            return None
        raise no_model_error(images_dir, sfm_dir)
    best = max(models.values(), key=num_registered)
    progress(task, num_images, num_images)
    log.info(
        "SfM: %d model(s); the largest has %d of %d images and %d points",
        len(models),
        num_registered(best),
        num_images,
        best.num_points3D(),
    )
    if refine:
        progress("SfM: refining principal points", 0, None)
        best = refine_principal_points(best, config)
        progress("SfM: refining principal points", 1, 1)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    best.write(str(out_dir))
    return [img.name for img in posed_images(best)]
