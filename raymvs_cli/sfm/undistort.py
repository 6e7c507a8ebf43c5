"""Undistortion: a model's photos to PINHOLE cameras, and the photos' masks warped the same way.

:func:`undistort` runs COLMAP's undistorter (a native stage: :mod:`raymvs_cli.sfm.native` runs it
in a child process); :func:`undistort_masks` gives each view its photo's mask in the view's
geometry with :func:`warp_mask`, which follows the undistorter's pixel mapping.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pycolmap

from ..core.errors import RaymvsError
from ..core.progress import ProgressFn, no_progress
from ..io.disk import check_free_space
from ..io.images import exif_orientation, image_size
from .colmap import posed_images, read_model
from .photos import view_name

NEGLIGIBLE_DISTORTION_PX = 0.5
"""Cameras whose distortion moves no pixel of the image border by more than this are undistorted
at their own size and principal point (see :func:`undistort`)."""


def max_distortion_px(camera) -> float:
    """How far, in pixels, the camera's distortion moves a point of its image border at most
    (against a pinhole camera with the same focal lengths and principal point)."""
    W, H = float(camera.width), float(camera.height)
    t = np.linspace(0.0, 1.0, 65)
    zero, one = np.zeros_like(t), np.ones_like(t)
    border = np.concatenate(
        [
            np.stack([t * W, zero], 1),
            np.stack([t * W, one * H], 1),
            np.stack([zero, t * H], 1),
            np.stack([one * W, t * H], 1),
        ]
    )
    rays = np.asarray(camera.cam_from_img(border), dtype=np.float64)
    f = np.array([camera.focal_length_x, camera.focal_length_y])
    c = np.array([camera.principal_point_x, camera.principal_point_y])
    return float(np.max(np.linalg.norm(rays * f + c - border, axis=1)))


def undistort(
    model_dir: str | os.PathLike,
    images_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    max_size: int = 0,
) -> Path:
    """Undistort a model's images to PINHOLE, scaled to ``max_size`` on the long side when
    they are larger (0: their own size); returns the undistorted model folder.

    COLMAP's undistorter crops each image to its valid region and moves the principal point to
    the new centre. Where the distortion is negligible that crop is a pixel or two, and an odd
    one shifts the principal point by half a pixel: every photo is then resampled halfway
    between pixels, a blur that takes 76-84 % of the Laplacian's variance on a held-out scene
    and 0.29 mm of its fused cloud's overall error (accuracy 1.46 against 0.85 mm from SfM
    cameras; benchmarks/RESULTS.md, "the undistorted photos are blurred"). So when no
    camera's distortion moves a border pixel by more than ``NEGLIGIBLE_DISTORTION_PX``, the
    images keep their size and principal point (COLMAP's scale pinned to 1), and the warp
    moves no pixel by more than that."""
    model_dir, out_dir = Path(model_dir), Path(out_dir)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    tmp = out_dir.with_name(out_dir.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    options = pycolmap.UndistortCameraOptions()
    cameras = read_model(model_dir).cameras.values()
    if all(max_distortion_px(cam) <= NEGLIGIBLE_DISTORTION_PX for cam in cameras):
        options.min_scale = options.max_scale = 1.0
    if max_size > 0:
        options.max_image_size = max_size
    pycolmap.undistort_images(
        str(tmp), str(model_dir), str(images_dir), output_type="COLMAP", undistort_options=options
    )
    os.replace(tmp, out_dir)  # a half-undistorted folder never looks finished
    return out_dir / "sparse"


def undistorted_bytes(images_dir: Path, names: list[str], max_size: int = 0) -> float:
    """About how many bytes :func:`undistort` writes for these photos: each photo's file size,
    scaled by the pixels it keeps when ``max_size`` shrinks it (the undistorter writes the
    photos' own format)."""
    total = 0.0
    for name in names:
        path = Path(images_dir) / name
        size = float(path.stat().st_size)
        if max_size > 0:
            scale = min(1.0, max_size / max(image_size(path)))
            size *= scale * scale
        total += size
    return total


def check_undistort_space(
    out_dir: Path, images_dir: Path, names: list[str], max_size: int = 0
) -> None:
    """RaymvsError when the disk of ``out_dir`` cannot hold the undistorted photos."""
    needed = undistorted_bytes(images_dir, names, max_size)
    check_free_space(out_dir, needed, "the undistorted photos")


def camera_record(camera) -> list:
    """A camera as JSON-able values (model, size, parameters rounded to 12 digits)."""
    return [
        camera.model_name,
        int(camera.width),
        int(camera.height),
        [round(float(p), 12) for p in camera.params],
    ]


def warp_mask(mask: np.ndarray, source, target, rows: int = 256) -> np.ndarray:
    """A mask of an image of camera ``source`` in the image of camera ``target`` (same pose), as
    COLMAP's undistorter warps the photos: each target pixel centre is unprojected by
    ``target`` and projected by ``source``; the nearest source pixel's value (outside the
    source image: masked). Pixel centres at +0.5 (COLMAP's convention, both cameras).

    Args:
        mask: (source.height, source.width) bool.
        source, target: ``pycolmap.Camera``.
    Returns:
        (target.height, target.width) bool.
    """
    Hs, Ws = int(source.height), int(source.width)
    if mask.shape != (Hs, Ws):
        raise ValueError(f"warp_mask: mask {mask.shape} for a {Ws}x{Hs} camera")
    if camera_record(source) == camera_record(target):
        return np.asarray(mask, dtype=bool).copy()
    H, W = int(target.height), int(target.width)
    out = np.zeros((H, W), dtype=bool)
    u = np.arange(W, dtype=np.float64) + 0.5
    for r0 in range(0, H, rows):
        v = np.arange(r0, min(H, r0 + rows), dtype=np.float64) + 0.5
        uu, vv = np.meshgrid(u, v)
        rays = target.cam_from_img(np.stack([uu.ravel(), vv.ravel()], axis=1))
        xy = source.img_from_cam(np.column_stack([rays, np.ones(len(rays))]))
        with np.errstate(invalid="ignore"):
            x, y = np.floor(xy[:, 0]), np.floor(xy[:, 1])
            ok = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x < Ws) & (y >= 0) & (y < Hs)
        values = np.zeros(len(x), dtype=bool)
        values[ok] = mask[y[ok].astype(np.int64), x[ok].astype(np.int64)]
        out[r0 : r0 + len(v)] = values.reshape(len(v), W)
    return out


def undistort_masks(
    model_dir: str | os.PathLike,
    undistorted_model_dir: str | os.PathLike | None,
    images_dir: str | os.PathLike,
    masks: dict[str, Path],
    out_dir: str | os.PathLike,
    progress: ProgressFn = no_progress,
) -> dict[str, Path]:
    """Each registered image's mask in the geometry of its view (cached in ``out_dir`` by
    ``masks.write_view_mask``): in COLMAP's pixel order (as stored) and, with
    ``undistorted_model_dir``, undistorted as :func:`undistort` undistorts the photos
    (:func:`warp_mask` from the model's camera to the undistorted one).

    Args:
        model_dir: the (distorted) model the photos were registered in.
        undistorted_model_dir: its undistorted PINHOLE model, or None when the views use the
            photos as they are (a pinhole model).
        images_dir: the photos (image names relative to it).
        masks: ``{image name: mask file}`` (``masks.check_masks``).
        out_dir: where the view masks go (``{view name}.png``).
    Returns:
        ``{view name: mask PNG}``.
    """
    from ..io.masks import photo_mask, write_view_mask

    images_dir = Path(images_dir)
    rec = read_model(Path(model_dir))
    target = rec if undistorted_model_dir is None else read_model(Path(undistorted_model_dir))
    source_cameras = {img.name: rec.cameras[img.camera_id] for img in rec.images.values()}
    images = posed_images(target)
    task = "masks: undistorting" if undistorted_model_dir is not None else "masks"
    out: dict[str, Path] = {}
    for k, img in enumerate(images):
        source, camera = source_cameras[img.name], target.cameras[img.camera_id]
        photo, mask_path = images_dir / img.name, masks[img.name]

        def make(source=source, camera=camera, photo=photo, mask_path=mask_path) -> np.ndarray:
            mask = photo_mask(mask_path, photo, stored=True)
            if mask.shape != (source.height, source.width):
                raise RaymvsError(
                    f"{mask_path}: mask is {mask.shape[1]}x{mask.shape[0]} but the camera of "
                    f"{photo.name} is {source.width}x{source.height}"
                )
            return warp_mask(mask, source, camera)

        geometry = {
            "from": camera_record(source),
            "to": camera_record(camera),
            "orientation": exif_orientation(photo),
        }
        name = view_name(img.name)
        out[name] = write_view_mask(out_dir, name, mask_path, geometry, make)
        progress(task, k + 1, len(images))
    return out
