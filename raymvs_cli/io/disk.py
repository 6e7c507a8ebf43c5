"""Free space checks: a stage that is about to write much refuses to start on a nearly full disk.

A full disk in the middle of a stage is survivable (atomic writes keep every finished file,
:mod:`raymvs_cli.cli` turns ENOSPC into one line), but it wastes the stage's time up to there,
and a native writer (COLMAP's undistorter) may not report it at all. So the stages that write
the most check first with an estimate of what they write:

- SfM's undistortion: the photos' file sizes, scaled to the undistorted size;
- the depth stage: per view still to compute, its depth maps' pixels x (3 PFMs of 4 bytes, plus
  ~3 bytes of PNGs when they are saved);
- fusion: the points to write x their PLY record (12 bytes of position, 12 of normal, 3 of
  colour).

:func:`check_free_space` adds a margin to the estimate (``MARGIN`` x + ``RESERVE``), so that it
refuses only where the stage would fill the disk or nearly, not on every small disk.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from ..core.errors import RaymvsError

MARGIN = 1.2
"""Estimates are multiplied by this (PNG sizes vary with the content, files have overheads)."""
RESERVE = 16 * 2**20
"""Bytes added to every estimate: the small files a stage writes beside its outputs (records,
logs, the next stage's first files)."""


def with_margin(estimate: float) -> int:
    """The free bytes a stage that writes about ``estimate`` bytes asks for."""
    return int(MARGIN * max(estimate, 0.0)) + RESERVE


def free_bytes(path: str | os.PathLike) -> int | None:
    """Free bytes for an unprivileged writer on the file system that holds ``path`` (or its
    nearest existing parent); None when that cannot be told."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    try:
        return int(shutil.disk_usage(path).free)
    except OSError:
        return None


def _mib(n: int) -> str:
    return f"{n / 2**20:,.0f} MiB" if n >= 2**20 else f"{n / 2**10:,.0f} KiB"


def check_free_space(path: str | os.PathLike, needed_bytes: float, what: str) -> None:
    """Raise when the file system of ``path`` has less free space than a stage writing about
    ``needed_bytes`` there needs (:func:`with_margin`); ``what`` names the outputs ("the depth
    maps"). Nothing happens when the free space cannot be told.

    Raises:
        RaymvsError: one line naming ``path``, the space needed and the space free.
    """
    needed = with_margin(needed_bytes)
    free = free_bytes(path)
    if free is None or free >= needed:
        return
    raise RaymvsError(
        f"{path}: too little space left on the device for {what} (about {_mib(needed)} needed, "
        f"{_mib(free)} free); finished work is kept: free some space and rerun the command to "
        "resume"
    )


def depth_maps_bytes(views, depth_dir: str | os.PathLike, max_size: int, png: bool) -> float:
    """About how many bytes the depth stage writes for ``views`` (anything with ``name``,
    ``width``, ``height``): per view without a depth map in ``depth_dir`` yet, its maps at the
    network size (the long side at most ``max_size``) x 3 PFMs of 4 bytes a pixel (depth,
    confidence, coarse depth), plus ~3 bytes a pixel of PNGs with ``png``."""
    depth_dir = Path(depth_dir)
    per_pixel = 12 + (3 if png else 0)
    total = 0.0
    for view in views:
        if (depth_dir / f"{view.name}.pfm").is_file():
            continue  # done (a resumed run), or replaced file by file
        scale = min(1.0, max_size / max(view.width, view.height))
        total += round(view.width * scale) * round(view.height * scale) * per_pixel
    return total


def ply_bytes(points: int, normals: bool = True, colours: bool = True) -> float:
    """Bytes of a binary PLY of ``points`` points: 12 of position, 12 of normal, 3 of colour
    each, and its header."""
    return points * (12 + (12 if normals else 0) + (3 if colours else 0)) + 1024.0
