"""The one camera type of raymvs, and small containers passed between stages.

Conventions (everywhere in raymvs):
- ``cam_from_world``: 4x4 world -> camera transform, x right, y down, z forward (OpenCV/MVSNet).
- ``K``: 3x3 pinhole intrinsics in pixels of the *stored* image, pixel centres at integer
  coordinates (the centre of the top-left pixel is (0, 0)). COLMAP uses (0.5, 0.5) for it:
  subtract 0.5 from cx, cy when converting from pycolmap, add it back when writing COLMAP files.
- Rescaling an image by s maps cx to (cx + 0.5) * s - 0.5 (same for cy), fx to fx * s.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class View:
    """One calibrated image.

    Attributes:
        name: identifier of the view (e.g. ``"00000012"`` or the image file stem).
        image_path: where the image lives on disk (``None`` for in-memory views).
        K: (3, 3) float64 intrinsics in pixels of the stored image, integer pixel centres.
        cam_from_world: (4, 4) float64 world -> camera transform.
        width, height: stored image size in pixels.
        depth_min, depth_max: depth range of the scene seen by this view (scene units, > 0).
    """

    name: str
    image_path: Path | None
    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int
    depth_min: float = 0.0
    depth_max: float = 0.0

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        T = np.asarray(self.cam_from_world, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"View {self.name}: K must be 3x3, got {K.shape}")
        if T.shape != (4, 4):
            raise ValueError(f"View {self.name}: cam_from_world must be 4x4, got {T.shape}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "cam_from_world", T)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "depth_min", float(self.depth_min))
        object.__setattr__(self, "depth_max", float(self.depth_max))

    # ---- derived quantities -------------------------------------------------------------
    @property
    def R(self) -> np.ndarray:
        """(3, 3) rotation world -> camera."""
        return self.cam_from_world[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """(3,) translation world -> camera."""
        return self.cam_from_world[:3, 3]

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def world_from_cam(self) -> np.ndarray:
        """(4, 4) camera -> world transform."""
        return np.linalg.inv(self.cam_from_world)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    # ---- image-space edits that keep K consistent ---------------------------------------
    def rescaled(self, scale: float | tuple[float, float]) -> View:
        """The same camera for the image resized by ``scale`` (or ``(sx, sy)``).

        New size is ``round(width * sx) x round(height * sy)``; the effective scale per axis is
        recomputed from the rounded size so that K matches the stored pixels exactly.
        """
        sx, sy = (scale, scale) if np.isscalar(scale) else scale  # type: ignore[misc]
        new_w = max(1, int(round(self.width * float(sx))))
        new_h = max(1, int(round(self.height * float(sy))))
        return self.resized(new_w, new_h)

    def resized(self, width: int, height: int) -> View:
        """The same camera for the image resized to exactly ``width x height`` pixels."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return replace(self, K=K, width=int(width), height=int(height))

    def cropped(self, x0: int, y0: int, width: int, height: int) -> View:
        """The same camera for the crop whose top-left stored pixel is (x0, y0)."""
        if width <= 0 or height <= 0:
            raise ValueError(f"View {self.name}: crop size must be positive")
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return replace(self, K=K, width=int(width), height=int(height))

    def with_depth_range(self, depth_min: float, depth_max: float) -> View:
        return replace(self, depth_min=float(depth_min), depth_max=float(depth_max))


@dataclass
class Scene:
    """Calibrated views plus their source-view lists (MVSNet ``pair.txt`` order).

    Attributes:
        views: the views, indexed by position.
        pairs: ``pairs[i]`` = list of (source index, score), best first, for reference view i.
        root: directory the scene was loaded from (if any).
        gt_depth_paths: optional ``{view index: path to GT depth PFM}``.
    """

    views: list[View]
    pairs: dict[int, list[tuple[int, float]]] = field(default_factory=dict)
    root: Path | None = None
    gt_depth_paths: dict[int, Path] = field(default_factory=dict)

    def index(self, name: str) -> int:
        for i, v in enumerate(self.views):
            if v.name == name:
                return i
        raise KeyError(name)
