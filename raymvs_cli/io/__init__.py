"""Every file format raymvs reads or writes, and the scene loaders.

- ``atomic``: write-to-temp-then-rename helpers used by every writer.
- ``pfm``: PFM depth / probability maps.
- ``mvsnet``: MVSNet camera files and ``pair.txt``.
- ``images``: photos as uint8 RGB, EXIF orientation applied.
- ``ply``: point clouds (binary writer; ASCII / binary reader).
- ``scene``: the MVSNet scene layout <-> :class:`raymvs_cli.core.types.Scene`.
- ``dtu``: MVSNet's preprocessed DTU training layout.

Import from the submodules (``from raymvs_cli.io.pfm import read_pfm``); this package imports
nothing so that light users do not pay for OpenCV.
"""
