"""raymvs: photos -> cameras (SfM) -> per-view depth (RayMVSNet) -> fusion -> coloured points.

Python API (see :mod:`raymvs_cli.api`)::

    from raymvs_cli import reconstruct, preset

    summary = reconstruct("photos/", "scan.ply", config=preset("fast"))
    print(f"{summary.points:,} points in {summary.work_dir}")

The names below are imported on first use, so ``import raymvs_cli`` (and ``raymvs --help``)
stays light: torch, OpenCV and pycolmap load only when a reconstruction needs them. Importing
the package changes nothing in the process; the settings that must precede torch (how idle
threads wait, how freed memory is kept) are one explicit call,
:func:`raymvs_cli.core.runtime.prepare_process`, which ``reconstruct`` and the CLI make.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> module that defines it (imported lazily by __getattr__)
_LAZY: dict[str, str] = {
    "reconstruct": "raymvs_cli.api",
    "resolve_config": "raymvs_cli.api",
    "ReconstructConfig": "raymvs_cli.config",
    "preset": "raymvs_cli.config",
    "PRESETS": "raymvs_cli.config",
    "RunSummary": "raymvs_cli.pipeline",
    "RaymvsError": "raymvs_cli.core.errors",
    "poisson_mesh": "raymvs_cli.mvs.mesh",
}

__all__ = [
    "PRESETS",
    "RaymvsError",
    "ReconstructConfig",
    "RunSummary",
    "__version__",
    "poisson_mesh",
    "preset",
    "reconstruct",
    "resolve_config",
]

if TYPE_CHECKING:  # for type checkers and IDEs; at run time __getattr__ imports on demand
    from .api import reconstruct, resolve_config
    from .config import PRESETS, ReconstructConfig, preset
    from .core.errors import RaymvsError
    from .mvs.mesh import poisson_mesh
    from .pipeline import RunSummary


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'raymvs_cli' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
