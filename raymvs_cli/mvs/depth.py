"""Per-view depth inference, cached on disk.

:func:`infer_view` is a pure function of (reference view, source views, predictor, device): it
resizes the photos so the long side is at most ``max_size`` (sources to the reference's network
size, K adjusted exactly by :meth:`View.resized`), calls the predictor and returns its maps. A
distributed engine can run it per view. :func:`compute_view` is one reference view's whole stage
(infer, mask, write the maps and the cache record), the unit of work of every executor
(:mod:`raymvs_cli.mvs.executors`); :func:`run_depth` loops over the views, skipping those already on
disk (:func:`is_cached`, resumable), writing one view's maps in a thread while it infers the
next, and writes per view into ``depth_dir``::

    {name}.pfm         depth (H, W) at the network resolution, float32
    {name}_conf.pfm    confidence in [0, 1]
    {name}.png         colourised depth (turbo, within the view's depth range)
    {name}_conf.png    confidence as grey levels

The depth map's size defines its camera: ``view.resized(W, H)`` (see :func:`depth_view`).
With masks (``--masks``, see :mod:`raymvs_cli.io.masks`), each view's mask is resized to its depth
map (nearest neighbour) and the depth, confidence and extra depth maps are 0 outside it
(:func:`mask_maps`), so those pixels are never kept by the filter nor fused.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..config import DepthConfig
from ..core.errors import RaymvsError
from ..core.progress import ProgressFn, no_progress
from ..core.types import View
from ..io.atomic import atomic_write_text
from ..io.images import read_image, write_image
from ..io.masks import mask_digest, read_mask, resize_mask
from ..io.pfm import read_pfm, write_pfm
from ..viz.colormaps import colorize_depth

log = logging.getLogger(__name__)

Predictor = Callable[..., dict]
"""``predictor(images (V, 3, H, W) float32 in [0, 1], K (V, 3, 3), cam_from_world (V, 4, 4),
depth_min, depth_max, device=...) -> {"depth": (H, W), "confidence": (H, W), ...}`` for the
reference view (index 0), e.g. ``functools.partial(inference.predict_depth, model)``."""


def network_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """(w, h) with the long side at most ``max_size`` (never upscaled), aspect kept."""
    s = min(1.0, max_size / max(width, height))
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


def load_image(view: View, width: int, height: int) -> np.ndarray:
    """(height, width, 3) uint8 photo of ``view`` resized to the given size.

    Raises:
        RaymvsError: the file is missing or unreadable, or its size differs from the view's.
    """
    if view.image_path is None:
        raise RaymvsError(f"view {view.name}: no image file")
    image = read_image(view.image_path)
    if image.shape[:2] != (view.height, view.width):
        raise RaymvsError(
            f"{view.image_path}: image is {image.shape[1]}x{image.shape[0]} but its camera is "
            f"{view.width}x{view.height}"
        )
    if (width, height) == (view.width, view.height):
        return image
    shrink = width < view.width and height < view.height
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interp)


class PhotoMemo:
    """:func:`load_image` with the most recently used photos kept decoded, up to ``max_bytes``.

    Neighbouring reference views share most of their source photos, so along a run of views a
    photo would otherwise be decoded (and its EXIF read, and it resized) once for every view it
    serves, about 1 + the number of sources times: in ``reconstruct`` of 12 views at 640x512
    that decoding was 6 % of the depth stage's time (py-spy; RESULTS.md, entry "2026-12-25
    (4c13061)"). Kept images are read-only; the cache key is the photo's path and sizes.
    """

    def __init__(self, max_bytes: int = 256 << 20) -> None:
        self.max_bytes = max_bytes
        self._images: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._bytes = 0

    def __call__(self, view: View, width: int, height: int) -> np.ndarray:
        key = (str(view.image_path), view.width, view.height, width, height)
        image = self._images.get(key)
        if image is not None:
            self._images.move_to_end(key)
            return image
        image = load_image(view, width, height)
        image.setflags(write=False)
        self._images[key] = image
        self._bytes += image.nbytes
        while self._bytes > self.max_bytes and len(self._images) > 1:
            _, old = self._images.popitem(last=False)
            self._bytes -= old.nbytes
        return image


def infer_view(
    ref: View,
    srcs: Sequence[View],
    predictor: Predictor,
    device: str = "cpu",
    max_size: int = 1600,
    load: Callable[[View, int, int], np.ndarray] = load_image,
) -> dict[str, np.ndarray]:
    """Depth of ``ref`` from its sources.

    Args:
        ref: reference view with its depth range set (0 < depth_min < depth_max).
        srcs: source views (at least one); resized to the reference's network size.
        predictor: see :data:`Predictor`.
        device: passed to the predictor.
        max_size: long side of the network input (the photo's size if smaller).
        load: ``load(view, width, height)`` -> the view's photo at that size, as
            :func:`load_image` (a :class:`PhotoMemo` along a run of views).
    Returns:
        the predictor's maps for the reference, each (h, w) (``"sdf"``: (K, h, w)) at the
        network size ``network_size(ref.width, ref.height, max_size)``.
    """
    if not srcs:
        raise RaymvsError(f"view {ref.name}: no source views")
    if not 0 < ref.depth_min < ref.depth_max:
        raise RaymvsError(f"view {ref.name}: invalid depth range {ref.depth_min}..{ref.depth_max}")
    w, h = network_size(ref.width, ref.height, max_size)
    views = [ref, *srcs]
    images = np.stack([load(v, w, h) for v in views]).astype(np.float32) / 255.0
    resized = [v.resized(w, h) for v in views]
    out = predictor(
        np.ascontiguousarray(images.transpose(0, 3, 1, 2)),
        np.stack([v.K for v in resized]).astype(np.float32),
        np.stack([v.cam_from_world for v in resized]).astype(np.float32),
        float(ref.depth_min),
        float(ref.depth_max),
        device=device,
    )
    for key in ("depth", "confidence"):
        if key not in out or np.asarray(out[key]).shape != (h, w):
            got = None if key not in out else np.asarray(out[key]).shape
            raise RuntimeError(f"predictor returned {key} of shape {got}, expected {(h, w)}")
    return {k: np.asarray(v, dtype=np.float32) for k, v in out.items()}


def depth_view(view: View, depth: np.ndarray) -> View:
    """The camera of a depth map of ``view`` (its size defines the resize)."""
    h, w = depth.shape[:2]
    return view if (w, h) == (view.width, view.height) else view.resized(w, h)


def depth_paths(depth_dir: Path, name: str) -> tuple[Path, Path]:
    """(depth PFM, confidence PFM) of view ``name``."""
    return depth_dir / f"{name}.pfm", depth_dir / f"{name}_conf.pfm"


def confidence_to_rgb(conf: np.ndarray) -> np.ndarray:
    """(H, W) in [0, 1] -> (H, W, 3) uint8 grey levels (non-finite = black)."""
    c = np.nan_to_num(np.asarray(conf, dtype=np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    g = np.round(np.clip(c, 0, 1) * 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


EXTRA_MAPS = {"coarse_depth": "coarse", "depth_network": "network"}
"""Depth maps written beside the depth when present: map key -> file-name suffix."""


def write_maps(
    out_dir: Path,
    name: str,
    view: View,
    maps: dict[str, np.ndarray],
    png: bool = True,
    extras: Sequence[str] = ("coarse_depth",),
) -> None:
    """Write depth / confidence and the ``extras`` present in ``maps`` (keys of EXTRA_MAPS) as
    PFM (+ PNG), atomically.

    The depth PFM is written last: its presence marks the view as done.
    """
    depth_pfm, conf_pfm = depth_paths(out_dir, name)
    lo, hi = view.depth_min, view.depth_max
    rng = (lo, hi) if 0 < lo < hi else (None, None)
    if png:
        write_image(out_dir / f"{name}_conf.png", confidence_to_rgb(maps["confidence"]))
        write_image(out_dir / f"{name}.png", colorize_depth(maps["depth"], None, *rng))
    for key in extras:
        if key in maps and maps[key].shape == maps["depth"].shape:
            suffix = EXTRA_MAPS[key]
            write_pfm(out_dir / f"{name}_{suffix}.pfm", maps[key])
            if png:
                write_image(out_dir / f"{name}_{suffix}.png", colorize_depth(maps[key], None, *rng))
    write_pfm(conf_pfm, maps["confidence"])
    write_pfm(depth_pfm, maps["depth"])


def mask_maps(maps: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """``maps`` with depth, confidence and the EXTRA_MAPS set to 0 where ``mask`` is False.

    Args:
        maps: the predictor's maps, ``"depth"`` (H, W) among them.
        mask: (H, W) bool at the depth map's size (``masks.resize_mask``), True = kept.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != maps["depth"].shape:
        raise ValueError(f"mask_maps: mask {mask.shape} for depth {maps['depth'].shape}")
    out = dict(maps)
    for key in ("depth", "confidence", *EXTRA_MAPS):
        if key in out and np.shape(out[key]) == mask.shape:
            out[key] = np.where(mask, out[key], 0).astype(np.float32)
    return out


def load_depth(depth_dir: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(depth, confidence) of view ``name`` from the cache."""
    depth_pfm, conf_pfm = depth_paths(depth_dir, name)
    depth, conf = read_pfm(depth_pfm), read_pfm(conf_pfm)
    if depth.shape != conf.shape:
        raise RaymvsError(f"{conf_pfm}: size {conf.shape} differs from {depth_pfm} {depth.shape}")
    return depth, conf


def cache_record(
    view: View,
    srcs: Sequence[View],
    max_size: int,
    fingerprint: dict[str, Any] | None,
    mask: str | None = None,
) -> dict[str, Any]:
    """What a cached depth map was computed from: its sources, depth range, input size, the
    caller's ``fingerprint`` (weights, predictor options) and, with a mask, the mask's digest
    (``masks.mask_digest``). A cached map is reused only when this record is unchanged, so a
    run with other weights, sources, options or masks recomputes."""
    w, h = network_size(view.width, view.height, max_size)
    record = {
        "sources": [v.name for v in srcs],
        "depth_range": [round(float(view.depth_min), 9), round(float(view.depth_max), 9)],
        "size": [w, h],
        "predictor": fingerprint or {},
    }
    if mask is not None:
        record["mask"] = mask
    return record


def _record_path(depth_dir: Path, name: str) -> Path:
    return depth_dir / f"{name}.json"


def is_cached(depth_dir: Path, view: View, record: dict[str, Any]) -> bool:
    """Whether ``depth_dir`` holds the depth map of ``view`` made from the inputs of ``record``
    (:func:`cache_record`): depth, confidence and record present, the record equal, the depth
    map of the recorded size."""
    depth_pfm, conf_pfm = depth_paths(depth_dir, view.name)
    rec = _record_path(depth_dir, view.name)
    if not (depth_pfm.is_file() and conf_pfm.is_file() and rec.is_file()):
        return False
    try:
        if json.loads(rec.read_text()) != json.loads(json.dumps(record)):
            return False
        shape = read_pfm(depth_pfm).shape
    except (RaymvsError, ValueError, OSError):
        return False
    w, h = record["size"]
    return shape == (h, w)


def view_mask(view: View, mask_file: str | os.PathLike | None) -> np.ndarray | None:
    """The (height, width) bool mask of ``view`` read from ``mask_file`` (None: no mask).

    Raises:
        RaymvsError: unreadable mask, or not of the view's size.
    """
    if mask_file is None:
        return None
    mask = read_mask(mask_file)
    if mask.shape != (view.height, view.width):
        raise RaymvsError(
            f"{mask_file}: mask is {mask.shape[1]}x{mask.shape[0]} but view "
            f"{view.name} is {view.width}x{view.height}"
        )
    return mask


def view_record(
    view: View,
    srcs: Sequence[View],
    config: DepthConfig,
    fingerprint: dict[str, Any] | None,
    mask_file: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """:func:`cache_record` of ``view`` (its mask, if any, read from ``mask_file``): the
    identity under which its depth map is cached, the same for every executor."""
    mask = view_mask(view, mask_file)
    digest = None if mask is None else mask_digest(mask)
    return cache_record(view, srcs, config.max_size, fingerprint, digest)


def compute_view(
    view: View,
    srcs: Sequence[View],
    predictor: Predictor,
    depth_dir: str | os.PathLike,
    config: DepthConfig,
    record: dict[str, Any],
    device: str = "cpu",
    mask: np.ndarray | None = None,
    load: Callable[[View, int, int], np.ndarray] = load_image,
) -> float:
    """Infer the depth of ``view`` from ``srcs`` (:func:`infer_view`) and write it to
    ``depth_dir`` (:func:`write_view`: the maps atomically, depth PFM last, then the cache
    ``record``); with ``mask`` ((height, width) bool at the view's size, :func:`view_mask`) no
    depth outside it. One reference view's whole depth stage, as every executor runs it;
    ``load`` reads the photos (:func:`infer_view`).

    Returns:
        the seconds it took.
    """
    t0 = time.perf_counter()
    maps = infer_masked(view, srcs, predictor, depth_dir, config, device, mask, load)
    write_view(view, maps, depth_dir, config, record)
    return time.perf_counter() - t0


def infer_masked(
    view: View,
    srcs: Sequence[View],
    predictor: Predictor,
    depth_dir: str | os.PathLike,
    config: DepthConfig,
    device: str = "cpu",
    mask: np.ndarray | None = None,
    load: Callable[[View, int, int], np.ndarray] = load_image,
) -> dict[str, np.ndarray]:
    """The first half of :func:`compute_view`: the view's cache record in ``depth_dir`` removed
    (its maps are being replaced), then its maps (:func:`infer_view`), zero outside ``mask``."""
    _record_path(Path(depth_dir), view.name).unlink(missing_ok=True)
    maps = infer_view(view, srcs, predictor, device, config.max_size, load)
    if mask is not None:
        h, w = maps["depth"].shape
        maps = mask_maps(maps, resize_mask(mask, w, h))
    return maps


def write_view(
    view: View,
    maps: dict[str, np.ndarray],
    depth_dir: str | os.PathLike,
    config: DepthConfig,
    record: dict[str, Any],
) -> None:
    """The second half of :func:`compute_view`: the maps (:func:`write_maps`), then the cache
    ``record``, which marks them complete."""
    depth_dir = Path(depth_dir)
    write_maps(depth_dir, view.name, depth_view(view, maps["depth"]), maps, config.save_png)
    atomic_write_text(_record_path(depth_dir, view.name), json.dumps(record, indent=1))


@dataclass
class DepthStats:
    """What :func:`run_depth` did.

    Attributes:
        computed: names of the views inferred in this run.
        cached: names of the views found on disk.
        skipped: names of the views without source views (no depth map).
        seconds: inference time per computed view.
    """

    computed: list[str] = field(default_factory=list)
    cached: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)


def run_depth(
    views: Sequence[View],
    sources: dict[int, list[int]],
    predictor: Predictor,
    depth_dir: str | os.PathLike,
    config: DepthConfig,
    device: str = "cpu",
    overwrite: bool = False,
    progress: ProgressFn = no_progress,
    fingerprint: dict[str, Any] | None = None,
    masks: dict[str, Path] | None = None,
) -> DepthStats:
    """Infer and cache the depth of every view (views already on disk from the same inputs
    are skipped; see :func:`cache_record`).

    Args:
        views: all views (depth ranges set); ``sources[i]`` indexes into them.
        sources: ``{ref index: [src index, ...]}`` best first.
        predictor: see :data:`Predictor`.
        depth_dir: cache folder.
        config: network input size, PNG output.
        device: passed to the predictor.
        overwrite: recompute views found on disk.
        progress: progress callback.
        fingerprint: JSON-able identity of the predictor (weights hash, options): cached maps
            made by another predictor are recomputed.
        masks: ``{view name: mask PNG}`` at the views' size (``work/input_masks``): no depth
            outside a view's mask (:func:`mask_maps`); views absent here are not masked.
    """
    depth_dir = Path(depth_dir)
    depth_dir.mkdir(parents=True, exist_ok=True)
    stats = DepthStats()
    photos = PhotoMemo()
    task = "depth maps"
    progress(task, 0, len(views))
    # one view's maps are written (PNG encoding, PFMs) while the next is inferred; at most one
    # write is pending, and each view's record is written after its maps, in that thread
    with ThreadPoolExecutor(1, thread_name_prefix="raymvs-write") as writer:
        pending: Future | None = None
        for i, view in enumerate(views):
            srcs = sources.get(i, [])
            if not srcs:
                log.warning("view %s has no source views; no depth map", view.name)
                stats.skipped.append(view.name)
                progress(task, i + 1, len(views))
                continue
            src_views = [views[j] for j in srcs]
            mask = view_mask(view, masks.get(view.name) if masks else None)
            digest = None if mask is None else mask_digest(mask)
            record = cache_record(view, src_views, config.max_size, fingerprint, digest)
            if not overwrite and is_cached(depth_dir, view, record):
                stats.cached.append(view.name)
            else:
                t0 = time.perf_counter()
                maps = infer_masked(
                    view, src_views, predictor, depth_dir, config, device, mask, photos
                )
                if pending is not None:
                    pending.result()  # the previous view's write: its errors surface here
                pending = writer.submit(write_view, view, maps, depth_dir, config, record)
                seconds = time.perf_counter() - t0
                stats.seconds[view.name] = seconds
                stats.computed.append(view.name)
                log.debug("depth %s: %.2f s", view.name, seconds)
            progress(task, i + 1, len(views))
        if pending is not None:
            pending.result()
    if stats.cached:
        log.info("depth: %d view(s) reused from %s", len(stats.cached), depth_dir)
    return stats
