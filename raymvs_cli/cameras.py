"""The cameras stage: calibrated views with depth ranges and ranked source views.

Cameras come from SfM on the photos (:mod:`raymvs_cli.sfm`), from an existing COLMAP model or
from an MVSNet scene (its cams and pair.txt). SfM and COLMAP models then give each view a depth
range from the sparse points it sees (:mod:`raymvs_cli.mvs.depth_range`) and its source views
(:mod:`raymvs_cli.mvs.view_selection`); an MVSNet scene brings both. The product,
:class:`~raymvs_cli.io.workdir.PreparedViews`, is written to ``work/views.json`` and
``work/pairs.txt``.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

from .config import ReconstructConfig
from .core.errors import RaymvsError
from .core.progress import ProgressFn, no_progress
from .io.atomic import atomic_write_text
from .io.masks import VIEW_MASKS, view_masks_of_photos
from .io.mvsnet import write_pair
from .io.workdir import PreparedViews, views_to_json
from .mvs.depth_range import with_depth_ranges
from .mvs.view_selection import prune_sources, select_views


def ranked_neighbours(config: ReconstructConfig) -> int:
    """Neighbours ranked per view: the depth sources first, then the further views the filter
    checks with (never fewer checking views than depth sources)."""
    return max(config.view_selection.num_src, config.filter.check_sources)


def prepare_views(
    images_dir: str | os.PathLike | None,
    work_dir: str | os.PathLike,
    config: ReconstructConfig,
    colmap_model: str | os.PathLike | None = None,
    mvsnet_scene: str | os.PathLike | None = None,
    overwrite: bool = False,
    device: str = "cpu",
    progress: ProgressFn = no_progress,
    masks: dict[str, Path] | None = None,
    sfm_inputs: dict | None = None,
) -> PreparedViews:
    """Cameras (SfM, COLMAP model or MVSNet scene), depth ranges and source views.

    Writes ``work/pairs.txt`` and ``work/views.json``; with ``masks`` (``inputs.input_masks``),
    each view's mask in its geometry into ``work/input_masks`` (SfM also extracts no features
    where they are zero). ``sfm_inputs``: more identity of the photos for the SfM cache (a
    clip's frames). SfM runs with ``config.sfm`` as given (see ``pipeline.stage_configs``).
    """
    work_dir = Path(work_dir)
    mask_dir = work_dir / VIEW_MASKS
    num_src = ranked_neighbours(config)
    if mvsnet_scene is not None:
        from .io.scene import load_mvsnet_scene

        scene = load_mvsnet_scene(mvsnet_scene)
        vs = config.view_selection
        pairs = {
            i: prune_sources(scene.pairs.get(i, []), num_src, vs.min_relative_score)
            for i in range(len(scene.views))
        }
        names = [v.name for v in scene.views]
        prepared = PreparedViews(
            scene.views, pairs, names, gt_depth_paths=scene.gt_depth_paths, source="mvsnet-scene"
        )
        if masks:
            prepared.masks = view_masks_of_photos(scene.views, masks, mask_dir)
    else:
        from . import sfm

        if images_dir is None:
            raise RaymvsError("an image folder is needed (or an MVSNet scene)")
        if colmap_model is not None:
            undistorted = work_dir / "colmap_model" / "dense"
            result = sfm.load_colmap_model(colmap_model, images_dir, undistorted)
            source = "colmap-model"
            distorted_model = Path(colmap_model)
        else:
            result = sfm.run_sfm(
                images_dir,
                work_dir,
                config.sfm,
                overwrite,
                device,
                progress,
                masks=masks,
                inputs=sfm_inputs,
            )
            source = "sfm"
            distorted_model = work_dir / "sfm" / "sparse"
        view_masks: dict[str, Path] = {}
        if masks:
            undistorted_model = None if result.model_dir == distorted_model else result.model_dir
            view_masks = sfm.undistort_masks(
                distorted_model, undistorted_model, images_dir, masks, mask_dir, progress
            )
        views = with_depth_ranges(result.views, result.points, config.depth_range)
        pairs = select_views(views, result.points, replace(config.view_selection, num_src=num_src))
        prepared = PreparedViews(
            views,
            pairs,
            result.registered,
            result.unregistered,
            result.skipped,
            source=source,
            masks=view_masks,
        )
    write_pair(work_dir / "pairs.txt", prepared.pairs)
    atomic_write_text(work_dir / "views.json", views_to_json(prepared))
    return prepared
