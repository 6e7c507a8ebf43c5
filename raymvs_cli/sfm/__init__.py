"""Structure from motion: photos -> calibrated, undistorted pinhole views + sparse points."""

from .run import (  # noqa: F401
    SfMResult,
    collect_images,
    list_photos,
    load_colmap_model,
    registered_image_names,
    run_sfm,
    undistort_masks,
)
