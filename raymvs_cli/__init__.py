"""raymvs: photos -> cameras (SfM) -> per-view depth (RayMVSNet) -> fusion -> coloured point cloud."""

__version__ = "0.1.0"
