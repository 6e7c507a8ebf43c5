"""Photo masks (``--masks DIR``): the pixels of each photo that may be used.

A mask is a PNG of the photo's size. A pixel is kept where the mask is non-zero (in any
channel); a mask with a transparent part (a cut-out from a background remover) is read by its
alpha channel instead. Masked pixels get no SIFT features in SfM, no depth, and so never
reach the cloud.

Steps:

1. :func:`check_masks` finds one mask per photo by name - for ``sub/IMG_0001.jpg`` either
   ``DIR/sub/IMG_0001.png`` or ``DIR/sub/IMG_0001.jpg.png`` (COLMAP's convention) - and reads
   each one, before any work: a photo without a mask, two masks for one photo, an unreadable
   mask or a mask of another size than its photo is an error (one line).
2. Each view gets its mask in its own image geometry, cached in ``work/input_masks/{name}.png``
   (:func:`write_view_mask`, reused while the mask file and the geometry are unchanged): the
   photo's orientation, and for SfM and distorted COLMAP models the photo's undistortion
   (``sfm.undistort_masks``).
3. The depth stage resizes a view's mask to its depth map (nearest neighbour) and zeroes depth
   and confidence outside it (``depth.mask_maps``); the consistency filter drops pixels without
   depth, as reference pixels and as sources.

Orientation: masks are read as stored (PNG files carry no orientation in practice). A mask of
the photo's upright size (EXIF orientation applied, as raymvs reads photos) is taken as
upright; for a photo stored rotated (EXIF orientation 5-8), a mask of the stored size (width
and height swapped) is taken as made on the stored pixels.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable, Mapping
from pathlib import Path, PurePosixPath
from typing import Any

import cv2
import numpy as np

from ..core.errors import RaymvsError
from .atomic import atomic_write_text
from .images import (
    apply_exif_orientation,
    exif_orientation,
    image_size,
    inverse_orientation,
    write_image,
)

log = logging.getLogger(__name__)

VIEW_MASKS = "input_masks"
"""Folder of the work folder holding each view's mask in the view's geometry."""


def mask_names(image_name: str) -> tuple[str, str]:
    """The two accepted mask names (relative paths) of the photo ``image_name``: its name with
    the extension replaced by ``.png``, and the whole name + ``.png`` (COLMAP's convention)."""
    path = PurePosixPath(image_name)
    first = str(path.with_suffix(".png")) if path.suffix else image_name + ".png"
    return first, image_name + ".png"


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """(H, W) bool of a mask file as stored: True where kept (module docstring).

    Raises:
        RaymvsError: missing, unreadable or not an image.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RaymvsError(f"{path}: cannot read mask ({exc.strerror or exc})") from None
    flags = cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags) if data else None
    if image is None or image.size == 0:
        raise RaymvsError(f"{path}: not a readable mask image (corrupt or not an image)")
    if image.ndim == 2:
        return image > 0
    if image.shape[2] == 4:
        alpha = image[:, :, 3]
        if alpha.min() < np.iinfo(alpha.dtype).max:  # has a transparent part: alpha is the mask
            return alpha > 0
        image = image[:, :, :3]
    return (image > 0).any(axis=2)


def write_mask(path: str | os.PathLike, mask: np.ndarray) -> None:
    """Write an (H, W) bool mask as a grey PNG (255 = kept, 0 = masked), atomically."""
    write_image(path, np.asarray(mask, dtype=bool).astype(np.uint8) * 255)


def mask_digest(mask: np.ndarray) -> str:
    """SHA-256 (16 hex digits) of an (H, W) bool mask's size and pixels."""
    m = np.ascontiguousarray(mask, dtype=bool)
    digest = hashlib.sha256(f"{m.shape[0]}x{m.shape[1]}:".encode())
    digest.update(np.packbits(m).tobytes())
    return digest.hexdigest()[:16]


def file_digest(path: str | os.PathLike) -> str:
    """SHA-256 (16 hex digits) of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def resize_mask(mask: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) bool -> (height, width) bool, nearest neighbour (as the photos are resized)."""
    mask = np.asarray(mask, dtype=bool)
    if mask.shape == (height, width):
        return mask
    small = cv2.resize(mask.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST)
    return small > 0


def oriented_mask(
    mask: np.ndarray,
    mask_path: Path,
    photo_name: str,
    size: tuple[int, int],
    orientation: int,
    stored: bool = False,
) -> np.ndarray:
    """A photo's mask upright (as raymvs reads the photo) or, with ``stored``, in the photo's
    stored pixel order (as COLMAP reads it).

    Args:
        mask: (h, w) bool as read from ``mask_path``.
        size: the photo's upright (width, height); orientation: its EXIF orientation.
    Raises:
        RaymvsError: the mask's size is neither the photo's upright nor its stored size.
    """
    w, h = size
    if mask.shape == (h, w):
        upright = mask
    elif orientation >= 5 and mask.shape == (w, h):  # made on the stored (rotated) pixels
        upright = apply_exif_orientation(mask, orientation)
    else:
        raise RaymvsError(
            f"{mask_path}: mask is {mask.shape[1]}x{mask.shape[0]} but photo {photo_name} is "
            f"{w}x{h}"
        )
    if stored:
        return apply_exif_orientation(upright, inverse_orientation(orientation))
    return np.ascontiguousarray(upright)


def photo_mask(mask_path: Path, photo: Path, stored: bool = False) -> np.ndarray:
    """The (H, W) bool mask of ``photo`` read from ``mask_path`` (:func:`oriented_mask`)."""
    mask = read_mask(mask_path)
    return oriented_mask(
        mask, mask_path, photo.name, image_size(photo), exif_orientation(photo), stored
    )


def check_masks(masks_dir: str | os.PathLike, photos: Mapping[str, Path]) -> dict[str, Path]:
    """One mask per photo, each read and its size checked (module step 1).

    Args:
        masks_dir: the masks folder.
        photos: ``{image name (relative path, "/" separated): photo file}``. Photos whose
            header cannot be read need no mask (the stages skip them as unreadable).
    Returns:
        ``{image name: mask file}``.
    Raises:
        RaymvsError: one line: no such folder, a photo without a mask, two masks for one
            photo, an unreadable mask or one of another size than its photo.
    """
    masks_dir = Path(masks_dir)
    if not masks_dir.is_dir():
        raise RaymvsError(f"{masks_dir}: masks folder not found")
    sizes: dict[str, tuple[tuple[int, int], int]] = {}
    for name in sorted(photos):
        try:
            sizes[name] = (image_size(photos[name]), exif_orientation(photos[name]))
        except RaymvsError:
            continue  # unreadable photo: skipped by the stages, with a warning
    found: dict[str, Path] = {}
    missing: list[str] = []
    for name in sizes:
        present = [masks_dir / n for n in dict.fromkeys(mask_names(name))]
        present = [p for p in present if p.is_file()]
        if len(present) > 1:
            raise RaymvsError(
                f"{present[0]} and {present[1].name}: two masks for photo {name}; keep one"
            )
        if present:
            found[name] = present[0]
        else:
            missing.append(name)
    if missing:
        first, colmap = mask_names(missing[0])
        raise RaymvsError(
            f"{masks_dir}: no mask for {len(missing)} of {len(sizes)} photo(s), e.g. "
            f"{missing[0]} (looked for {first} or {colmap})"
        )
    empty = []
    for name, path in found.items():
        size, orientation = sizes[name]
        mask = oriented_mask(read_mask(path), path, name, size, orientation)
        if not mask.any():
            empty.append(name)
    if empty:
        log.warning(
            "the masks of %d photo(s) keep no pixel (%s): they add no feature and no point",
            len(empty),
            ", ".join(empty[:5]) + (" ..." if len(empty) > 5 else ""),
        )
    log.info("masks: %d photo(s) masked from %s", len(found), masks_dir)
    return found


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_view_mask(
    out_dir: str | os.PathLike,
    name: str,
    mask_path: Path,
    geometry: dict[str, Any],
    make: Callable[[], np.ndarray],
) -> Path:
    """``out_dir/{name}.png``: view ``name``'s mask, made by ``make()`` unless the file was
    made from the same mask file (its digest) and ``geometry`` (JSON-able: whatever else the
    result depends on), recorded in ``{name}.json`` (module step 2). Returns the PNG's path."""
    out = Path(out_dir) / f"{name}.png"
    record_path = out.with_suffix(".json")
    record = json.loads(json.dumps({"sha256": file_digest(mask_path), "geometry": geometry}))
    if out.is_file() and _read_json(record_path) == record:
        return out
    record_path.unlink(missing_ok=True)
    write_mask(out, make())
    atomic_write_text(record_path, json.dumps(record, indent=1) + "\n")
    return out


def view_masks_of_photos(
    views: list, masks: Mapping[str, Path], out_dir: str | os.PathLike
) -> dict[str, Path]:
    """View masks for views whose image is the photo itself, read upright (MVSNet scenes):
    each photo's mask. COLMAP views get theirs from ``sfm.undistort_masks``.

    Args:
        views: :class:`~raymvs_cli.core.types.View` list; a view's photo is its ``image_path``.
        masks: ``{photo file name: mask file}`` (:func:`check_masks`).
    Returns:
        ``{view name: mask PNG in out_dir}``.
    """
    out: dict[str, Path] = {}
    for view in views:
        photo = Path(view.image_path)
        mask_path = masks[photo.name]
        size, orientation = image_size(photo), exif_orientation(photo)

        def make(view=view, photo=photo, mask_path=mask_path) -> np.ndarray:
            mask = photo_mask(mask_path, photo)
            if mask.shape != (view.height, view.width):
                raise RaymvsError(
                    f"{mask_path}: mask is {mask.shape[1]}x{mask.shape[0]} but view {view.name} "
                    f"is {view.width}x{view.height}"
                )
            return mask

        geometry = {"size": list(size), "orientation": orientation}
        out[view.name] = write_view_mask(out_dir, view.name, mask_path, geometry, make)
    return out
