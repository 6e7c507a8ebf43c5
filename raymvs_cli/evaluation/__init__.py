"""Evaluation of reconstructions: point clouds (DTU, Tanks-and-Temples style, generic), depth maps.

- :mod:`.cloud`: accuracy / completeness / F-score of a cloud against a GT cloud.
- :mod:`.dtu`: the official DTU protocol (ObsMask, ground plane, STL points).
- :mod:`.tanks`: precision / recall / F-score at tau in a crop volume (not the official numbers).
- :mod:`.align`: Umeyama similarity from estimated to GT camera centres.
- :mod:`.depth_eval`: depth maps of a folder against a scene's GT depth, accuracy curves.
- :mod:`.metrics`: depth-map accuracy shares and their tables.
"""

from .align import align_cams, apply_similarity, umeyama
from .cloud import evaluate_cloud, min_spacing_filter
from .depth_eval import evaluate_depth_dir, plot_error_curves
from .dtu import evaluate_dtu
from .tanks import evaluate_tanks, read_crop

__all__ = [
    "align_cams",
    "apply_similarity",
    "evaluate_cloud",
    "evaluate_depth_dir",
    "evaluate_dtu",
    "evaluate_tanks",
    "min_spacing_filter",
    "plot_error_curves",
    "read_crop",
    "umeyama",
]
