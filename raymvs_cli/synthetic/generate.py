"""Synthetic MVS scenes with exact ground truth: generate them, write them, make data sets.

:func:`generate_scene` runs the steps for one seed:
1. a random :class:`~.scene.World` (objects on a table, backdrop, materials, lights);
2. a camera rig (:mod:`.cameras`: ``dtu`` cap, ``orbit`` ring or ``forward``-facing);
3. every view ray-cast (:mod:`.render`): exact GT depth (camera z, 0 = no surface) and a
   photo-like image under lighting that varies between views;
4. per-view depth ranges as an SfM-based range would be (1st / 99th percentile of the GT depth,
   padded by a random 5-25 % of the range on each side);
5. MVSNet view selection scores from the GT depths (:func:`view_pairs`);
6. the GT point cloud of the visible surfaces inside the object region (:func:`gt_point_cloud`).

Everything is deterministic per seed: one ``np.random.default_rng`` per step and per view, all
derived from the seed (``SeedSequence([seed, step, index])``); no global random state.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..core.types import View
from .cameras import CAMERA_LAYOUTS, make_rig
from .render import Renderer, jitter_lights, lighting_variants
from .scene import World, random_world
from .sensor import random_sensor

logger = logging.getLogger(__name__)

SCENE_SEED_STRIDE = 100003  # scene i of a data set with seed s uses seed s * 100003 + i

# Stream ids of the per-purpose random generators of one scene.
_RNG_WORLD, _RNG_CAMERAS, _RNG_VIEW, _RNG_RANGE, _RNG_PAIRS, _RNG_SENSOR, _RNG_LIGHTS = range(7)


@dataclass(frozen=True)
class SynthConfig:
    """How synthetic scenes are generated."""

    views: int = 49
    """Number of views per scene."""
    width: int = 640
    """Image width in pixels."""
    height: int = 512
    """Image height in pixels."""
    layout: str = "dtu"
    """Camera layout: ``"dtu"`` (spherical cap), ``"orbit"`` (360 ring), ``"forward"`` (small
    baseline) or ``"random"`` (one of the three per scene)."""
    supersample: int = 2
    """Anti-aliasing: pixels at edges or in high-contrast areas average their centre ray with
    s x s stratified jittered sub-pixel rays (1: the pixel-centre ray only)."""
    aa_contrast: float = 0.06
    """Contrast (gamma-encoded 3x3 luminance range) above which a pixel is supersampled;
    0 supersamples every pixel (slower, see ``Renderer.refine_mask``)."""
    texture_split: str = "all"
    """Photographs usable as textures: ``"all"``, ``"train"`` (~75 %) or ``"test"`` (held out)."""
    num_objects: tuple[int, int] = (3, 8)
    """Inclusive range of the number of objects per scene."""
    depth_num: int = 192
    """Depth hypotheses written into the MVSNet cam files (sets depth_interval)."""
    scale_range: tuple[float, float] = (0.002, 5.0)
    """Global scale (world units per millimetre), drawn log-uniformly per scene."""
    hfov_range: tuple[float, float] = (35.0, 65.0)
    """Horizontal field of view range in degrees (one draw per scene)."""
    roll_prob: float = 0.0
    """Probability that a scene's cameras are all rolled by one random angle about their axes."""
    light_jitter: float = 0.12
    """Per-view lighting variation (intensity ~12 %, position ~6 % of the light distance)."""
    lightings: int = 1
    """Lightings rendered per view (the DTU layout uses 7); ``images`` holds lighting 0."""
    low_texture: float = 0.12
    """Probability that a surface gets a low-texture (plain or gradient) material."""
    gt_voxel: float = 0.5
    """GT point cloud voxel size in units of the median pixel footprint at the scene centre."""
    gt_points: bool = True
    """Compute the GT point cloud (off saves time and disk for training data)."""
    pair_samples: int = 3000
    """Pixels sampled per view for the view selection scores."""
    num_sources: int = 10
    """Source views kept per reference view in ``pairs``."""

    def __post_init__(self) -> None:
        if self.layout not in (*CAMERA_LAYOUTS, "random"):
            raise ValueError(
                f"layout must be one of {(*CAMERA_LAYOUTS, 'random')}, got {self.layout!r}"
            )
        if self.texture_split not in ("all", "train", "test"):
            raise ValueError(f"texture_split must be all/train/test, got {self.texture_split!r}")
        if self.views < 1 or self.width < 8 or self.height < 8:
            raise ValueError("need at least 1 view and 8x8 pixels")
        if self.supersample < 1 or self.lightings < 1:
            raise ValueError("supersample and lightings must be >= 1")
        lo, hi = self.num_objects
        if not 1 <= lo <= hi:
            raise ValueError(f"num_objects must be (lo, hi) with 1 <= lo <= hi, got {lo, hi}")


@dataclass
class SynthScene:
    """One rendered scene with exact ground truth.

    Attributes:
        views: cameras, view ``i`` named ``f"{i:08d}"``, with per-view depth ranges.
        images: (H, W, 3) uint8 per view (lighting 0).
        depths: (H, W) float32 camera-z GT depth per view, 0 = no surface.
        pairs: ``{ref: [(src, score), ...]}`` best first, at most ``num_sources``, scores > 0.
        gt_points: (N, 3) float32 visible surface points inside the object region.
        gt_colors: (N, 3) uint8 their rendered colours.
        gt_normals: (N, 3) float32 unit normals from the meshes.
        bbox: ((3,), (3,)) min / max corners of the object region (world units).
        meta: JSON-able description (seed, config, units, scale, layout, objects, ...).
        lit_images: ``lit_images[L][i]`` = view i under lighting L (``cfg.lightings`` of them).
    """

    views: list[View]
    images: list[np.ndarray]
    depths: list[np.ndarray]
    pairs: dict[int, list[tuple[int, float]]]
    gt_points: np.ndarray
    gt_colors: np.ndarray
    gt_normals: np.ndarray
    bbox: tuple[np.ndarray, np.ndarray]
    meta: dict
    lit_images: list[list[np.ndarray]] = field(default_factory=list)


@dataclass(frozen=True)
class Rig:
    """A fixed camera rig shared by several scenes (the DTU layout).

    Attributes:
        Ks, cam_from_worlds: per-view (3, 3) and (4, 4) arrays.
        center: (3,) the point the rig looks at (scenes are built around it).
        region_mm: object region radius the rig frames, in mm.
        scale: world units per mm of the scenes built for it.
        info: rig description (layout, hfov, distance).
    """

    Ks: tuple[np.ndarray, ...]
    cam_from_worlds: tuple[np.ndarray, ...]
    center: np.ndarray
    region_mm: float
    scale: float
    info: dict


def _rng(seed: int, stream: int, index: int = 0) -> np.random.Generator:
    return np.random.default_rng(
        np.random.SeedSequence([int(seed) & 0xFFFFFFFFFFFF, stream, index])
    )


# ---- ground truth helpers ------------------------------------------------------------------


def depth_range_from_depth(
    depth: np.ndarray, rng: np.random.Generator, pad: tuple[float, float] = (0.05, 0.25)
) -> tuple[float, float]:
    """SfM-like depth range: 1st / 99th percentile of the valid depth, each side padded by a
    random fraction (``pad``) of that range; ``depth_min`` stays >= half the 1st percentile
    (a wide range would otherwise push it towards 0)."""
    valid = depth[depth > 0]
    if valid.size == 0:
        return 0.0, 0.0
    lo, hi = np.percentile(valid, [1.0, 99.0])
    span = max(float(hi - lo), 1e-3 * float(hi))
    dmin = float(lo) - rng.uniform(*pad) * span
    dmax = float(hi) + rng.uniform(*pad) * span
    return max(dmin, 0.5 * float(lo)), dmax


def unproject(view: View, depth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """World points (N, 3) float64 of the pixels with depth > 0 (and ``mask``), row-major."""
    H, W = depth.shape
    m = depth > 0 if mask is None else (depth > 0) & mask
    vv, uu = np.nonzero(m)
    z = depth[vv, uu].astype(np.float64)
    pix = np.stack([uu, vv, np.ones_like(uu)], 1).astype(np.float64)
    cam = (pix @ np.linalg.inv(view.K).T) * z[:, None]
    return (cam - view.t[None]) @ view.R


def project(view: View, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and camera z (N,) of world points (N, 3)."""
    cam = points @ view.R.T + view.t[None]
    z = cam[:, 2]
    uvw = cam @ view.K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def view_pairs(
    views: list[View],
    depths: list[np.ndarray],
    rng: np.random.Generator,
    samples: int = 3000,
    num_sources: int = 10,
    rel_tol: float = 0.01,
) -> dict[int, list[tuple[int, float]]]:
    """MVSNet view selection from GT depths.

    For reference view i, ``samples`` random valid pixels are unprojected; a point counts for
    source j when it projects inside j with a depth within ``rel_tol`` of j's GT depth at the
    nearest pixel. Score(i, j) = sum over those points of exp(-(theta - 5)^2 / (2 sigma^2)),
    theta = angle in degrees between the two camera centres seen from the point, sigma = 1 for
    theta <= 5 else 10. Returns the best ``num_sources`` sources with score > 0, best first.
    """
    centers = [v.center for v in views]
    pairs: dict[int, list[tuple[int, float]]] = {}
    for i, (vi, di) in enumerate(zip(views, depths, strict=True)):
        valid = np.flatnonzero(di > 0)
        if valid.size == 0:
            pairs[i] = []
            continue
        pick = np.sort(rng.choice(valid, size=min(samples, valid.size), replace=False))
        mask = np.zeros(di.size, bool)
        mask[pick] = True
        P = unproject(vi, di, mask.reshape(di.shape))
        ri = centers[i][None] - P
        ri /= np.linalg.norm(ri, axis=1, keepdims=True)
        scores = []
        for j, (vj, dj) in enumerate(zip(views, depths, strict=True)):
            if j == i:
                continue
            uv, z = project(vj, P)
            px = np.round(uv).astype(np.int64, copy=False) if np.isfinite(uv).all() else None
            if px is None:
                uv = np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0)
                px = np.round(uv).astype(np.int64)
            H, W = dj.shape
            inside = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
            vis = np.zeros(len(P), bool)
            idx = np.nonzero(inside)[0]
            dref = dj[px[idx, 1], px[idx, 0]]
            vis[idx] = (dref > 0) & (np.abs(dref - z[idx]) < rel_tol * z[idx])
            if not vis.any():
                continue
            rj = centers[j][None] - P[vis]
            rj /= np.linalg.norm(rj, axis=1, keepdims=True)
            cos = np.clip(np.einsum("ij,ij->i", ri[vis], rj), -1.0, 1.0)
            theta = np.degrees(np.arccos(cos))
            sigma = np.where(theta <= 5.0, 1.0, 10.0)
            s = float(np.exp(-((theta - 5.0) ** 2) / (2 * sigma**2)).sum())
            if s > 0:
                scores.append((j, s))
        scores.sort(key=lambda js: (-js[1], js[0]))
        pairs[i] = scores[:num_sources]
    return pairs


class _VoxelAccumulator:
    """Voxel-grid averaging of points, colours and normals over many views (exact means)."""

    def __init__(self, origin: np.ndarray, voxel: float) -> None:
        self.origin = np.asarray(origin, np.float64)
        self.voxel = float(voxel)
        self.parts: list[tuple[np.ndarray, np.ndarray]] = []  # (keys, [xyz, rgb, n, 1] sums)

    def _reduce(self, keys: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uniq, inv = np.unique(keys, return_inverse=True)
        inv = inv.reshape(-1)
        sums = np.stack(
            [
                np.bincount(inv, weights=vals[:, c], minlength=len(uniq))
                for c in range(vals.shape[1])
            ],
            axis=1,
        )
        return uniq, sums

    def add(self, xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray) -> None:
        if len(xyz) == 0:
            return
        ijk = np.floor((xyz - self.origin) / self.voxel).astype(np.int64)
        ijk = np.clip(ijk, 0, (1 << 20) - 1)
        keys = (ijk[:, 0] << 40) | (ijk[:, 1] << 20) | ijk[:, 2]
        vals = np.concatenate(
            [xyz, rgb.astype(np.float64), normals.astype(np.float64), np.ones((len(xyz), 1))], 1
        )
        self.parts.append(self._reduce(keys, vals))

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.parts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros((0, 3))
        keys = np.concatenate([k for k, _ in self.parts])
        vals = np.concatenate([v for _, v in self.parts])
        _, sums = self._reduce(keys, vals)
        cnt = sums[:, 9:10]
        xyz = (sums[:, 0:3] / cnt).astype(np.float32)
        rgb = np.clip(np.round(sums[:, 3:6] / cnt), 0, 255).astype(np.uint8)
        n = sums[:, 6:9]
        n = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)
        return xyz, rgb, n


# ---- one scene -----------------------------------------------------------------------------


def make_dtu_rig(seed: int, cfg: SynthConfig, scale: float = 1.0) -> Rig:
    """The fixed 49-view DTU-like rig of a DTU-layout data set (scene units: mm * ``scale``)."""
    rng = _rng(seed, _RNG_CAMERAS, 10**6)
    region = float(rng.uniform(150, 220))
    center = np.array([0.0, 0.0, 0.35 * region]) * scale
    Ks, Ts, info = make_rig(
        rng, "dtu", cfg.views, cfg.width, cfg.height, center, region * 1.1 * scale,
        hfov_range=cfg.hfov_range,
    )  # fmt: skip
    return Rig(tuple(Ks), tuple(Ts), center, region, scale, info)


def generate_scene(seed: int, cfg: SynthConfig, rig: Rig | None = None) -> SynthScene:
    """Render one synthetic scene (see the module docstring). Deterministic per seed.

    Args:
        seed: the scene's seed (any int).
        cfg: generation settings.
        rig: a fixed camera rig to use instead of a random one (DTU layout); the scene is then
            built around ``rig.center`` at ``rig.scale`` with ``rig.region_mm``.
    """
    t0 = time.perf_counter()
    crng = _rng(seed, _RNG_CAMERAS)
    layout = cfg.layout if rig is None else str(rig.info.get("layout", "dtu"))
    if layout == "random":
        layout = str(crng.choice(CAMERA_LAYOUTS))
    wrng = _rng(seed, _RNG_WORLD)
    world: World = random_world(
        wrng,
        num_objects=cfg.num_objects,
        scale_range=cfg.scale_range,
        texture_split=cfg.texture_split,
        image_width=cfg.width,
        low_texture=cfg.low_texture,
        scale=None if rig is None else rig.scale,
        region_mm=None if rig is None else rig.region_mm,
        camera_layout=layout,
    )
    if rig is None:
        Ks, Ts, cam_info = make_rig(
            crng, layout, cfg.views, cfg.width, cfg.height, world.center, world.radius,
            hfov_range=cfg.hfov_range, roll_prob=cfg.roll_prob,
        )  # fmt: skip
    else:
        Ks, Ts, cam_info = list(rig.Ks), list(rig.cam_from_worlds), dict(rig.info)
    t_world = time.perf_counter()

    renderer = Renderer(world)
    sensor = random_sensor(_rng(seed, _RNG_SENSOR))
    base_lightings = (
        lighting_variants(world, _rng(seed, _RNG_LIGHTS), cfg.lightings)
        if cfg.lightings > 1
        else [(list(world.lights), world.ambient)]
    )
    fx_mean = float(np.mean([K[0, 0] for K in Ks]))
    voxel = cfg.gt_voxel * float(cam_info["distance"]) / fx_mean
    lo, hi = world.bbox
    margin = 0.02 * (hi - lo) + 2 * voxel
    box_lo, box_hi = lo - margin, hi + margin
    acc = _VoxelAccumulator(box_lo, voxel)

    views: list[View] = []
    images: list[np.ndarray] = []
    depths: list[np.ndarray] = []
    lit_images: list[list[np.ndarray]] = [[] for _ in range(cfg.lightings)]
    rrng = _rng(seed, _RNG_RANGE)
    for i, (K, T) in enumerate(zip(Ks, Ts, strict=True)):
        vrng = _rng(seed, _RNG_VIEW, i)
        lightings = [(jitter_lights(ls, vrng, cfg.light_jitter), amb) for ls, amb in base_lightings]
        out = renderer.render(
            K, T, cfg.width, cfg.height, vrng, lightings, sensor, cfg.supersample, cfg.aa_contrast
        )
        depth = out["depth"]
        dmin, dmax = depth_range_from_depth(depth, rrng)
        view = View(f"{i:08d}", None, K, T, cfg.width, cfg.height, dmin, dmax)
        views.append(view)
        images.append(out["images"][0])
        depths.append(depth)
        for L, img in enumerate(out["images"]):
            lit_images[L].append(img)
        if cfg.gt_points:
            m = depth > 0
            P = unproject(view, depth)
            inside = np.all((P >= box_lo) & (P <= box_hi), axis=1)
            rgb = out["images"][0][m][inside]
            nrm = out["normals"][m][inside]
            acc.add(P[inside], rgb, nrm)
    t_render = time.perf_counter()
    pairs = view_pairs(views, depths, _rng(seed, _RNG_PAIRS), cfg.pair_samples, cfg.num_sources)
    if cfg.gt_points:
        gt_xyz, gt_rgb, gt_n = acc.result()
    else:
        gt_xyz = np.zeros((0, 3), np.float32)
        gt_rgb = np.zeros((0, 3), np.uint8)
        gt_n = np.zeros((0, 3), np.float32)
    t_end = time.perf_counter()

    cfg_dict = asdict(cfg)
    meta = {
        "seed": int(seed),
        "config": cfg_dict,
        "units": "mm",
        "scale": world.scale,
        "units_note": "world coordinates = millimetres * scale",
        "bbox": [lo.tolist(), hi.tolist()],
        "center": world.center.tolist(),
        "radius": world.radius,
        "camera_layout": layout,
        "cameras": {
            k: (float(v) if isinstance(v, (int, float)) else v) for k, v in cam_info.items()
        },
        "backdrop": world.backdrop,
        "objects": world.info["objects"],
        "textures": world.info["textures"],
        "lights": len(world.lights),
        "sensor": asdict(sensor),
        "gt_voxel": voxel,
        "depth_convention": "camera-space z, 0 = no surface",
        "timings_s": {
            "world": round(t_world - t0, 3),
            "render": round(t_render - t_world, 3),
            "pairs_gt": round(t_end - t_render, 3),
        },
    }
    return SynthScene(
        views=views,
        images=images,
        depths=depths,
        pairs=pairs,
        gt_points=gt_xyz,
        gt_colors=gt_rgb,
        gt_normals=gt_n,
        bbox=(lo.copy(), hi.copy()),
        meta=meta,
        lit_images=lit_images,
    )


# ---- writing -------------------------------------------------------------------------------
