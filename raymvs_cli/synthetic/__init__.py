"""Procedural object-on-table scenes ray-cast with exact ground truth (training data, fixtures).

Modules: ``textures`` (procedural + photo albedo, triplanar mapping), ``scene`` (meshes,
materials, lights), ``cameras`` (dtu / orbit / forward rigs), ``render`` (open3d ray casting,
shading, sensor model), ``generate`` (:class:`SynthConfig`, :func:`generate_scene`,
:func:`write_scene`, :func:`generate_dataset`).
"""

from .dataset import generate_dataset, write_scene
from .generate import SynthConfig, SynthScene, generate_scene

__all__ = ["SynthConfig", "SynthScene", "generate_dataset", "generate_scene", "write_scene"]
