"""Pseudo-labels for self-training: a reconstruct work folder -> an MVSNet training scene.

The pipeline's own depth maps, where its geometric consistency filter kept them, serve as
ground truth for photos that have none (self-training on unlabeled photos, as KD-MVS, Ding et
al., ECCV 2022, does with consistency-checked pseudo depths). Steps of
:func:`export_pseudo_labels`:

1. Read the work folder's views (``views.json``: cameras, depth ranges, source ranking).
2. Per view with a depth map (``depth/NAME.pfm``) and the filter's mask (``masks/NAME_mask.png``):
   the depth where the mask keeps it, 0 elsewhere; the photo and camera resized to the depth
   map's size when the depth stage ran at a smaller one. Views with fewer than
   ``min_labelled`` labelled pixels are left out.
3. Write the MVSNet layout (``images/``, ``cams/``, ``pair.txt``, ``depths/``; view ids in the
   folder's order, pairs restricted to the exported views), which ``raymvs train`` reads like any
   synthetic scene. ``pseudo.json`` records the source folder, so an export is reused only for
   the same depth maps.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from ..core.errors import RaymvsError
from ..core.progress import ProgressFn, no_progress
from ..io.atomic import atomic_write_text
from ..io.images import read_image
from ..io.masks import file_digest
from ..io.pfm import read_pfm
from ..io.scene import write_mvsnet_scene
from ..io.workdir import load_prepared


def _labels(work_dir: Path, name: str) -> tuple[Path, Path] | None:
    depth, mask = work_dir / "depth" / f"{name}.pfm", work_dir / "masks" / f"{name}_mask.png"
    return (depth, mask) if depth.is_file() and mask.is_file() else None


def export_pseudo_labels(
    work_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    min_labelled: float = 0.01,
    progress: ProgressFn = no_progress,
) -> Path:
    """Write the pseudo-labelled scene of a finished ``reconstruct`` work folder (module steps).

    Args:
        work_dir: the run's work folder (``OUT_work`` of ``raymvs reconstruct``).
        out_dir: the scene folder to write (replaced when it holds another export).
        min_labelled: least share of labelled pixels for a view to be exported.
        progress: progress callback.
    Returns:
        ``out_dir``.
    Raises:
        RaymvsError: not a work folder, or fewer than 2 views with labels.
    """
    work_dir, out_dir = Path(work_dir), Path(out_dir)
    prepared = load_prepared(work_dir)
    found = {i: _labels(work_dir, v.name) for i, v in enumerate(prepared.views)}
    found = {i: paths for i, paths in found.items() if paths is not None}
    identity = {
        "work_dir": str(work_dir.resolve()),
        "min_labelled": min_labelled,
        "labels": {prepared.views[i].name: [file_digest(p) for p in found[i]] for i in found},
    }
    record = out_dir / "pseudo.json"
    if record.is_file():
        try:
            if json.loads(record.read_text())["identity"] == identity:
                return out_dir
        except (ValueError, KeyError, TypeError):
            pass
    views, images, depths, kept_ids, shares = [], [], [], [], {}
    task = f"pseudo-labels from {work_dir}"
    for k, (i, (depth_path, mask_path)) in enumerate(sorted(found.items())):
        progress(task, k, len(found))
        view = prepared.views[i]
        depth = read_pfm(depth_path).astype(np.float32)
        keep = read_image(mask_path)[..., 0] > 127
        if keep.shape != depth.shape:
            raise RaymvsError(f"{mask_path}: size {keep.shape} differs from {depth_path}")
        label = np.where(keep & np.isfinite(depth) & (depth > 0), depth, 0.0)
        share = float((label > 0).mean())
        shares[view.name] = round(share, 4)
        if share < min_labelled or view.image_path is None:
            continue
        h, w = depth.shape
        image = read_image(view.image_path)
        if image.shape[:2] != (h, w):
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
            view = view.resized(w, h)
        views.append(view)
        images.append(image)
        depths.append(label.astype(np.float32))
        kept_ids.append(i)
    progress(task, len(found), len(found))
    if len(views) < 2:
        raise RaymvsError(
            f"{work_dir}: {len(views)} view(s) with pseudo-labels (depth/NAME.pfm and "
            f"masks/NAME_mask.png with >= {min_labelled:.0%} kept pixels); need 2 or more "
            "(has the reconstruction finished?)"
        )
    index = {old: new for new, old in enumerate(kept_ids)}
    pairs = {
        index[ref]: [(index[s], score) for s, score in sources if s in index]
        for ref, sources in prepared.pairs.items()
        if ref in index
    }
    tmp = out_dir.with_name(out_dir.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    write_mvsnet_scene(tmp, views, images, pairs, depths)
    meta = {"identity": identity, "views": [v.name for v in views], "labelled_share": shares}
    atomic_write_text(tmp / "pseudo.json", json.dumps(meta, indent=1) + "\n")
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    return out_dir
