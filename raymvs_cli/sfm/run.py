"""Structure from motion with pycolmap: photos -> calibrated, undistorted pinhole views.

The only module that imports pycolmap. Steps of :func:`run_sfm` (each cached in ``work/sfm``):

1. List the photos (recursively; sub-folders may hold different cameras), decode each once and
   skip unreadable ones with a warning (at least 3 must remain).
2. SIFT features on the CPU, images capped at ``max_image_size`` (``database.db``); with
   masks (``--masks``), none where a photo's mask is zero (COLMAP reads ``masks/NAME.png`` for
   photo ``NAME``, written here in COLMAP's pixel order).
3. Matching (``pairing``): exhaustive below ``retrieval_min_images`` photos; up to
   ``exhaustive_max_images`` each photo with its most similar photos by image retrieval
   (:mod:`raymvs_cli.sfm.retrieval`, a visual vocabulary of the photos' own descriptors; the pairs
   in ``match_pairs.txt``); sequential beyond. Guided matching on, off, or auto
   (``guided_matching``; ``matches.done`` records the pairing and which pairs ran guided):
   by default COLMAP matches and verifies without guidance, then every verified pair is
   matched again inside its epipolar geometry (:func:`rematch_guided`,
   :mod:`raymvs_cli.sfm.guided_matching`); ``guided_matcher="colmap"``: COLMAP's own.
4. Incremental mapping; the model with the most registered images is kept (``sparse/``). In
   auto mode, when images stay unregistered, the verified pairs of those images are matched
   again with guided matching (``guided_scope``; ``guided_pairs.txt``) and step 4 runs again.
   With ``seed >= 0`` steps 2-4 are reproducible: images are numbered in name order, every
   pair's RANSAC is seeded and the mapper runs on one thread.
5. Undistortion to PINHOLE cameras (``dense/images``, ``dense/sparse``), so depth inference
   runs on undistorted photos.
6. Conversion, once, to :class:`~raymvs_cli.core.types.View` (COLMAP's principal point is shifted by
   -0.5: raymvs puts pixel centres at integer coordinates) and :class:`SparsePoints`.

COLMAP's own log (glog) goes to ``work/sfm/colmap.log.<time>``, not to the terminal.
:func:`load_colmap_model` converts an existing COLMAP model instead (``--colmap-model``);
:func:`undistort_masks` gives each view its photo's mask, undistorted as the photo.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pycolmap

from ..config import SfMConfig
from ..core.errors import RaymvsError
from ..core.progress import ProgressFn, no_progress
from ..core.signals import reclaim
from ..core.sparse import SparsePoints
from ..core.threads import colmap_threads
from ..core.types import View
from ..io.atomic import atomic_write_text
from ..io.images import IMAGE_EXTENSIONS, exif_orientation, read_image, write_upright_copy
from ..io.masks import file_digest, photo_mask, write_mask, write_view_mask
from .guided_matching import guided_matches
from .retrieval import retrieval_pairs

log = logging.getLogger(__name__)
reclaim()  # importing pycolmap installed glog's SIGTERM handler: a running command takes it back

_PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
_CAMERA_MODES = {
    "per_image": pycolmap.CameraMode.PER_IMAGE,
    "per_folder": pycolmap.CameraMode.PER_FOLDER,
    "single": pycolmap.CameraMode.SINGLE,
}
MIN_IMAGES = 3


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


# ---- helpers -------------------------------------------------------------------------------
def view_name(image_name: str) -> str:
    """View name of a COLMAP image name: the relative path without suffix, ``/`` -> ``__``."""
    stem = image_name.rsplit(".", 1)[0] if "." in Path(image_name).name else image_name
    return stem.replace("\\", "/").replace("/", "__")


def list_photos(images_dir: str | os.PathLike) -> dict[str, Path]:
    """``{image name: file}`` of the photos SfM would use from ``images_dir`` (recursive,
    hidden entries skipped; names are relative posix paths; nothing is decoded)."""
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        return {}
    return {name: images_dir / name for name in _list_photos(images_dir)}


def _list_photos(images_dir: Path) -> list[str]:
    """Image files under ``images_dir`` (recursive, hidden entries skipped), relative posix
    paths sorted by name."""
    names = []
    for root, dirs, files in os.walk(images_dir):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for f in files:
            if not f.startswith(".") and Path(f).suffix.lower() in IMAGE_EXTENSIONS:
                names.append((Path(root) / f).relative_to(images_dir).as_posix())
    return sorted(names)


def collect_images(
    images_dir: str | os.PathLike, progress: ProgressFn = no_progress
) -> tuple[list[str], list[str]]:
    """Readable and unreadable photos of a folder.

    Returns:
        (good, bad): relative image names.
    Raises:
        RaymvsError: missing folder, no images, fewer than 3 readable images, or two images
            whose view names would collide.
    """
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise RaymvsError(f"{images_dir}: image folder not found")
    names = _list_photos(images_dir)
    if not names:
        raise RaymvsError(
            f"{images_dir}: no images found (looked for {', '.join(IMAGE_EXTENSIONS)})"
        )

    def readable(name: str) -> RaymvsError | None:
        try:
            read_image(images_dir / name)
        except RaymvsError as exc:
            return exc
        return None

    good, bad = [], []
    # decoding is most of it (100 PNGs of 12 MP: 56 s on one thread); OpenCV frees the GIL
    with ThreadPoolExecutor(min(4, os.cpu_count() or 1)) as pool:
        for k, (name, error) in enumerate(zip(names, pool.map(readable, names), strict=True)):
            if error is None:
                good.append(name)
            else:
                log.warning("skipping %s", error)
                bad.append(name)
            progress("checking images", k + 1, len(names))
    if len(good) < MIN_IMAGES:
        detail = f" ({len(bad)} unreadable)" if bad else ""
        raise RaymvsError(
            f"{images_dir}: {len(good)} readable image(s){detail}; multi-view stereo needs at "
            f"least {MIN_IMAGES}"
        )
    seen: dict[str, str] = {}
    for name in good:
        other = seen.setdefault(view_name(name), name)
        if other != name:
            raise RaymvsError(
                f"{images_dir}: {other} and {name} would get the same view name; rename one"
            )
    return good, bad


def _camera_key(path: Path) -> tuple:
    """What identifies a physical camera setting: image size, EXIF make, model, focal length."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            exif = img.getexif()
            focal = exif.get_ifd(0x8769).get(0x920A)  # Exif IFD: FocalLength
            return (img.size, exif.get(0x010F), exif.get(0x0110), str(focal))
    except Exception:  # noqa: BLE001 - unreadable EXIF: fall back to the size only
        return (read_image(path).shape[:2], None, None, None)


def auto_camera_mode(images_dir: Path, names: list[str]) -> str:
    """``single`` when every photo has the same size and EXIF camera / focal length (one
    shared intrinsics estimate is far better constrained), ``per_folder`` when that holds
    within each sub-folder, else ``per_image``."""
    keys = {name: _camera_key(images_dir / name) for name in names}
    if len(set(keys.values())) == 1:
        return "single"
    folders: dict[str, set] = {}
    for name, key in keys.items():
        folders.setdefault(str(Path(name).parent), set()).add(key)
    if len(folders) > 1 and all(len(k) == 1 for k in folders.values()):
        return "per_folder"
    return "per_image"


@contextmanager
def colmap_log(log_base: Path) -> Iterator[None]:
    """Send COLMAP's glog output to ``{log_base}<time>.log`` instead of the terminal."""
    lg = pycolmap.logging
    saved = (lg.logtostderr, lg.alsologtostderr, lg.stderrthreshold)
    log_base.parent.mkdir(parents=True, exist_ok=True)
    lg.logtostderr = False
    lg.alsologtostderr = False
    lg.stderrthreshold = 3  # only FATAL reaches the terminal
    lg.set_log_destination(lg.INFO, str(log_base))
    for level in (lg.WARNING, lg.ERROR, lg.FATAL):
        lg.set_log_destination(level, "")  # everything is in the INFO file already
    try:
        yield
    finally:
        lg.set_log_destination(lg.INFO, "")
        lg.logtostderr, lg.alsologtostderr, lg.stderrthreshold = saved


def _device(device: str):
    if device == "cuda" or (device == "auto" and pycolmap.has_cuda):
        return pycolmap.Device.cuda if pycolmap.has_cuda else pycolmap.Device.cpu
    return pycolmap.Device.cpu


def _call(value):
    """pycolmap 3.x exposes some accessors as properties, 4.x as methods."""
    return value() if callable(value) else value


def _num_registered(rec) -> int:
    return int(rec.num_reg_images())


def _read_model(model_dir: Path):
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # noqa: BLE001 - pycolmap raises ValueError / RuntimeError
        raise RaymvsError(f"{model_dir}: cannot read COLMAP model ({exc})") from exc


NEGLIGIBLE_DISTORTION_PX = 0.5
"""Cameras whose distortion moves no pixel of the image border by more than this are undistorted
at their own size and principal point (see :func:`_undistort`)."""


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


def _undistort(model_dir: Path, images_dir: Path, out_dir: Path, max_size: int = 0) -> Path:
    """Undistort a model's images to PINHOLE, scaled to ``max_size`` on the long side when
    they are larger (0: their own size); returns the undistorted model folder.

    COLMAP's undistorter crops each image to its valid region and moves the principal point to
    the new centre. Where the distortion is negligible that crop is a pixel or two, and an odd
    one shifts the principal point by half a pixel: every photo is then resampled halfway
    between pixels, a blur that took 76-84 % of the Laplacian's variance on a held-out scene
    and 0.29 mm of its fused cloud's overall error (accuracy 1.46 against 0.85 mm from SfM
    cameras; benchmarks/RESULTS.md, session 23). So when no camera's distortion moves a
    border pixel by more than ``NEGLIGIBLE_DISTORTION_PX``, the images keep their size and
    principal point (COLMAP's scale pinned to 1), and the warp moves no pixel by more than
    that."""
    if out_dir.exists():
        shutil.rmtree(out_dir)
    tmp = out_dir.with_name(out_dir.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    options = pycolmap.UndistortCameraOptions()
    cameras = _read_model(model_dir).cameras.values()
    if all(max_distortion_px(cam) <= NEGLIGIBLE_DISTORTION_PX for cam in cameras):
        options.min_scale = options.max_scale = 1.0
    if max_size > 0:
        options.max_image_size = max_size
    pycolmap.undistort_images(
        str(tmp), str(model_dir), str(images_dir), output_type="COLMAP", undistort_options=options
    )
    os.replace(tmp, out_dir)  # a half-undistorted folder never looks finished
    return out_dir / "sparse"


def photo_sizes(work_dir: str | os.PathLike) -> dict[str, tuple[int, int]]:
    """``{view name: (width, height)}`` of the photos of a work folder's SfM model (its cameras
    before undistortion, which may also have scaled them: ``SfMConfig.undistort_max_size``);
    {} when the folder has no SfM model."""
    sparse = Path(work_dir) / "sfm" / "sparse"
    if not (sparse / "images.bin").is_file() and not (sparse / "images.txt").is_file():
        return {}
    rec = _read_model(sparse)
    return {
        view_name(img.name): (
            int(rec.cameras[img.camera_id].width),
            int(rec.cameras[img.camera_id].height),
        )
        for img in rec.images.values()
    }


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
    images = sorted(
        (img for img in rec.images.values() if _call(img.has_pose)), key=lambda im: im.name
    )
    views, names, index_of = [], [], {}
    for i, img in enumerate(images):
        cam = rec.cameras[img.camera_id]
        if cam.model_name not in _PINHOLE_MODELS:
            raise RaymvsError(
                f"image {img.name}: camera model {cam.model_name} is not pinhole (undistort first)"
            )
        K = np.array(cam.calibration_matrix(), dtype=np.float64)
        K[0, 2] -= 0.5  # COLMAP: first pixel centre at (0.5, 0.5); raymvs: (0, 0)
        K[1, 2] -= 0.5
        T = np.eye(4)
        T[:3, :4] = np.asarray(_call(img.cam_from_world).matrix())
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
    rec = _read_model(model_dir)
    return sorted(img.name for img in rec.images.values() if _call(img.has_pose))


def _camera_record(camera) -> list:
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
    if _camera_record(source) == _camera_record(target):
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
    ``undistorted_model_dir``, undistorted as :func:`_undistort` undistorts the photos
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
    images_dir = Path(images_dir)
    rec = _read_model(Path(model_dir))
    target = rec if undistorted_model_dir is None else _read_model(Path(undistorted_model_dir))
    source_cameras = {img.name: rec.cameras[img.camera_id] for img in rec.images.values()}
    images = sorted(
        (img for img in target.images.values() if _call(img.has_pose)), key=lambda im: im.name
    )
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
            "from": _camera_record(source),
            "to": _camera_record(camera),
            "orientation": exif_orientation(photo),
        }
        name = view_name(img.name)
        out[name] = write_view_mask(out_dir, name, mask_path, geometry, make)
        progress(task, k + 1, len(images))
    return out


def upright_photos(
    images_dir: Path, names: list[str], out_dir: Path, progress: ProgressFn = no_progress
) -> Path:
    """The folder SfM reads the photos from: ``images_dir`` itself, or, when some photos carry
    an EXIF rotation, ``out_dir`` with an upright copy of every photo (rotated pixels,
    orientation reset, other EXIF kept; the others copied as they are). COLMAP ignores the EXIF
    orientation and its undistorted copies keep the tag, so without this the cameras would
    describe the stored pixels while raymvs reads the photos upright (a phone photo held
    sideways or upside down: wrong depth, a cloud shown the wrong way up)."""
    rotated = [n for n in names if exif_orientation(images_dir / n) != 1]
    if not rotated:
        return images_dir
    log.info("%d photo(s) carry an EXIF rotation: SfM reads upright copies", len(rotated))
    task = "SfM: upright copies of rotated photos"
    for k, name in enumerate(names):
        dst = out_dir / name
        if not dst.is_file():  # atomic writes: a file present is complete
            write_upright_copy(images_dir / name, dst)
        progress(task, k + 1, len(names))
    return out_dir


def _check_images_exist(views: list[View], what: str) -> None:
    missing = [v.image_path for v in views if v.image_path is None or not v.image_path.is_file()]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise RaymvsError(f"{missing[0]}: image of the {what} not found{more}")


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
    rec = _read_model(model_dir)
    registered = sorted(img.name for img in rec.images.values() if _call(img.has_pose))
    unregistered = sorted(img.name for img in rec.images.values() if not _call(img.has_pose))
    for name in registered:
        if not (images_dir / name).is_file():
            raise RaymvsError(f"{images_dir / name}: image of the COLMAP model not found")
    distorted = sorted(
        {c.model_name for c in rec.cameras.values() if c.model_name not in _PINHOLE_MODELS}
    )
    if distorted:
        if undistort_dir is None:
            raise RaymvsError(
                f"{model_dir}: cameras are {', '.join(distorted)}, not pinhole; "
                "undistortion needs a work folder"
            )
        undistort_dir = Path(undistort_dir)
        log.info("undistorting %d images (%s cameras)", len(registered), ", ".join(distorted))
        with colmap_log(undistort_dir.parent / "colmap.log."):
            model_dir = _undistort(model_dir, images_dir, undistort_dir)
        images_dir = undistort_dir / "images"
        rec = _read_model(model_dir)
    views, points, _ = views_from_reconstruction(rec, images_dir)
    if len(views) < MIN_IMAGES:
        raise RaymvsError(
            f"{model_dir}: the model has {len(views)} registered image(s); need {MIN_IMAGES}"
        )
    _check_images_exist(views, "COLMAP model")
    return SfMResult(views, points, registered, unregistered, [], model_dir)


# ---- the stage -----------------------------------------------------------------------------
def run_sfm(
    images_dir: str | os.PathLike,
    work_dir: str | os.PathLike,
    config: SfMConfig,
    overwrite: bool = False,
    device: str = "auto",
    progress: ProgressFn = no_progress,
    masks: dict[str, Path] | None = None,
    inputs: dict | None = None,
) -> SfMResult:
    """Photos -> undistorted pinhole views + sparse points (module steps 1-6), cached.

    Args:
        images_dir: folder of photos (sub-folders allowed).
        work_dir: the run's work folder; everything goes to ``work_dir / "sfm"``.
        config: SfM options.
        overwrite: redo every step even when cached.
        device: "auto", "cpu" or "cuda" (pycolmap's own CUDA support, when built with it).
        progress: progress callback.
        masks: ``{image name: mask file}`` (``masks.check_masks``): no features where a
            photo's mask is zero. Their digests are part of the cache identity.
        inputs: more JSON-able identity of the inputs (e.g. the frames of a clip): a cached
            SfM made from other inputs is redone.
    Raises:
        RaymvsError: bad image folder (see :func:`collect_images`), or SfM registered fewer
            than ``config.min_registered`` images.
    """
    images_dir = Path(images_dir)
    sfm_dir = Path(work_dir) / "sfm"
    done_path = sfm_dir / "sfm.json"
    dense_dir = sfm_dir / "dense"
    if overwrite and sfm_dir.exists():
        shutil.rmtree(sfm_dir)
    options_path = sfm_dir / "options.json"
    identity = dict(inputs or {})
    if masks:
        identity["masks"] = {name: file_digest(path) for name, path in sorted(masks.items())}
    if images_dir.is_dir() and any(
        exif_orientation(images_dir / n) != 1 for n in _list_photos(images_dir)
    ):
        identity["upright_copies"] = 1  # SfM of upright copies (see upright_photos)
    options = sfm_options_record(config, identity or None)
    if sfm_dir.is_dir() and _read_json(options_path) not in (None, options):
        log.info("SfM options differ from the cached run in %s; running SfM again", sfm_dir)
        shutil.rmtree(sfm_dir)
    if done_path.is_file() and (dense_dir / "sparse").is_dir():
        try:
            return _load_cached(images_dir, sfm_dir)
        except (RaymvsError, ValueError, KeyError, TypeError) as exc:
            log.warning("cached SfM in %s is unusable (%s); running SfM again", sfm_dir, exc)
            done_path.unlink()

    good, bad = collect_images(images_dir, progress)
    if bad:
        log.warning("%d unreadable image(s) skipped: %s", len(bad), ", ".join(bad[:5]))
    sfm_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(options_path, json.dumps(options, indent=2) + "\n")
    database = sfm_dir / "database.db"
    features_done = sfm_dir / "features.done"
    matches_done = sfm_dir / "matches.done"
    previous = features_done.read_text().splitlines() if features_done.is_file() else None
    if previous != good:  # new run, or the folder changed: features must be redone
        for path in (database, features_done, matches_done):
            path.unlink(missing_ok=True)
    dev = _device(device)
    if config.camera_mode == "auto":
        config = replace(config, camera_mode=auto_camera_mode(images_dir, good))
        log.info("SfM camera mode: %s", config.camera_mode)
    images_dir = upright_photos(images_dir, good, sfm_dir / "upright", progress)
    with colmap_log(sfm_dir / "colmap.log."):
        if not features_done.is_file():
            database.unlink(missing_ok=True)  # a half-written database from an interruption
            progress(f"SfM: extracting features ({len(good)} images)", 0, None)
            mask_dir = None
            if masks:
                mask_dir = sfm_dir / "masks"
                for name in good:  # COLMAP reads masks/NAME.png, in its (stored) pixel order
                    write_mask(
                        mask_dir / f"{name}.png",
                        photo_mask(masks[name], images_dir / name, stored=True),
                    )
            _extract(database, images_dir, good, config, dev, mask_dir)
            atomic_write_text(features_done, "\n".join(good) + "\n")
            progress(f"SfM: extracting features ({len(good)} images)", 1, 1)
        record = _read_json(matches_done) if matches_done.is_file() else None
        if not isinstance(record, dict) or record.get("guided") not in _GUIDED_RECORDS:
            guided = config.guided_matching is True
            record = _match_and_record(database, sfm_dir, good, config, dev, guided, progress)
        retry = config.guided_matching is None and record["guided"] == "none"  # auto
        rec = _map(database, images_dir, sfm_dir, config, len(good), progress, not retry)
        if retry and (rec is None or _num_registered(rec) < len(good)):
            rec = _guided_pass(database, images_dir, sfm_dir, good, config, dev, rec, progress)
        reg = sorted(img.name for img in rec.images.values() if _call(img.has_pose))
        if len(reg) < config.min_registered:
            raise RaymvsError(
                f"{images_dir}: SfM registered {len(reg)} of {len(good)} images; need at least "
                f"{config.min_registered} (are the photos overlapping and textured? "
                f"COLMAP log: {sfm_dir})"
            )
        if config.refine_principal_point == "final":
            progress("SfM: refining principal points", 0, None)
            rec = refine_principal_points(rec, config)
            progress("SfM: refining principal points", 1, 1)
        sparse_dir = sfm_dir / "sparse"
        sparse_dir.mkdir(exist_ok=True)
        rec.write(str(sparse_dir))
        progress("SfM: undistorting", 0, None)
        _undistort(sparse_dir, images_dir, dense_dir, config.undistort_max_size)
        progress("SfM: undistorting", 1, 1)
    unregistered = sorted(set(good) - set(reg))
    if unregistered:
        log.warning(
            "SfM could not register %d of %d images: %s",
            len(unregistered),
            len(good),
            ", ".join(unregistered[:10]) + (" ..." if len(unregistered) > 10 else ""),
        )
    record = {
        "images": good,
        "registered": reg,
        "unregistered": unregistered,
        "skipped": bad,
        "camera_mode": config.camera_mode,
    }
    atomic_write_text(done_path, json.dumps(record, indent=2) + "\n")
    return _load_cached(images_dir, sfm_dir)


def sfm_options_record(config: SfMConfig, inputs: dict | None = None) -> dict:
    """The SfM options a cached result depends on (all but the thread count) and, when given,
    the identity of further ``inputs`` (masks, a clip's frames) under ``"inputs"``."""
    record = asdict(config)
    record.pop("num_threads", None)
    if inputs:
        record["inputs"] = inputs
    return json.loads(json.dumps(record))


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _load_cached(images_dir: Path, sfm_dir: Path) -> SfMResult:
    record = json.loads((sfm_dir / "sfm.json").read_text())
    model_dir = sfm_dir / "dense" / "sparse"
    views, points, _ = views_from_reconstruction(
        _read_model(model_dir), sfm_dir / "dense" / "images"
    )
    _check_images_exist(views, "SfM result")
    if images_dir.is_dir():
        now = set(_list_photos(images_dir))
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


def _extract(
    database: Path,
    images_dir: Path,
    names: list[str],
    config: SfMConfig,
    dev,
    mask_dir: Path | None = None,
) -> None:
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = config.camera_model
    if mask_dir is not None:  # mask of image NAME: mask_dir/NAME.png, black = no features
        reader.mask_path = str(mask_dir)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = config.max_image_size
    extraction.num_threads = colmap_threads(config.num_threads)
    extraction.use_gpu = dev == pycolmap.Device.cuda
    extraction.sift.max_num_features = config.max_num_features
    # images enter the database in name order first: the extractor's threads would otherwise
    # number them as they finish, and the mapper's choices depend on the image ids
    pycolmap.Database.open(str(database)).close()
    pycolmap.import_images(
        str(database),
        str(images_dir),
        _CAMERA_MODES[config.camera_mode],
        image_names=names,
        options=reader,
    )
    pycolmap.extract_features(
        str(database),
        str(images_dir),
        image_names=names,
        camera_mode=_CAMERA_MODES[config.camera_mode],
        reader_options=reader,
        extraction_options=extraction,
        device=dev,
    )


_GUIDED_RECORDS = ("none", "all", "unregistered")  # matches.done: which pairs ran guided


def _pairing(config: SfMConfig, names: list[str]) -> str:
    """The pairing of the first matching pass: ``exhaustive``, ``retrieval`` or
    ``sequential`` (``config.pairing``, resolved when ``auto``; retrieval falls back when a
    name cannot go into COLMAP's pair list)."""
    n, mode = len(names), config.pairing
    if mode == "auto":
        if n > config.exhaustive_max_images:
            mode = "sequential"
        else:
            mode = "retrieval" if n >= config.retrieval_min_images else "exhaustive"
    if mode == "retrieval" and not _listable(names):
        mode = "exhaustive" if n <= config.exhaustive_max_images else "sequential"
        log.warning("image names with spaces cannot go into a pair list: %s matching", mode)
    return mode


def _listable(names: list[str]) -> bool:
    """Whether COLMAP's pair-list reader (one ``NAME1 NAME2`` per line, ``#`` comments) can
    name these images."""
    return not any(any(c.isspace() for c in n) or n.startswith("#") for n in names)


def _write_pairs(path: Path, names: list[str], pairs: list[tuple[int, int]]) -> Path:
    atomic_write_text(path, "".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    return path


def _image_ids(database: Path) -> dict[str, int]:
    db = pycolmap.Database.open(str(database))
    try:
        return {img.name: int(img.image_id) for img in db.read_all_images()}
    finally:
        db.close()


def _retrieval_pairs(database: Path, names: list[str], config: SfMConfig) -> list[tuple[int, int]]:
    """Retrieval pairs (:func:`retrieval.retrieval_pairs`) of ``names`` (indices into it) from
    the SIFT descriptors in the database."""
    ids = _image_ids(database)
    db = pycolmap.Database.open(str(database))
    try:
        pairs, _ = retrieval_pairs(
            len(names),
            lambda i: np.asarray(db.read_descriptors(ids[names[i]]).data),
            config.retrieval_neighbors,
            config.retrieval_sequential,
            num_words=config.retrieval_words,
            seed=max(config.seed, 0),
        )
    finally:
        db.close()
    return pairs


def _match_and_record(
    database: Path,
    sfm_dir: Path,
    names: list[str],
    config: SfMConfig,
    dev,
    guided: bool,
    progress: ProgressFn,
) -> dict:
    """Match afresh (earlier matches are cleared) the pairs of :func:`_pairing`, guided or not,
    and record how in ``matches.done``; returns the record."""
    done = sfm_dir / "matches.done"
    done.unlink(missing_ok=True)
    db = pycolmap.Database.open(str(database))
    try:
        db.clear_matches()
        db.clear_two_view_geometries()
    finally:
        db.close()
    mode = _pairing(config, names)
    pairs_path = None
    if mode == "retrieval":
        task = f"SfM: selecting pairs by retrieval ({len(names)} images)"
        progress(task, 0, None)
        pairs = _retrieval_pairs(database, names, config)
        pairs_path = _write_pairs(sfm_dir / "match_pairs.txt", names, pairs)
        progress(task, 1, 1)
        log.info("SfM: %d retrieval pairs of %d images", len(pairs), len(names))
    ours = guided and config.guided_matcher == "raymvs"  # COLMAP matches unguided first
    task = "SfM: matching" + (" (guided)" if guided and not ours else "")
    progress(task, 0, None)
    _match(database, mode, config, dev, guided and not ours, pairs_path)
    progress(task, 1, 1)
    if ours:
        rematch_guided(database, None, config, progress)
    record = {"pairing": mode, "guided": "all" if guided else "none"}
    atomic_write_text(done, json.dumps(record) + "\n")
    return record


_F_CONFIGS = ("CALIBRATED", "UNCALIBRATED")  # geometries guided by F; by H:
_H_CONFIGS = ("PLANAR", "PANORAMIC", "PLANAR_OR_PANORAMIC")


def rematch_guided(
    database: str | os.PathLike,
    pairs: list[tuple[str, str]] | None,
    config: SfMConfig,
    progress: ProgressFn = no_progress,
) -> int:
    """Guided matching by :mod:`raymvs_cli.sfm.guided_matching` of the verified pairs in
    ``database`` (``pairs``: only these ``(name1, name2)``; None: all): each pair's inlier
    matches are replaced by the guided matches under its verified F (or H), with COLMAP's
    default matching and verification tolerances. A pair whose guided matches are fewer than
    verification's minimum keeps its matches. Pairs run on ``config.num_threads`` threads.

    Returns:
        the number of pairs matched again.
    """
    tolerances = pycolmap.TwoViewGeometryOptions()
    sift = pycolmap.SiftMatchingOptions()
    kinds = {int(getattr(pycolmap.TwoViewGeometryConfiguration, n)): "F" for n in _F_CONFIGS}
    kinds |= {int(getattr(pycolmap.TwoViewGeometryConfiguration, n)): "H" for n in _H_CONFIGS}
    db = pycolmap.Database.open(str(database))
    try:
        name_of = {int(img.image_id): img.name for img in db.read_all_images()}
        wanted = None if pairs is None else {tuple(sorted(p)) for p in pairs}
        jobs = []
        for pair_id, geometry in zip(*db.read_two_view_geometries(), strict=True):
            ids = tuple(int(i) for i in pycolmap.pair_id_to_image_pair(pair_id))
            kind = kinds.get(int(geometry.config))
            if kind is None or len(geometry.inlier_matches) == 0:
                continue  # unverified or degenerate: nothing to guide by
            if wanted is not None and tuple(sorted(name_of[i] for i in ids)) not in wanted:
                continue
            jobs.append((ids, geometry, kind))
        used = sorted({i for ids, _, _ in jobs for i in ids})
        xy = {i: np.ascontiguousarray(db.read_keypoints(i)[:, :2], dtype=np.float64) for i in used}
        desc = {i: db.read_descriptors(i).data for i in used}

        def match(job) -> np.ndarray:
            (a, b), geometry, kind = job
            matrix = geometry.F if kind == "F" else geometry.H
            return guided_matches(
                xy[a],
                xy[b],
                desc[a],
                desc[b],
                kind,
                matrix,
                max_error=tolerances.ransac.max_error,
                max_ratio=sift.max_ratio,
                max_distance=sift.max_distance,
                cross_check=sift.cross_check,
            )

        task = f"SfM: matching (guided, {len(jobs)} pairs)"
        progress(task, 0, len(jobs))
        threads = colmap_threads(config.num_threads)
        with ThreadPoolExecutor(threads if threads > 0 else os.cpu_count() or 1) as pool:
            for k, (job, found) in enumerate(zip(jobs, pool.map(match, jobs), strict=True)):
                (a, b), geometry, _ = job
                if len(found) >= tolerances.min_num_inliers:
                    geometry.inlier_matches = found.astype(np.uint32)
                    db.update_two_view_geometry(a, b, geometry)
                progress(task, k + 1, len(jobs))
    finally:
        db.close()
    return len(jobs)


def guided_pairs(
    database: str | os.PathLike,
    registered: set[str],
    weak_inliers: int = 0,
) -> list[tuple[str, str]]:
    """The pairs the auto guided pass re-matches (``guided_scope="unregistered"``): verified
    pairs (at least one inlier) that involve an image not in ``registered``, plus verified
    pairs with fewer than ``weak_inliers`` inliers. Guided matching starts from a pair's
    verified geometry, so an unverified pair would come out as it is.

    Returns:
        ``(name1, name2)`` sorted, in the database's order within a pair.
    """
    db = pycolmap.Database.open(str(database))
    try:
        name_of = {int(img.image_id): img.name for img in db.read_all_images()}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    out = []
    for pair_id, count in zip(pair_ids, inliers, strict=True):
        if count <= 0:
            continue
        a, b = (name_of[int(i)] for i in pycolmap.pair_id_to_image_pair(pair_id))
        if a not in registered or b not in registered or count < weak_inliers:
            out.append((a, b))
    return sorted(out)


def _guided_pass(
    database: Path,
    images_dir: Path,
    sfm_dir: Path,
    names: list[str],
    config: SfMConfig,
    dev,
    rec,
    progress: ProgressFn,
):
    """Auto guided matching after a first model ``rec`` (None: no model) left images out:
    re-match guided the pairs of ``config.guided_scope``, map again, and return the model
    registering more images (an error when there is none)."""
    registered = (
        set() if rec is None else {im.name for im in rec.images.values() if _call(im.has_pose)}
    )
    done = sfm_dir / "matches.done"
    scope = config.guided_scope
    if scope == "unregistered" and not _listable(names):
        log.warning("image names with spaces cannot go into a pair list: all pairs run guided")
        scope = "all"
    if scope == "all":
        pairs = None
    else:
        pairs = guided_pairs(database, registered, config.guided_weak_inliers)
    log.info(
        "SfM registered %d of %d images; matching again with guided matching (%s)",
        len(registered),
        len(names),
        "all pairs" if pairs is None else f"{len(pairs)} pairs",
    )
    if config.guided_matcher == "raymvs" and (pairs is None or pairs):
        # guided from the verified geometries in the database: nothing to match afresh
        record = _read_json(done) or {}
        done.unlink(missing_ok=True)  # interrupted from here on: the next run matches afresh
        count = rematch_guided(database, pairs, config, progress)
        if pairs is None:
            record.update(guided="all")
        else:
            record.update(guided="unregistered", guided_pairs=count)
        atomic_write_text(done, json.dumps(record) + "\n")
    elif pairs is None:
        _match_and_record(database, sfm_dir, names, config, dev, True, progress)
    elif pairs:
        record = _read_json(done) or {}
        done.unlink(missing_ok=True)  # interrupted from here on: the next run matches afresh
        ids = _image_ids(database)
        db = pycolmap.Database.open(str(database))
        try:  # COLMAP skips a pair already matched and verified: drop them first
            for a, b in pairs:
                db.delete_matches(ids[a], ids[b])
                db.delete_two_view_geometry(ids[a], ids[b])
        finally:
            db.close()
        path = sfm_dir / "guided_pairs.txt"
        atomic_write_text(path, "".join(f"{a} {b}\n" for a, b in pairs))
        task = f"SfM: matching (guided, {len(pairs)} pairs)"
        progress(task, 0, None)
        _match(database, "pairs", config, dev, True, path)
        record.update(guided="unregistered", guided_pairs=len(pairs))
        atomic_write_text(done, json.dumps(record) + "\n")
        progress(task, 1, 1)
    else:  # nothing guidance could change: the first model stands
        if rec is None:
            _no_model_error(images_dir, sfm_dir)
        record = _read_json(done) or {}
        record.update(guided="unregistered", guided_pairs=0)
        atomic_write_text(done, json.dumps(record) + "\n")
        return rec
    again = _map(database, images_dir, sfm_dir, config, len(names), progress, rec is None)
    if again is not None and (rec is None or _num_registered(again) >= _num_registered(rec)):
        return again
    return rec


def _match(
    database: Path, mode: str, config: SfMConfig, dev, guided: bool, pairs_path: Path | None
) -> None:
    """One COLMAP matching pass: ``exhaustive``, ``sequential``, or ``retrieval`` / ``pairs``
    (the pair list at ``pairs_path``)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = colmap_threads(config.num_threads)
    matching.use_gpu = dev == pycolmap.Device.cuda
    matching.guided_matching = guided
    verification = pycolmap.TwoViewGeometryOptions()
    if config.seed >= 0:  # each pair's RANSAC seeded: the same matches whatever the threads
        verification.ransac.random_seed = config.seed
    common = dict(matching_options=matching, verification_options=verification, device=dev)
    if mode == "exhaustive":
        pycolmap.match_exhaustive(str(database), **common)
    elif mode == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = config.sequential_overlap
        pairing.quadratic_overlap = True
        pycolmap.match_sequential(str(database), pairing_options=pairing, **common)
    else:
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pairs_path)
        pycolmap.match_image_pairs(str(database), pairing_options=pairing, **common)


def _no_model_error(images_dir: Path, sfm_dir: Path):
    raise RaymvsError(
        f"{images_dir}: SfM registered no images (no initial image pair found; are the "
        f"photos overlapping and textured? COLMAP log: {sfm_dir})"
    )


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


MAX_PRINCIPAL_SHIFT = 0.04
"""The final bundle adjustment's principal points are kept only if none moved by more than this
share of its image's long side (a photo cropped off-centre rarely goes further). A walk around
an object at one height leaves the vertical coordinate unconstrained: on such a test rig it
drifted by a quarter of the image, the focal length with it."""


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


def _map(
    database: Path,
    images_dir: Path,
    sfm_dir: Path,
    config: SfMConfig,
    num_images: int,
    progress: ProgressFn,
    required: bool = True,
):
    """Incremental mapping; returns the model with the most registered images (None when
    there is none and not ``required``; an error when it is)."""
    models_dir = sfm_dir / "models"
    if models_dir.exists():
        shutil.rmtree(models_dir)
    models_dir.mkdir(parents=True)
    options = mapping_options(config)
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
        options=options,
        initial_image_pair_callback=on_first_pair,
        next_image_callback=on_next_image,
    )
    if not models:
        if not required:
            return None
        _no_model_error(images_dir, sfm_dir)
    best = max(models.values(), key=_num_registered)
    progress(task, num_images, num_images)
    log.info(
        "SfM: %d model(s); the largest has %d of %d images and %d points",
        len(models),
        _num_registered(best),
        num_images,
        best.num_points3D(),
    )
    return best
