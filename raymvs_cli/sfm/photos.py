"""The photos SfM reads: listing, readability, view names, camera sharing, upright copies.

Pure Python (no pycolmap): a photo folder is searched recursively (sub-folders may hold
different cameras), hidden entries skipped; image names are relative posix paths.
"""

from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..core.errors import RaymvsError
from ..core.progress import ProgressFn, no_progress
from ..io.images import IMAGE_EXTENSIONS, exif_orientation, read_image, write_upright_copy

log = logging.getLogger(__name__)

MIN_IMAGES = 3
"""Multi-view stereo needs at least this many readable photos (and registered views)."""


def view_name(image_name: str) -> str:
    """View name of a COLMAP image name: the relative path without suffix, ``/`` -> ``__``."""
    stem = image_name.rsplit(".", 1)[0] if "." in Path(image_name).name else image_name
    return stem.replace("\\", "/").replace("/", "__")


def photo_names(images_dir: Path) -> list[str]:
    """Image files under ``images_dir`` (recursive, hidden entries skipped), relative posix
    paths sorted by name."""
    names = []
    for root, dirs, files in os.walk(images_dir):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for f in files:
            if not f.startswith(".") and Path(f).suffix.lower() in IMAGE_EXTENSIONS:
                names.append((Path(root) / f).relative_to(images_dir).as_posix())
    return sorted(names)


def list_photos(images_dir: str | os.PathLike) -> dict[str, Path]:
    """``{image name: file}`` of the photos SfM would use from ``images_dir`` (recursive,
    hidden entries skipped; names are relative posix paths; nothing is decoded)."""
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        return {}
    return {name: images_dir / name for name in photo_names(images_dir)}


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
    names = photo_names(images_dir)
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


def rotated_photos(images_dir: Path, names: list[str]) -> list[str]:
    """The photos of ``names`` that carry an EXIF rotation (orientation other than 1)."""
    return [n for n in names if exif_orientation(images_dir / n) != 1]


def upright_photos(
    images_dir: Path, names: list[str], out_dir: Path, progress: ProgressFn = no_progress
) -> Path:
    """The folder SfM reads the photos from: ``images_dir`` itself, or, when some photos carry
    an EXIF rotation, ``out_dir`` with an upright copy of every photo (rotated pixels,
    orientation reset, other EXIF kept; the others copied as they are). COLMAP ignores the EXIF
    orientation and its undistorted copies keep the tag, so without this the cameras would
    describe the stored pixels while raymvs reads the photos upright (a phone photo held
    sideways or upside down: wrong depth, a cloud shown the wrong way up)."""
    rotated = rotated_photos(images_dir, names)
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
