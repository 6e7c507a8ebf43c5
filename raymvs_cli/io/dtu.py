"""MVSNet's preprocessed DTU training layout (Yao et al., ECCV 2018), read and written exactly.

::

    Rectified/scan{N}_train/rect_{v+1:03d}_{L}_r5000.png   640x512 RGB, view v = 0..48, light 0..6
    Cameras/train/{v:08d}_cam.txt                          cams for 1/4 resolution (160x128)
    Cameras/pair.txt                                       source views, shared by all scans
    Depths/scan{N}_train/depth_map_{v:04d}.pfm             160x128 GT depth (mm)
    Depths/scan{N}_train/depth_visual_{v:04d}.png          its validity mask
    Depths_raw/scan{N}/depth_map_{v:04d}.pfm               optional 1600x1200 GT depth
    Depths_raw/scan{N}/depth_visual_{v:04d}.png            and its mask

Cameras: the files' intrinsics are for 160x128. Like MVSNet, we simply multiply fx, fy, cx, cy (and
the skew) by 4 to get K for the 640x512 images. Under the integer-pixel-centre convention of
:mod:`raymvs_cli.core.types` the exact rescale would be ``cx' = 4 cx + 1.5``; the 1.5 px offset is
part of the dataset's convention (its low-resolution depth maps were produced with it) and is kept,
so that K, images and depths stay consistent with what MVSNet-family networks were trained on. With
this convention low-resolution pixel ``i`` corresponds to full-resolution pixel ``4 i``, which is
why the writer downsamples depths with ``[::4, ::4]`` and the reader upsamples by repetition.

Depth line: ``depth_min depth_interval`` (DTU: 425 mm and 2.5 mm), used with 192 hypotheses and
an interval scale of 1.06 (so depth_max = 425 + 2.5 * 1.06 * 191 = 931.15 mm).

Full-resolution depths (``Depths_raw``, 1600x1200) match the images after downsampling to
800x600 (nearest, ``[::2, ::2]`` = ``cv2.INTER_NEAREST``) and a centre crop of rows 44..555 and
columns 80..719.

The DTU *test* set uses the MVSNet scene layout (``scan{N}/images``, ``cams``, ``pair.txt``):
see :func:`load_dtu_test_scan`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..core.errors import RaymvsError
from ..core.types import Scene, View
from .images import read_image, write_image
from .mvsnet import MVSNetCam, read_cam, read_pair, write_cam, write_pair
from .pfm import read_pfm, write_pfm
from .scene import load_mvsnet_scene

logger = logging.getLogger(__name__)

# fmt: off
DTU_TRAIN_SCANS: tuple[int, ...] = (
    2, 6, 7, 8, 14, 16, 18, 19, 20, 22, 30, 31, 36, 39, 41, 42, 44, 45, 46, 47, 50, 51, 52, 53,
    55, 57, 58, 60, 61, 63, 64, 65, 68, 69, 70, 71, 72, 74, 76, 83, 84, 85, 87, 88, 89, 90, 91,
    92, 93, 94, 95, 96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 107, 108, 109, 111, 112, 113,
    115, 116, 119, 120, 121, 122, 123, 124, 125, 126, 127, 128,
)
DTU_VAL_SCANS: tuple[int, ...] = (
    3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117,
)
DTU_TEST_SCANS: tuple[int, ...] = (
    1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118,
)
# fmt: on
DTU_SPLITS = {"train": DTU_TRAIN_SCANS, "val": DTU_VAL_SCANS, "test": DTU_TEST_SCANS}

DTU_NUM_VIEWS = 49
DTU_NUM_LIGHTS = 7
DTU_IMAGE_SIZE = (640, 512)  # (width, height) of Rectified images
DTU_CAM_SCALE = 4.0  # Cameras/train intrinsics are for 160x128
DTU_LOWRES_SIZE = (160, 128)  # (width, height) of Depths/
DTU_RAW_SIZE = (1600, 1200)  # (width, height) of Depths_raw/
DTU_RAW_CROP = (44, 80)  # (row, column) of the 640x512 crop in the 800x600 downsampled raw depth
DTU_DEPTH_NUM = 192
DTU_INTERVAL_SCALE = 1.06

_warned_lowres: set[Path] = set()


# ---- paths ---------------------------------------------------------------------------------
def _check_view(view: int) -> None:
    if not 0 <= view < DTU_NUM_VIEWS:
        raise ValueError(f"DTU view must be in 0..{DTU_NUM_VIEWS - 1}, got {view}")


def dtu_image_path(root: str | os.PathLike, scan: int, view: int, light: int) -> Path:
    """``Rectified/scan{scan}_train/rect_{view+1:03d}_{light}_r5000.png``."""
    _check_view(view)
    if not 0 <= light < DTU_NUM_LIGHTS:
        raise ValueError(f"DTU light must be in 0..{DTU_NUM_LIGHTS - 1}, got {light}")
    return Path(root) / "Rectified" / f"scan{scan}_train" / f"rect_{view + 1:03d}_{light}_r5000.png"


def dtu_cam_path(root: str | os.PathLike, view: int) -> Path:
    """``Cameras/train/{view:08d}_cam.txt``."""
    _check_view(view)
    return Path(root) / "Cameras" / "train" / f"{view:08d}_cam.txt"


def dtu_depth_paths(
    root: str | os.PathLike, scan: int, view: int, full_res: bool
) -> tuple[Path, Path]:
    """(depth PFM, mask PNG) in ``Depths_raw/scan{N}`` (full_res) or ``Depths/scan{N}_train``."""
    _check_view(view)
    folder = Path(root) / ("Depths_raw" if full_res else "Depths")
    folder = folder / (f"scan{scan}" if full_res else f"scan{scan}_train")
    return folder / f"depth_map_{view:04d}.pfm", folder / f"depth_visual_{view:04d}.png"


# ---- scans ---------------------------------------------------------------------------------
def _read_scan_list(path: Path) -> list[int]:
    scans = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        for token in line.split():
            text = token[4:] if token.lower().startswith("scan") else token
            try:
                scans.append(int(text))
            except ValueError:
                raise RaymvsError(
                    f"{path}, line {lineno}: {token!r} is not a scan (expected 'scan12' or '12')"
                ) from None
    return scans


def dtu_scans_present(root: str | os.PathLike, split: str) -> list[int]:
    """Scans of ``split`` whose data exist under ``root``, in split order.

    The split's scans come from ``root/lists/{split}.txt`` when that file exists (lines like
    ``scan12`` or ``12``; any split name), else from the built-in ``train``/``val``/``test`` lists.
    A train/val scan is present when ``Rectified/scan{N}_train`` exists; a test scan when
    ``scan{N}/`` (MVSNet scene layout) or ``Rectified/scan{N}_train`` exists.
    """
    root = Path(root)
    list_file = root / "lists" / f"{split}.txt"
    if list_file.is_file():
        scans = _read_scan_list(list_file)
    elif split in DTU_SPLITS:
        scans = list(DTU_SPLITS[split])
    else:
        raise ValueError(f"unknown DTU split {split!r}; valid: {', '.join(DTU_SPLITS)}")
    present = []
    for scan in scans:
        train_dir = root / "Rectified" / f"scan{scan}_train"
        if train_dir.is_dir() or (split == "test" and (root / f"scan{scan}").is_dir()):
            present.append(scan)
    return present


# ---- cameras -------------------------------------------------------------------------------
def read_dtu_cam(root: str | os.PathLike, view: int) -> MVSNetCam:
    """The camera of ``view`` with K scaled x4 to the 640x512 images (MVSNet's convention)."""
    cam = read_cam(dtu_cam_path(root, view))
    K = cam.K.copy()
    K[:2, :] *= DTU_CAM_SCALE
    return MVSNetCam(
        cam.cam_from_world, K, cam.depth_min, cam.depth_interval, cam.depth_num, cam.depth_max
    )


def read_dtu_pairs(root: str | os.PathLike) -> dict[int, list[tuple[int, float]]]:
    """``Cameras/pair.txt``: ``{ref view: [(src view, score), ...]}``."""
    return read_pair(Path(root) / "Cameras" / "pair.txt")


def dtu_view(root: str | os.PathLike, scan: int, view: int, light: int = 3) -> View:
    """A :class:`View` for one DTU training image (640x512, depth range with 192 x 1.06)."""
    cam = read_dtu_cam(root, view)
    dmin, dmax = cam.depth_range(DTU_DEPTH_NUM, DTU_INTERVAL_SCALE)
    width, height = DTU_IMAGE_SIZE
    image = dtu_image_path(root, scan, view, light)
    return cam.view(f"scan{scan}_{view:08d}", image, width, height, (dmin, dmax))


def write_dtu_cameras(
    root: str | os.PathLike,
    views: Sequence[View],
    pairs: dict[int, list[tuple[int, float]]],
    depth_num: int = DTU_DEPTH_NUM,
    interval_scale: float = DTU_INTERVAL_SCALE,
) -> None:
    """Write ``Cameras/train/*_cam.txt`` and ``Cameras/pair.txt`` in the DTU layout.

    Args:
        views: view ``v`` is DTU view ``v``; K for the 640x512 images (divided by 4 on disk).
        pairs: ``{ref view: [(src view, score), ...]}``.
        depth_num, interval_scale: the depth line is ``depth_min depth_interval`` with
            ``depth_interval = (dmax - dmin) / ((depth_num - 1) * interval_scale)``, so that
            ``read_dtu_cam(...).depth_range(depth_num, interval_scale)`` gives (dmin, dmax) back.
    """
    if len(views) > DTU_NUM_VIEWS:
        raise ValueError(f"write_dtu_cameras: at most {DTU_NUM_VIEWS} views, got {len(views)}")
    for v, view in enumerate(views):
        if (view.width, view.height) != DTU_IMAGE_SIZE:
            raise ValueError(
                f"write_dtu_cameras: view {v} is {view.width}x{view.height}, the DTU layout "
                f"needs {DTU_IMAGE_SIZE[0]}x{DTU_IMAGE_SIZE[1]}"
            )
        if not 0 < view.depth_min < view.depth_max:
            raise ValueError(f"write_dtu_cameras: view {v} has no valid depth range")
        K = view.K.copy()
        K[:2, :] /= DTU_CAM_SCALE
        interval = (view.depth_max - view.depth_min) / ((depth_num - 1) * interval_scale)
        write_cam(
            dtu_cam_path(root, v), MVSNetCam(view.cam_from_world, K, view.depth_min, interval)
        )
    write_pair(Path(root) / "Cameras" / "pair.txt", pairs)


# ---- depths --------------------------------------------------------------------------------
def _read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray | None:
    """``depth_visual`` PNG as a bool mask (> 10, as MVSNet reads it), or None if absent."""
    if not path.is_file():
        return None
    mask = read_image(path)[:, :, 0] > 10
    if mask.shape != shape:
        raise RaymvsError(
            f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, expected {shape[1]}x{shape[0]}"
        )
    return mask


def read_dtu_depth(
    root: str | os.PathLike, scan: int, view: int, full_res: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """GT depth of one DTU view at the image resolution.

    Args:
        full_res: use ``Depths_raw`` (1600x1200 -> nearest 800x600 -> crop to 640x512) when it
            exists; otherwise (or if False) ``Depths`` (160x128) repeated x4, which is coarse:
            a warning is logged once per dataset root (see :func:`dtu_has_full_res_depth`).
    Returns:
        depth: float32 (512, 640), 0 where there is no surface.
        valid: bool (512, 640), depth > 0 and inside the ``depth_visual`` mask when present.
    """
    width, height = DTU_IMAGE_SIZE
    raw_depth, raw_mask = dtu_depth_paths(root, scan, view, full_res=True)
    if full_res and raw_depth.is_file():
        depth = read_pfm(raw_depth)
        if depth.shape != (DTU_RAW_SIZE[1], DTU_RAW_SIZE[0]):
            raise RaymvsError(
                f"{raw_depth}: depth is {depth.shape[1]}x{depth.shape[0]}, expected "
                f"{DTU_RAW_SIZE[0]}x{DTU_RAW_SIZE[1]}"
            )
        r0, c0 = DTU_RAW_CROP
        depth = depth[::2, ::2][r0 : r0 + height, c0 : c0 + width]
        mask = _read_mask(raw_mask, (DTU_RAW_SIZE[1], DTU_RAW_SIZE[0]))
        if mask is not None:
            mask = mask[::2, ::2][r0 : r0 + height, c0 : c0 + width]
    else:
        low_depth, low_mask = dtu_depth_paths(root, scan, view, full_res=False)
        if not low_depth.is_file():
            raise RaymvsError(f"{low_depth}: DTU depth map not found")
        if full_res:
            key = Path(root).resolve()
            if key not in _warned_lowres:
                _warned_lowres.add(key)
                logger.warning(
                    "%s: no Depths_raw; using 160x128 depths repeated x4 (coarse GT)", root
                )
        low_shape = (DTU_LOWRES_SIZE[1], DTU_LOWRES_SIZE[0])
        depth = read_pfm(low_depth)
        if depth.shape != low_shape:
            raise RaymvsError(
                f"{low_depth}: depth is {depth.shape[1]}x{depth.shape[0]}, expected "
                f"{low_shape[1]}x{low_shape[0]}"
            )
        depth = np.repeat(np.repeat(depth, 4, axis=0), 4, axis=1)
        mask = _read_mask(low_mask, low_shape)
        if mask is not None:
            mask = np.repeat(np.repeat(mask, 4, axis=0), 4, axis=1)
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    valid = depth > 0
    if mask is not None:
        valid &= mask
    return depth, valid


def dtu_has_full_res_depth(root: str | os.PathLike, scan: int, view: int) -> bool:
    """Whether ``Depths_raw`` holds the full-resolution depth of this view."""
    return dtu_depth_paths(root, scan, view, full_res=True)[0].is_file()


def write_dtu_sample(
    root: str | os.PathLike,
    scan: int,
    view: int,
    images: np.ndarray | Sequence[np.ndarray],
    depth: np.ndarray | None = None,
    write_raw: bool = True,
) -> None:
    """Write one view of one scan in the DTU training layout (every file atomically).

    Args:
        images: uint8 (512, 640, 3) RGB written for all 7 lights, or a sequence whose item
            ``L`` is light ``L`` (at most 7).
        depth: optional float32 (512, 640) GT depth, 0 = no surface. Written to ``Depths`` at
            160x128 (``depth[::4, ::4]``) with its mask, and with ``write_raw`` to
            ``Depths_raw`` at 1600x1200: the depth repeated x2 inside the 800x600 centre-crop
            region, zeros elsewhere, so that :func:`read_dtu_depth` returns ``depth`` exactly.
    """
    width, height = DTU_IMAGE_SIZE
    per_light = [images] * DTU_NUM_LIGHTS if isinstance(images, np.ndarray) else list(images)
    if not 1 <= len(per_light) <= DTU_NUM_LIGHTS:
        raise ValueError(f"write_dtu_sample: 1 to {DTU_NUM_LIGHTS} images, got {len(per_light)}")
    for light, image in enumerate(per_light):
        if np.asarray(image).shape != (height, width, 3):
            raise ValueError(
                f"write_dtu_sample: image for light {light} has shape {np.asarray(image).shape}, "
                f"expected ({height}, {width}, 3)"
            )
        write_image(dtu_image_path(root, scan, view, light), np.asarray(image))
    if depth is None:
        return
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape != (height, width):
        raise ValueError(
            f"write_dtu_sample: depth has shape {depth.shape}, expected ({height}, {width})"
        )
    low_depth_path, low_mask_path = dtu_depth_paths(root, scan, view, full_res=False)
    low = np.ascontiguousarray(depth[::4, ::4])
    write_pfm(low_depth_path, low)
    write_image(low_mask_path, np.where(low > 0, 255, 0).astype(np.uint8))
    if write_raw:
        raw = np.zeros((DTU_RAW_SIZE[1], DTU_RAW_SIZE[0]), dtype=np.float32)
        r0, c0 = 2 * DTU_RAW_CROP[0], 2 * DTU_RAW_CROP[1]
        raw[r0 : r0 + 2 * height, c0 : c0 + 2 * width] = np.repeat(
            np.repeat(depth, 2, axis=0), 2, axis=1
        )
        raw_depth_path, raw_mask_path = dtu_depth_paths(root, scan, view, full_res=True)
        write_pfm(raw_depth_path, raw)
        write_image(raw_mask_path, np.where(raw > 0, 255, 0).astype(np.uint8))


def load_dtu_test_scan(
    root: str | os.PathLike, interval_scale: float = DTU_INTERVAL_SCALE
) -> Scene:
    """A DTU test scan (``scan{N}/`` in the MVSNet scene layout), depth range with 192 x 1.06."""
    return load_mvsnet_scene(root, interval_scale=interval_scale, default_depth_num=DTU_DEPTH_NUM)
