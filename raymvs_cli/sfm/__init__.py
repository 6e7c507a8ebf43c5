"""Structure from motion: photos -> calibrated, undistorted pinhole views + sparse points.

The stage is :func:`run_sfm` (:mod:`raymvs_cli.sfm.run`); its modules, one job each: ``photos``
(listing, camera sharing, upright copies), ``colmap`` (pycolmap plumbing), ``matching``
(features, pairs, matches), ``retrieval`` and ``guided_matching`` (pair selection, guided
re-matching), ``mapping``, ``undistort`` (photos and masks), ``views`` (models -> views),
``native`` and ``child`` (the native stages in a child process).

The names below are imported on first use, so that the child process of the native stages,
which imports this package, loads only what its stage needs.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "SfMResult": "views",
    "collect_images": "photos",
    "list_photos": "photos",
    "load_colmap_model": "views",
    "photo_sizes": "views",
    "registered_image_names": "views",
    "run_sfm": "run",
    "undistort_masks": "undistort",
    "view_name": "photos",
    "warp_mask": "undistort",
}
__all__ = [
    "SfMResult",
    "collect_images",
    "list_photos",
    "load_colmap_model",
    "photo_sizes",
    "registered_image_names",
    "run_sfm",
    "undistort_masks",
    "view_name",
    "warp_mask",
]

if TYPE_CHECKING:  # for type checkers; at run time __getattr__ imports on demand
    from .photos import collect_images, list_photos, view_name
    from .run import run_sfm
    from .undistort import undistort_masks, warp_mask
    from .views import SfMResult, load_colmap_model, photo_sizes, registered_image_names


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
