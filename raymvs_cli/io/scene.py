"""The MVSNet scene layout: load it into a :class:`~raymvs_cli.core.types.Scene`, or write one.

Layout (as in MVSNet's DTU / Tanks&Temples test sets)::

    root/images/{id:08d}.jpg|png     photos (any integer stem: 00000000.jpg, 000.png, 12.png)
    root/cams/{id:08d}_cam.txt       MVSNet camera files (K for the stored image)
    root/pair.txt                    source views per reference view, by id
    root/depths/{id:08d}.pfm         optional GT depth, float32, 0 = no surface
    root/gt/points.ply               optional GT point cloud
    root/gt/meta.json                optional metadata of the GT (e.g. synthetic scene parameters)

Views and ``pair.txt`` are matched by integer id; :class:`Scene` stores views sorted by id and
``pairs`` by view *index* (position in ``Scene.views``).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..core.errors import RaymvsError
from ..core.types import Scene, View
from .atomic import atomic_write_text
from .images import image_size, list_images, write_image
from .mvsnet import MVSNetCam, read_cam, read_pair, write_cam, write_pair
from .pfm import write_pfm

logger = logging.getLogger(__name__)

# A cam whose principal point implies an image size this far off the real one gets a warning.
_SIZE_MISMATCH_TOL = 0.2


def _cam_path(root: Path, view_id: int, stem: str) -> Path | None:
    for name in (f"{view_id:08d}_cam.txt", f"{stem}_cam.txt"):
        candidate = root / "cams" / name
        if candidate.is_file():
            return candidate
    return None


def load_mvsnet_scene(
    root: str | os.PathLike, interval_scale: float = 1.0, default_depth_num: int = 192
) -> Scene:
    """Load a scene in the MVSNet layout.

    Args:
        root: scene folder with ``images/``, ``cams/`` and ``pair.txt``.
        interval_scale: scales the cam files' depth interval when the depth range is derived
            from ``depth_min depth_interval`` (MVSNet uses 1.06 on DTU).
        default_depth_num: hypothesis count used for that derivation when the cam file gives
            none (MVSNet: 192).
    Returns:
        Scene with views sorted by id (name = image stem, size read from the image header,
        K and cam_from_world as in the cam file, depth range from the cam file), pairs by view
        index, and GT depth paths for views that have ``depths/{id:08d}.pfm``.
    Raises:
        RaymvsError: missing folders, ``pair.txt`` or cam files, malformed files, duplicate ids.
    """
    root = Path(root)
    if not root.is_dir():
        raise RaymvsError(f"{root}: scene folder not found")
    images_dir = root / "images"
    if not images_dir.is_dir():
        raise RaymvsError(f"{root}: no images/ folder (expected the MVSNet scene layout)")
    pair_path = root / "pair.txt"
    if not pair_path.is_file():
        raise RaymvsError(f"{pair_path}: pair file not found (the MVSNet layout needs pair.txt)")

    by_id: dict[int, Path] = {}
    for image_path in list_images(images_dir):
        try:
            view_id = int(image_path.stem)
        except ValueError:
            logger.warning("%s: skipped (MVSNet image names must be integer ids)", image_path)
            continue
        if view_id in by_id:
            raise RaymvsError(f"{image_path}: view id {view_id} also used by {by_id[view_id].name}")
        by_id[view_id] = image_path
    if not by_id:
        raise RaymvsError(f"{images_dir}: no images named by integer id (e.g. 00000000.jpg)")

    views: list[View] = []
    ids = sorted(by_id)
    for view_id in ids:
        image_path = by_id[view_id]
        cam_path = _cam_path(root, view_id, image_path.stem)
        if cam_path is None:
            raise RaymvsError(
                f"{root / 'cams' / f'{view_id:08d}_cam.txt'}: camera file not found "
                f"for image {image_path.name}"
            )
        cam = read_cam(cam_path)
        width, height = image_size(image_path)
        implied_w, implied_h = 2.0 * cam.K[0, 2] + 1.0, 2.0 * cam.K[1, 2] + 1.0
        if (
            abs(implied_w - width) > _SIZE_MISMATCH_TOL * width
            or abs(implied_h - height) > _SIZE_MISMATCH_TOL * height
        ):
            logger.warning(
                "%s: principal point (%.1f, %.1f) implies about %dx%d pixels but %s is %dx%d; "
                "using K as written",
                cam_path,
                cam.K[0, 2],
                cam.K[1, 2],
                round(implied_w),
                round(implied_h),
                image_path.name,
                width,
                height,
            )
        dmin, dmax = cam.depth_range(default_depth_num, interval_scale)
        views.append(cam.view(image_path.stem, image_path, width, height, (dmin, dmax)))

    index_of = {view_id: i for i, view_id in enumerate(ids)}
    pairs: dict[int, list[tuple[int, float]]] = {}
    dropped = 0
    for ref_id, sources in read_pair(pair_path).items():
        if ref_id not in index_of:
            dropped += 1
            continue
        kept = [(index_of[s], score) for s, score in sources if s in index_of and s != ref_id]
        dropped += len(sources) - len(kept)
        pairs[index_of[ref_id]] = kept
    if dropped:
        logger.warning(
            "%s: %d entries refer to views without an image; ignored", pair_path, dropped
        )
    missing = [views[i].name for i in range(len(views)) if i not in pairs]
    if missing:
        logger.warning(
            "%s: no entry for %d view(s) (%s); they get no source views",
            pair_path,
            len(missing),
            ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else ""),
        )

    gt_depth_paths = {}
    for view_id, i in index_of.items():
        depth_path = root / "depths" / f"{view_id:08d}.pfm"
        if depth_path.is_file():
            gt_depth_paths[i] = depth_path
    return Scene(views=views, pairs=pairs, root=root, gt_depth_paths=gt_depth_paths)


def gt_points_path(root: str | os.PathLike) -> Path | None:
    """``root/gt/points.ply`` if the scene has a GT point cloud."""
    path = Path(root) / "gt" / "points.ply"
    return path if path.is_file() else None


def read_gt_meta(root: str | os.PathLike) -> dict | None:
    """The content of ``root/gt/meta.json``, or None when absent."""
    path = Path(root) / "gt" / "meta.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise RaymvsError(f"{path}: cannot read GT metadata ({exc})") from exc


def write_gt_meta(root: str | os.PathLike, meta: dict) -> None:
    """Write ``root/gt/meta.json`` atomically."""
    atomic_write_text(Path(root) / "gt" / "meta.json", json.dumps(meta, indent=2) + "\n")


def view_to_cam(view: View, depth_num: int = 192) -> MVSNetCam:
    """The MVSNet cam of ``view``: depth_interval = (dmax - dmin) / (depth_num - 1)."""
    if not 0 < view.depth_min < view.depth_max:
        raise ValueError(
            f"view {view.name}: need 0 < depth_min < depth_max, got "
            f"{view.depth_min}, {view.depth_max}"
        )
    interval = (view.depth_max - view.depth_min) / (depth_num - 1)
    return MVSNetCam(
        view.cam_from_world, view.K, view.depth_min, interval, depth_num, view.depth_max
    )


def write_mvsnet_scene(
    root: str | os.PathLike,
    views: Sequence[View],
    images: Sequence[np.ndarray],
    pairs: dict[int, list[tuple[int, float]]],
    depths: Sequence[np.ndarray] | None = None,
    depth_num: int = 192,
    image_format: str = "png",
) -> None:
    """Write a scene in the MVSNet layout, every file atomically.

    View ``i`` gets id ``i``: ``images/{i:08d}.{image_format}``, ``cams/{i:08d}_cam.txt`` (all
    four depth numbers, ``depth_interval = (dmax - dmin) / (depth_num - 1)``) and optionally
    ``depths/{i:08d}.pfm``.

    Args:
        views: cameras; K must be for the given image size; depth range must be set.
        images: uint8 (H, W, 3) RGB per view, matching ``views[i].width/height``.
        pairs: ``{ref index: [(src index, score), ...]}``.
        depths: optional float32 (H, W) GT depth per view, 0 = no surface.
        image_format: ``"png"`` (lossless, default) or ``"jpg"``.
    """
    root = Path(root)
    if len(images) != len(views):
        raise ValueError(f"write_mvsnet_scene: {len(views)} views but {len(images)} images")
    if depths is not None and len(depths) != len(views):
        raise ValueError(f"write_mvsnet_scene: {len(views)} views but {len(depths)} depths")
    if image_format not in ("png", "jpg"):
        raise ValueError(
            f"write_mvsnet_scene: image_format must be 'png' or 'jpg', got {image_format!r}"
        )
    for ref, sources in pairs.items():
        if not 0 <= ref < len(views) or any(not 0 <= s < len(views) for s, _ in sources):
            raise ValueError(f"write_mvsnet_scene: pairs of view {ref} refer to unknown views")
    for i, view in enumerate(views):
        image = np.asarray(images[i])
        if image.shape[:2] != (view.height, view.width):
            raise ValueError(
                f"write_mvsnet_scene: image {i} is {image.shape[1]}x{image.shape[0]}, "
                f"view {view.name} is {view.width}x{view.height}"
            )
        write_image(root / "images" / f"{i:08d}.{image_format}", image)
        write_cam(root / "cams" / f"{i:08d}_cam.txt", view_to_cam(view, depth_num))
        if depths is not None:
            depth = np.asarray(depths[i], dtype=np.float32)
            if depth.shape != (view.height, view.width):
                raise ValueError(
                    f"write_mvsnet_scene: depth {i} has shape {depth.shape}, "
                    f"expected ({view.height}, {view.width})"
                )
            write_pfm(root / "depths" / f"{i:08d}.pfm", depth)
    write_pair(root / "pair.txt", pairs)
