"""Training samples for RayMVSNet from two on-disk layouts, one loader.

- ``dtu``: MVSNet's preprocessed DTU training layout (``Rectified/``, ``Cameras/train/``,
  ``Cameras/pair.txt``, ``Depths/`` and optional ``Depths_raw/``); every scan x view x lighting.
- ``mvsnet``: a folder of scenes in the MVSNet scene layout with GT depth (``images/``, ``cams/``,
  ``pair.txt``, ``depths/``), as ``raymvs synth`` writes them (one scene folder also works).

Each item (V = reference + sources, H x W = the crop):
    images (V, 3, H, W) float32 in [0, 1]; K (V, 3, 3) in crop pixels; cam_from_world (V, 4, 4);
    depth_min, depth_max () float32; depth (H, W) GT of the reference (0 = none);
    edges (H, W) bool, GT depth discontinuities (ray sampling prefers them).
Augmentation (training only): a random choice between a native-resolution random crop and a
downscale of the whole image to the crop size, photometric jitter per view, and shuffling of the
sources among the best ``src_pool`` views of pair.txt.

:func:`build_datasets` splits a dataset folder into the training and validation sets of a
``TrainConfig``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..core.errors import RaymvsError
from ..core.types import View
from ..io import dtu as dtu_io
from ..io.images import read_image
from ..io.pfm import read_pfm
from ..io.scene import load_mvsnet_scene

if TYPE_CHECKING:
    from .config import TrainConfig

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SampleRef:
    """One training sample: which scene, which reference view, candidate sources, lighting."""

    scene: int
    ref: int
    sources: tuple[int, ...]
    light: int = 3


@dataclass
class _SceneViews:
    views: list[View]
    depth_paths: dict[int, Path]
    image_paths: list[Path]
    dtu_root: Path | None = None
    dtu_scan: int | None = None


def detect_layout(root: Path) -> str:
    if (root / "Rectified").is_dir() and (root / "Cameras").is_dir():
        return "dtu"
    if (root / "cams").is_dir() or any(
        p.is_dir() and (p / "cams").is_dir() for p in root.iterdir()
    ):
        return "mvsnet"
    raise RaymvsError(
        f"{root}: neither a DTU training layout (Rectified/, Cameras/) nor MVSNet scenes (cams/)"
    )


def depth_edges(depth: np.ndarray, rel: float = 0.02) -> np.ndarray:
    """Pixels next to a relative depth jump > ``rel`` (or next to missing depth)."""
    d = depth
    edges = np.zeros(d.shape, bool)
    for a, b in ((d[:, 1:], d[:, :-1]), (d[1:, :], d[:-1, :])):
        jump = (np.abs(a - b) > rel * np.maximum(a, b)) & (np.maximum(a, b) > 0)
        if a.shape[1] != d.shape[1]:
            edges[:, 1:] |= jump
            edges[:, :-1] |= jump
        else:
            edges[1:, :] |= jump
            edges[:-1, :] |= jump
    return edges


def downscale_depth(depth: np.ndarray, factor: int) -> np.ndarray:
    """Depth at the centres of ``factor`` x ``factor`` blocks: the block mean where the block is
    smooth (relative spread < 1%), 0 across discontinuities."""
    H, W = depth.shape
    h, w = H // factor, W // factor
    blocks = depth[: h * factor, : w * factor].reshape(h, factor, w, factor)
    lo, hi = blocks.min(axis=(1, 3)), blocks.max(axis=(1, 3))
    mean = blocks.mean(axis=(1, 3))
    ok = (lo > 0) & (hi - lo <= 0.01 * hi)
    return np.where(ok, mean, 0.0).astype(np.float32)


class MVSDataset(Dataset):
    """See the module docstring. ``split`` is "train" or "val" (DTU scan lists; for MVSNet scene
    folders the scenes listed in ``scenes`` or all of them)."""

    def __init__(
        self,
        root: str | Path,
        layout: str = "auto",
        split: str = "train",
        views: int = 3,
        crop: tuple[int, int] = (256, 320),
        augment: bool = True,
        src_pool: int = 5,
        scenes: list[str] | None = None,
        full_res_depth: bool = True,
        lights: tuple[int, ...] = tuple(range(7)),
        downscale_prob: float = 0.5,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise RaymvsError(f"{self.root}: dataset folder not found")
        self.layout = detect_layout(self.root) if layout == "auto" else layout
        self.views = views
        self.crop = crop
        self.downscale_prob = downscale_prob
        self.augment = augment
        self.src_pool = max(src_pool, views - 1)
        self.scenes: list[_SceneViews] = []
        self.samples: list[SampleRef] = []
        if self.layout == "dtu":
            self._index_dtu(split, full_res_depth, lights)
        elif self.layout == "mvsnet":
            self._index_mvsnet(scenes)
        else:
            raise ValueError(f"layout must be auto, dtu or mvsnet, got {layout!r}")
        if not self.samples:
            raise RaymvsError(f"{self.root}: no usable training samples ({self.layout} layout)")
        self.epoch_seed = 0

    # ------------------------------------------------------------------ indexing
    def _index_dtu(self, split: str, full_res_depth: bool, lights: tuple[int, ...]) -> None:
        scans = dtu_io.dtu_scans_present(self.root, split)
        if not scans:
            raise RaymvsError(f"{self.root}: no {split} scans of the DTU layout present")
        pairs = dtu_io.read_dtu_pairs(self.root)
        ids = sorted(set(pairs) | {s for srcs in pairs.values() for s, _ in srcs})
        if ids != list(range(len(ids))):
            raise RaymvsError(f"{self.root}/Cameras/pair.txt: view ids must be 0..N-1, got {ids}")
        base = [dtu_io.dtu_view(self.root, scans[0], v) for v in ids]
        self.full_res_depth = full_res_depth
        for scan in scans:
            self.scenes.append(_SceneViews(base, {}, [], dtu_root=self.root, dtu_scan=scan))
            si = len(self.scenes) - 1
            for ref, srcs in sorted(pairs.items()):
                src = tuple(s for s, _ in srcs[: self.src_pool])
                if len(src) < self.views - 1:
                    continue
                for light in lights:
                    self.samples.append(SampleRef(si, ref, src, light))

    def _index_mvsnet(self, names: list[str] | None) -> None:
        if (self.root / "cams").is_dir():
            dirs = [self.root]
        else:
            dirs = sorted(p for p in self.root.iterdir() if p.is_dir() and (p / "cams").is_dir())
        if names is not None:
            wanted = set(names)
            dirs = [d for d in dirs if d.name in wanted]
        for d in dirs:
            scene = load_mvsnet_scene(d)
            self.scenes.append(
                _SceneViews(scene.views, scene.gt_depth_paths, [v.image_path for v in scene.views])
            )
            si = len(self.scenes) - 1
            for ref, srcs in sorted(scene.pairs.items()):
                if ref not in scene.gt_depth_paths:
                    continue
                src = tuple(s for s, _ in srcs[: self.src_pool])
                if len(src) >= self.views - 1:
                    self.samples.append(SampleRef(si, ref, src))

    def __len__(self) -> int:
        return len(self.samples)

    # ------------------------------------------------------------------ loading
    def _image(self, scene: _SceneViews, view: int, light: int) -> np.ndarray:
        if scene.dtu_root is not None:
            return read_image(dtu_io.dtu_image_path(scene.dtu_root, scene.dtu_scan, view, light))
        return read_image(scene.image_paths[view])

    def _depth(self, scene: _SceneViews, view: int) -> np.ndarray:
        if scene.dtu_root is not None:
            depth, valid = dtu_io.read_dtu_depth(
                scene.dtu_root, scene.dtu_scan, view, full_res=self.full_res_depth
            )
            return np.where(valid, depth, 0.0).astype(np.float32)
        return read_pfm(scene.depth_paths[view]).astype(np.float32)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s = self.samples[index]
        scene = self.scenes[s.scene]
        rng = np.random.default_rng((self.epoch_seed, index)) if self.augment else None
        if rng is not None:
            pool = list(s.sources)
            src = [int(x) for x in rng.permutation(pool)[: self.views - 1]]
        else:
            src = list(s.sources[: self.views - 1])
        ids = [s.ref, *src]
        views = [scene.views[i] for i in ids]
        images = [self._image(scene, i, s.light) for i in ids]
        depth = self._depth(scene, s.ref)
        H, W = self.crop
        h0, w0 = images[0].shape[:2]
        if depth.shape != (h0, w0):
            raise RaymvsError(
                f"scene {s.scene} view {s.ref}: GT depth {depth.shape} does not match the image"
            )
        # geometric augmentation: whole image downscaled, or a native-resolution crop
        factor = 1
        for f in (1, 2, 4):
            if h0 // f >= H and w0 // f >= W:
                factor = f
        use_downscale = factor > 1 and (rng is None or rng.random() < self.downscale_prob)
        if use_downscale:
            images = [
                cv2.resize(im, (w0 // factor, h0 // factor), interpolation=cv2.INTER_AREA)
                for im in images
            ]
            depth = downscale_depth(depth, factor)
            views = [v.resized(w0 // factor, h0 // factor) for v in views]
        hh, ww = depth.shape
        if hh < H or ww < W:
            raise RaymvsError(f"scene {s.scene}: images {ww}x{hh} smaller than the crop {W}x{H}")
        if rng is not None:
            y0 = int(rng.integers(0, hh - H + 1))
            x0 = int(rng.integers(0, ww - W + 1))
        else:
            y0, x0 = (hh - H) // 2, (ww - W) // 2
        images = [im[y0 : y0 + H, x0 : x0 + W] for im in images]
        depth = depth[y0 : y0 + H, x0 : x0 + W]
        views = [v.cropped(x0, y0, W, H) for v in views]

        imgs = np.stack(images).astype(np.float32) / 255.0  # (V, H, W, 3)
        if rng is not None:
            imgs = self._photometric(imgs, rng)
        return {
            "images": torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 3, 1, 2))),
            "K": torch.from_numpy(np.stack([v.K for v in views]).astype(np.float32)),
            "cam_from_world": torch.from_numpy(
                np.stack([v.cam_from_world for v in views]).astype(np.float32)
            ),
            "depth_min": torch.tensor(views[0].depth_min, dtype=torch.float32),
            "depth_max": torch.tensor(views[0].depth_max, dtype=torch.float32),
            "depth": torch.from_numpy(np.ascontiguousarray(depth)),
            "edges": torch.from_numpy(depth_edges(depth)),
        }

    @staticmethod
    def _photometric(imgs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Per-view brightness / contrast / colour gain / gamma jitter and sensor noise."""
        V = imgs.shape[0]
        out = np.empty_like(imgs)
        for v in range(V):
            x = imgs[v]
            gain = rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, size=3)
            x = x * gain.astype(np.float32)
            mean = x.mean()
            x = (x - mean) * rng.uniform(0.8, 1.2) + mean
            x = np.clip(x, 0, 1) ** rng.uniform(0.8, 1.25)
            if rng.random() < 0.5:
                x = x + rng.normal(0, rng.uniform(0.0, 0.02), size=x.shape).astype(np.float32)
            out[v] = np.clip(x, 0, 1)
        return out


def build_datasets(
    data_root: Path,
    layout: str,
    cfg: TrainConfig,
    val_root: Path | None = None,
    val_fraction: float = 0.05,
) -> tuple[MVSDataset, MVSDataset | None]:
    """Training and validation sets: DTU scan lists, or held-out synthetic scenes (``val_root``, or
    the last ``val_fraction`` of the scene folders in ``data_root``)."""
    common = dict(views=cfg.views, src_pool=cfg.src_pool)
    tr = dict(common, crop=cfg.crop, downscale_prob=cfg.downscale_prob)
    va = dict(common, crop=cfg.val_crop or cfg.crop)
    probe = MVSDataset(data_root, layout, "train", augment=False, **tr)
    if probe.layout == "dtu":
        train = MVSDataset(data_root, "dtu", "train", augment=True, **tr)
        try:
            val = MVSDataset(data_root, "dtu", "val", augment=False, lights=(3,), **va)
        except RaymvsError:
            logger.warning("%s: no DTU validation scans present; validation skipped", data_root)
            val = None
        return train, val
    if val_root is not None:
        train = MVSDataset(data_root, "mvsnet", augment=True, **tr)
        return train, MVSDataset(val_root, "mvsnet", augment=False, **va)
    names = sorted(
        p.name for p in Path(data_root).iterdir() if p.is_dir() and (p / "cams").is_dir()
    )
    if len(names) < 2:
        return MVSDataset(data_root, "mvsnet", augment=True, **tr), None
    n_val = max(1, int(round(len(names) * val_fraction)))
    train = MVSDataset(data_root, "mvsnet", augment=True, scenes=names[:-n_val], **tr)
    val = MVSDataset(data_root, "mvsnet", augment=False, scenes=names[-n_val:], **va)
    return train, val
