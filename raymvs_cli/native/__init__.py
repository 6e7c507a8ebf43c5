"""Native CPU kernels for the depth stage's gather-bound loops (a speed trick for inference,
not another function): the cost volume, the NCC refinement's search and the ray samples' NCC
as C loops (``src/``), the same numbers as the PyTorch code to float rounding.

:mod:`.build` finds a C compiler, compiles the kernels once per machine into a cache and loads
them (why at run time: its docstring); :mod:`.abi` declares the C functions' signatures;
:mod:`.kernels` holds the checked wrappers the models call. This package imports nothing of
raymvs_cli but the core: the models call it, not the other way round.
"""

from .build import MODES, cache_dir, compile_mode, find_compiler, library
from .kernels import cost_volume, ncc_profile, ray_ncc

__all__ = [
    "MODES",
    "cache_dir",
    "compile_mode",
    "cost_volume",
    "find_compiler",
    "library",
    "ncc_profile",
    "ray_ncc",
]
