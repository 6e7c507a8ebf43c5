"""COLMAP models -> raymvs views: :class:`SfMResult`, the conversion, existing COLMAP models.

:func:`views_from_reconstruction` converts a pinhole model once to
:class:`~raymvs_cli.core.types.View` (COLMAP's principal point is shifted by -0.5: raymvs puts
pixel centres at integer coordinates) and :class:`~raymvs_cli.core.sparse.SparsePoints`.
:func:`load_colmap_model` reads an existing COLMAP model instead of running SfM
(``--colmap-model``), undistorting its photos when its cameras are not pinhole.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import RaymvsError
from ..core.sparse import SparsePoints
from ..core.types import View
from .colmap import PINHOLE_MODELS, accessor, posed_images, read_model
from .photos import MIN_IMAGES, photo_names, view_name

log = logging.getLogger(__name__)


@dataclass
class SfMResult:
    """Calibrated views and sparse points.

    Attributes:
        views: undistorted pinhole views sorted by image name; ``image_path`` points at the
            undistorted photo.
        points: sparse points observed by the views (view indices = positions in ``views``).
        registered: input image names (relative paths) that got a pose.
        unregistered: input image names SfM could not register.
        skipped: input image names that could not be read.
        model_dir: the undistorted COLMAP model (``cameras.bin`` ...).
    """

    views: list[View]
    points: SparsePoints
    registered: list[str]
    unregistered: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    model_dir: Path | None = None


def views_from_reconstruction(
    rec, images_dir: str | os.PathLike
) -> tuple[list[View], SparsePoints, list[str]]:
    """Convert a pinhole pycolmap reconstruction, once, to views and sparse points.

    Args:
        rec: ``pycolmap.Reconstruction`` whose cameras are PINHOLE / SIMPLE_PINHOLE.
        images_dir: folder holding the model's images (``image_path = images_dir / name``).
    Returns:
        views (sorted by image name), sparse points, and the COLMAP names of the views.
    """
    images_dir = Path(images_dir)
    views, names, index_of = [], [], {}
    for i, img in enumerate(posed_images(rec)):
        cam = rec.cameras[img.camera_id]
        if cam.model_name not in PINHOLE_MODELS:
            raise RaymvsError(
                f"image {img.name}: camera model {cam.model_name} is not pinhole (undistort first)"
            )
        K = np.array(cam.calibration_matrix(), dtype=np.float64)
        K[0, 2] -= 0.5  # COLMAP: first pixel centre at (0.5, 0.5); raymvs: (0, 0)
        K[1, 2] -= 0.5
        T = np.eye(4)
        T[:3, :4] = np.asarray(accessor(img.cam_from_world).matrix())
        views.append(View(view_name(img.name), images_dir / img.name, K, T, cam.width, cam.height))
        names.append(img.name)
        index_of[img.image_id] = i
    xyz, rgb, obs_p, obs_v = [], [], [], []
    for p, point in enumerate(rec.points3D.values()):
        xyz.append(point.xyz)
        rgb.append(point.color)
        seen = {index_of[e.image_id] for e in point.track.elements if e.image_id in index_of}
        obs_p.extend([p] * len(seen))
        obs_v.extend(sorted(seen))
    if xyz:
        points = SparsePoints(np.array(xyz), np.array(obs_p), np.array(obs_v), np.array(rgb))
    else:
        points = SparsePoints.empty()
    return views, points, names


def registered_image_names(model_dir: str | os.PathLike) -> list[str]:
    """Names of the images with a pose in a COLMAP model (RaymvsError if unreadable)."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise RaymvsError(f"{model_dir}: COLMAP model folder not found")
    return [img.name for img in posed_images(read_model(model_dir))]


def photo_sizes(work_dir: str | os.PathLike) -> dict[str, tuple[int, int]]:
    """``{view name: (width, height)}`` of the photos of a work folder's SfM model (its cameras
    before undistortion, which may also have scaled them: ``SfMConfig.undistort_max_size``);
    {} when the folder has no SfM model."""
    sparse = Path(work_dir) / "sfm" / "sparse"
    if not (sparse / "images.bin").is_file() and not (sparse / "images.txt").is_file():
        return {}
    rec = read_model(sparse)
    return {
        view_name(img.name): (
            int(rec.cameras[img.camera_id].width),
            int(rec.cameras[img.camera_id].height),
        )
        for img in rec.images.values()
    }


def check_images_exist(views: list[View], what: str) -> None:
    """RaymvsError naming the first view whose image file is missing."""
    missing = [v.image_path for v in views if v.image_path is None or not v.image_path.is_file()]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise RaymvsError(f"{missing[0]}: image of the {what} not found{more}")


def load_sfm_result(images_dir: Path, sfm_dir: Path) -> SfMResult:
    """The result of a finished SfM run in ``sfm_dir`` (``sfm.json``, ``dense/``); warns when
    the photo folder changed since."""
    record = json.loads((sfm_dir / "sfm.json").read_text())
    model_dir = sfm_dir / "dense" / "sparse"
    views, points, _ = views_from_reconstruction(
        read_model(model_dir), sfm_dir / "dense" / "images"
    )
    check_images_exist(views, "SfM result")
    if images_dir.is_dir():
        now = set(photo_names(images_dir))
        before = set(record["images"]) | set(record["skipped"])
        if now != before:
            log.warning(
                "%s changed since SfM ran (%d added, %d removed); reusing the cached SfM - "
                "rerun with --overwrite to redo it",
                images_dir,
                len(now - before),
                len(before - now),
            )
    log.info("reusing SfM from %s (%d views)", sfm_dir, len(views))
    return SfMResult(
        views, points, record["registered"], record["unregistered"], record["skipped"], model_dir
    )


def load_colmap_model(
    model_dir: str | os.PathLike,
    images_dir: str | os.PathLike,
    undistort_dir: str | os.PathLike | None = None,
) -> SfMResult:
    """Views and sparse points of an existing COLMAP model (text or binary).

    Args:
        model_dir: folder with ``cameras``/``images``/``points3D`` (``.bin`` or ``.txt``).
        images_dir: folder with the model's images (names as in the model).
        undistort_dir: where to write undistorted images when the cameras are not pinhole.
    Raises:
        RaymvsError: unreadable model, missing images, fewer than 3 registered images,
            distorted cameras without ``undistort_dir``.
    """
    model_dir, images_dir = Path(model_dir), Path(images_dir)
    if not model_dir.is_dir():
        raise RaymvsError(f"{model_dir}: COLMAP model folder not found")
    rec = read_model(model_dir)
    registered = sorted(img.name for img in rec.images.values() if accessor(img.has_pose))
    unregistered = sorted(img.name for img in rec.images.values() if not accessor(img.has_pose))
    for name in registered:
        if not (images_dir / name).is_file():
            raise RaymvsError(f"{images_dir / name}: image of the COLMAP model not found")
    distorted = sorted(
        {c.model_name for c in rec.cameras.values() if c.model_name not in PINHOLE_MODELS}
    )
    if distorted:
        if undistort_dir is None:
            raise RaymvsError(
                f"{model_dir}: cameras are {', '.join(distorted)}, not pinhole; "
                "undistortion needs a work folder"
            )
        from .native import run_stage
        from .undistort import check_undistort_space

        undistort_dir = Path(undistort_dir)
        log.info("undistorting %d images (%s cameras)", len(registered), ", ".join(distorted))
        check_undistort_space(undistort_dir, images_dir, registered, 0)
        model_dir = Path(
            run_stage(
                "undistort",
                undistort_dir.parent,
                model_dir=model_dir,
                images_dir=images_dir,
                out_dir=undistort_dir,
            )
        )
        images_dir = undistort_dir / "images"
        rec = read_model(model_dir)
    views, points, _ = views_from_reconstruction(rec, images_dir)
    if len(views) < MIN_IMAGES:
        raise RaymvsError(
            f"{model_dir}: the model has {len(views)} registered image(s); need {MIN_IMAGES}"
        )
    check_images_exist(views, "COLMAP model")
    return SfMResult(views, points, registered, unregistered, [], model_dir)
