"""Reading and writing photos: always uint8 RGB (H, W, 3), upright as the camera meant it.

- EXIF orientation is applied (the photo as a viewer shows it). The orientation tag is read from
  the file header (Pillow) and applied here, so :func:`read_image` and :func:`image_size` agree
  by construction, whatever each decoder does with EXIF for each format (TIFF: Pillow's reader
  orients the pixels itself).
- Grayscale becomes 3 channels, alpha is dropped, 16-bit becomes 8-bit (``value >> 8``).
- Decoding uses OpenCV; Pillow is the fallback for files OpenCV cannot decode.
"""

from __future__ import annotations

import io
import logging
import os
from pathlib import Path

import cv2
import numpy as np

from ..core.errors import RaymvsError
from .atomic import atomic_write_bytes

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
_EXIF_ORIENTATION = 0x0112


def _header(path: Path, data: bytes | None = None) -> tuple[tuple[int, int], int, str] | None:
    """((width, height), EXIF orientation 1..8 still to apply, format) or None if unreadable.

    Pillow's TIFF reader applies the TIFF orientation tag itself (size and pixels come upright),
    so for TIFF the orientation still to apply is 1.
    """
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib / scikit-image
        return None
    try:
        with Image.open(io.BytesIO(data) if data is not None else path) as img:
            size, fmt = img.size, str(img.format)
            try:
                orientation = int(img.getexif().get(_EXIF_ORIENTATION, 1))
            except Exception:  # noqa: BLE001 - a broken EXIF block must not hide the pixels
                orientation = 1
    except Exception:  # noqa: BLE001 - Pillow raises many types for unreadable files
        return None
    if fmt == "TIFF" or not 1 <= orientation <= 8:
        orientation = 1
    return size, orientation, fmt


def apply_exif_orientation(image: np.ndarray, orientation: int) -> np.ndarray:
    """Turn a stored (H, W, ...) array into the upright image for EXIF orientation 1..8."""
    if orientation == 2:  # mirrored horizontally
        image = image[:, ::-1]
    elif orientation == 3:  # rotated 180
        image = image[::-1, ::-1]
    elif orientation == 4:  # mirrored vertically
        image = image[::-1]
    elif orientation == 5:  # transpose (mirror across the main diagonal)
        image = np.swapaxes(image, 0, 1)
    elif orientation == 6:  # stored rotated 90 CCW -> rotate 90 CW
        image = np.rot90(image, -1)
    elif orientation == 7:  # transverse (mirror across the anti-diagonal)
        image = np.swapaxes(image[::-1, ::-1], 0, 1)
    elif orientation == 8:  # stored rotated 90 CW -> rotate 90 CCW
        image = np.rot90(image, 1)
    return np.ascontiguousarray(image)


def _to_rgb8(image: np.ndarray) -> np.ndarray:
    """Any decoded (H, W[, C]) array -> uint8 (H, W, 3); input colour order is kept."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        image = np.clip(image.astype(np.float64), 0, 255).astype(np.uint8)
    if image.ndim == 2:
        image = image[:, :, None]
    if image.shape[2] == 1:
        image = np.repeat(image, 3, axis=2)
    return np.ascontiguousarray(image[:, :, :3])


def _decode_pil(data: bytes) -> np.ndarray | None:
    """Pillow fallback decode -> uint8 RGB as stored (no orientation applied), or None."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover
        return None
    try:
        with Image.open(io.BytesIO(data)) as img:
            img.load()
            if img.mode.startswith("I;16"):
                return _to_rgb8(np.asarray(img).astype(np.uint16))
            return _to_rgb8(np.asarray(img.convert("RGB")))
    except Exception:  # noqa: BLE001
        return None


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read a photo as uint8 RGB (H, W, 3), upright (EXIF orientation applied).

    Raises:
        RaymvsError: the file is missing, unreadable, corrupt or not an image.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RaymvsError(f"{path}: cannot read image ({exc.strerror or exc})") from exc
    header = _header(path, data)
    buf = np.frombuffer(data, dtype=np.uint8)
    image = None
    if header is None:
        # No Pillow, or Pillow cannot parse the header: let OpenCV apply EXIF itself.
        decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if decoded is not None:
            return np.ascontiguousarray(_to_rgb8(decoded)[:, :, ::-1])
    elif header[2] == "TIFF":
        # Both decoders apply TIFF orientation themselves (OpenCV 5 fails on some rotated TIFFs).
        image = _decode_pil(data)
        if image is None:
            decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            image = None if decoded is None else _to_rgb8(decoded)[:, :, ::-1]
    else:
        # Orientation is applied below from the header we read, the same for every format.
        decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        image = _decode_pil(data) if decoded is None else _to_rgb8(decoded)[:, :, ::-1]
    if image is None:
        raise RaymvsError(f"{path}: not a readable image (corrupt or unsupported format)")
    (w, h), orientation, _ = header
    if image.shape[:2] != (h, w):
        raise RaymvsError(
            f"{path}: decoded size {image.shape[1]}x{image.shape[0]} differs from the header "
            f"({w}x{h}); the file is probably corrupt"
        )
    return apply_exif_orientation(image, orientation)


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of the upright image (after EXIF rotation), from the header when possible."""
    path = Path(path)
    if not path.is_file():
        raise RaymvsError(f"{path}: image not found")
    header = _header(path)
    if header is None:
        h, w = read_image(path).shape[:2]
        return w, h
    (w, h), orientation, _ = header
    return (h, w) if orientation >= 5 else (w, h)


def write_image(path: str | os.PathLike, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write a uint8 (H, W, 3) RGB or (H, W) gray image atomically; format from the suffix.

    uint16 arrays are accepted for PNG/TIFF (written as 16-bit).
    """
    path = Path(path)
    image = np.asarray(rgb)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"write_image {path}: expected uint8 (or uint16), got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        image = image[:, :, ::-1]
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    elif image.ndim != 2:
        raise ValueError(f"write_image {path}: expected (H, W, 3) or (H, W), got {image.shape}")
    suffix = path.suffix.lower()
    if suffix not in IMAGE_EXTENSIONS:
        raise ValueError(f"write_image {path}: unknown image suffix {path.suffix!r}")
    params: list[int] = []
    if suffix in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    try:  # encoded in memory, so that a full disk is reported as such (OSError ENOSPC)
        ok, encoded = cv2.imencode(suffix, np.ascontiguousarray(image), params)
    except cv2.error as exc:
        raise RaymvsError(f"{path}: cannot encode image ({exc})") from exc
    if not ok:
        raise RaymvsError(f"{path}: cannot encode image")
    atomic_write_bytes(path, encoded.tobytes())


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files directly in ``folder`` (by extension, any case), sorted by name, not hidden."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RaymvsError(f"{folder}: image folder not found")
    return sorted(
        p
        for p in folder.iterdir()
        if not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()
    )


def exif_orientation(path: str | os.PathLike) -> int:
    """The EXIF orientation (1..8) :func:`read_image` applies to the stored pixels of ``path``
    (1 when there is none, for TIFF, or when the header cannot be read)."""
    header = _header(Path(path))
    return 1 if header is None else header[1]


def inverse_orientation(orientation: int) -> int:
    """The EXIF orientation that undoes ``orientation``: :func:`apply_exif_orientation` with it
    turns an upright image back into the stored pixels (6 and 8 are each other's inverse, the
    other six are their own)."""
    return {6: 8, 8: 6}.get(int(orientation), int(orientation))


def write_upright_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Copy the photo ``src`` to ``dst`` with its EXIF orientation applied to the pixels and
    reset to 1 (the other EXIF fields, e.g. the focal length, kept), atomically. A photo without
    a rotation is copied byte for byte. JPEGs are re-encoded at quality 95 without chroma
    subsampling; other formats losslessly."""
    from PIL import Image, ImageOps

    src, dst = Path(src), Path(dst)
    if exif_orientation(src) == 1:
        atomic_write_bytes(dst, src.read_bytes())
        return
    try:
        with Image.open(src) as img:
            upright = ImageOps.exif_transpose(img)
            exif = upright.getexif()
            exif[0x0112] = 1  # Orientation
            buf = io.BytesIO()
            fmt = img.format or "PNG"
            extra = {"quality": 95, "subsampling": 0} if fmt == "JPEG" else {}
            upright.save(buf, format=fmt, exif=exif.tobytes(), **extra)
    except (OSError, ValueError) as exc:
        raise RaymvsError(f"{src}: cannot write an upright copy ({exc})") from None
    atomic_write_bytes(dst, buf.getvalue())
