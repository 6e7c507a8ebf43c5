"""Every file format raymvs reads or writes, and the scene loaders.

- ``atomic``: write-to-temp-then-rename helpers used by every writer.
- ``pfm``: PFM depth / probability maps.
- ``mvsnet``: MVSNet camera files and ``pair.txt``.
- ``images``: photos as uint8 RGB, EXIF orientation applied.
- ``ply``: point clouds and meshes (binary writer; ASCII / binary reader, ``ply_parse``).
- ``scene``: the MVSNet scene layout <-> :class:`raymvs_cli.core.types.Scene`.
- ``dtu``: MVSNet's preprocessed DTU training layout.
- ``masks``: per-photo masks, read, checked and carried into each view's geometry.
- ``video``: the sharpest frames of a clip as photos.
- ``workdir``: the work folder's index of views (``views.json``) and its cameras.
- ``lock``: one run per work folder at a time (POSIX ``fcntl`` locks).

Import from the submodules (``from raymvs_cli.io.pfm import read_pfm``); this package imports
nothing so that light users do not pay for OpenCV.
"""
