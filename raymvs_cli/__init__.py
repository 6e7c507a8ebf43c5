"""raymvs: photos -> cameras (SfM) -> per-view depth (RayMVSNet) -> fusion -> coloured points."""

__version__ = "0.1.0"
