"""PFM (portable float map) depth / probability maps, as used by MVSNet and its datasets.

Format: a header of three whitespace-separated tokens - ``Pf`` (1 channel) or ``PF`` (3),
``width height``, and a scale whose sign gives the byte order (negative = little endian) - then
one whitespace byte and raw float32 rows stored **bottom-up**. Arrays here are always top-down.
Real files vary in the header (``width height`` on one line or two, ``\\r\\n``, extra spaces), so
the header is parsed as tokens.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core.errors import RaymvsError
from .atomic import atomic_write_bytes

_WHITESPACE = b" \t\r\n\x0b\x0c"


def _read_token(data: bytes, pos: int, path: Path, what: str) -> tuple[bytes, int]:
    """The next whitespace-delimited token of ``data`` at or after ``pos``, and the end offset."""
    n = len(data)
    while pos < n and data[pos] in _WHITESPACE:
        pos += 1
    start = pos
    while pos < n and data[pos] not in _WHITESPACE:
        pos += 1
    if start == pos:
        raise RaymvsError(f"{path}: not a PFM file (header ends before the {what})")
    return data[start:pos], pos


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file.

    Returns:
        float32 array, (H, W) for ``Pf`` or (H, W, 3) for ``PF``, first row = top of the image.
    Raises:
        RaymvsError: missing file, bad header or truncated data (the message names the file).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RaymvsError(f"{path}: cannot read PFM file ({exc.strerror or exc})") from exc

    magic, pos = _read_token(data, 0, path, "type")
    if magic not in (b"Pf", b"PF"):
        shown = magic[:8].decode("latin-1")
        raise RaymvsError(f"{path}: not a PFM file (type {shown!r}, expected 'Pf' or 'PF')")
    channels = 1 if magic == b"Pf" else 3
    width_tok, pos = _read_token(data, pos, path, "width")
    height_tok, pos = _read_token(data, pos, path, "height")
    scale_tok, pos = _read_token(data, pos, path, "scale")
    try:
        width, height = int(width_tok), int(height_tok)
    except ValueError:
        raise RaymvsError(
            f"{path}: bad PFM size {width_tok.decode('latin-1')!r} x "
            f"{height_tok.decode('latin-1')!r}"
        ) from None
    if width <= 0 or height <= 0:
        raise RaymvsError(f"{path}: bad PFM size {width} x {height}")
    try:
        scale = float(scale_tok)
    except ValueError:
        raise RaymvsError(f"{path}: bad PFM scale {scale_tok.decode('latin-1')!r}") from None
    if scale == 0.0 or not np.isfinite(scale):
        raise RaymvsError(f"{path}: bad PFM scale {scale} (must be non-zero)")
    count = width * height * channels
    expected = count * 4
    # One whitespace byte separates the header from the data; some writers emit "\r\n". The data
    # is the last ``expected`` bytes when the file has exactly that layout.
    if len(data) - expected == pos + 2 and data[pos : pos + 2] == b"\r\n":
        pos += 2
    else:
        pos += 1
    available = len(data) - pos
    if available < expected:
        raise RaymvsError(
            f"{path}: truncated PFM file ({available} data bytes, expected {expected} for "
            f"{width}x{height}x{channels} float32)"
        )
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    array = np.frombuffer(data, dtype=dtype, count=count, offset=pos)
    shape = (height, width) if channels == 1 else (height, width, 3)
    return np.ascontiguousarray(array.reshape(shape)[::-1]).astype(np.float32, copy=False)


def write_pfm(path: str | os.PathLike, array: np.ndarray, little_endian: bool = True) -> None:
    """Write a (H, W) or (H, W, 3) array as a float32 PFM file, atomically.

    Rows are stored bottom-up as the format requires; the header is ``Pf\\nW H\\n-1.0\\n``
    (``1.0`` for big endian), which every common reader accepts.
    """
    path = Path(path)
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim == 2:
        magic = "Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        magic = "PF"
    else:
        raise ValueError(f"write_pfm {path}: array must be (H, W) or (H, W, 3), got {array.shape}")
    height, width = array.shape[:2]
    if height == 0 or width == 0:
        raise ValueError(f"write_pfm {path}: empty array {array.shape}")
    dtype = np.dtype("<f4" if little_endian else ">f4")
    body = np.ascontiguousarray(array[::-1], dtype=dtype).tobytes()
    header = f"{magic}\n{width} {height}\n{-1.0 if little_endian else 1.0}\n".encode("ascii")
    atomic_write_bytes(path, header + body)
