"""Albedo textures for synthetic scenes: procedural patterns and the photographs in scikit-image.

A texture is a square ``(S, S, 3)`` float32 image in linear [0, 1] RGB. It is tiled by mirrored
repetition (seamless without being periodic-looking at the tile edge) and mapped onto surfaces
by triplanar projection in object coordinates (see :func:`sample_triplanar`), so that the same
surface point gets the same albedo in every view.

Kinds (:data:`TEXTURE_KINDS`): ``photo`` (a random crop of a scikit-image photograph, rescaled,
rotated, colour-shifted), ``noise`` (multi-octave value noise through a random colour ramp),
``stripes`` (noise-warped bands), ``checker``, ``cells`` (voronoi-like patches with borders),
``speckle`` (dots on a base), ``plain`` (a flat colour with faint noise) and ``gradient`` (a
smooth ramp): the last two are the low-texture surfaces on which stereo matching has to rely on
its context.

Photo split: :data:`TEST_PHOTOS` (about a quarter of :data:`PHOTOS`) is held out for evaluation;
``split="train"`` uses the others, ``"test"`` only those, ``"all"`` both.
"""

from __future__ import annotations

import functools
import os

import cv2
import numpy as np

# Photographs bundled in skimage's data directory (no download needed). Excluded: silhouettes
# (horse, logo), near-flat images (phantom, microaneurysms), duplicates (motorcycle_right),
# synthetic boards (chessboard_*: the procedural checker covers them).
PHOTOS: tuple[str, ...] = (
    "astronaut.png",
    "brick.png",
    "camera.png",
    "cell.png",
    "chelsea.png",
    "clock_motion.png",
    "coffee.png",
    "coins.png",
    "color.png",
    "grass.png",
    "gravel.png",
    "hubble_deep_field.jpg",
    "ihc.png",
    "moon.png",
    "motorcycle_left.png",
    "page.png",
    "retina.jpg",
    "rocket.jpg",
    "text.png",
)
# Held out for evaluation (texture_split="test"): one colour photo of an animal, one of objects,
# a natural stochastic texture, a grey natural image and printed text.
TEST_PHOTOS: tuple[str, ...] = ("chelsea.png", "coffee.png", "gravel.png", "moon.png", "text.png")

TEXTURE_KINDS: tuple[str, ...] = (
    "photo",
    "noise",
    "stripes",
    "checker",
    "cells",
    "speckle",
    "plain",
    "gradient",
)
SPLITS = ("all", "train", "test")


def photo_names(split: str = "all") -> list[str]:
    """The photographs usable for ``split`` (``"all"``, ``"train"`` or ``"test"``), sorted."""
    if split not in SPLITS:
        raise ValueError(f"texture split must be one of {SPLITS}, got {split!r}")
    available = [n for n in PHOTOS if os.path.exists(os.path.join(_data_dir(), n))]
    if split == "train":
        return [n for n in available if n not in TEST_PHOTOS]
    if split == "test":
        return [n for n in available if n in TEST_PHOTOS]
    return available


def _data_dir() -> str:
    import skimage

    return os.path.join(os.path.dirname(skimage.__file__), "data")


@functools.lru_cache(maxsize=32)
def load_photo(name: str) -> np.ndarray:
    """A skimage photograph as (H, W, 3) float32 in [0, 1] (grey images replicated), cached."""
    img = cv2.imread(os.path.join(_data_dir(), name), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(f"skimage data file {name} is missing")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    else:
        img = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2RGB)
    out = img.astype(np.float32) / 255.0
    out.setflags(write=False)
    return out


# ---- basic fields --------------------------------------------------------------------------


def value_noise(rng: np.random.Generator, size: int, cells: float) -> np.ndarray:
    """(size, size) float32 smooth noise in ~[0, 1] with about ``cells`` features per side."""
    n = max(2, int(round(cells)) + 3)
    grid = rng.random((n, n), dtype=np.float32)
    # bicubic upsampling of a random lattice, cropped so the lattice border does not show
    scale = size / max(cells, 1.0)
    big = cv2.resize(grid, (int(n * scale), int(n * scale)), interpolation=cv2.INTER_CUBIC)
    o = int(scale)
    return big[o : o + size, o : o + size]


def fbm(
    rng: np.random.Generator, size: int, base_cells: float, octaves: int, gain: float = 0.5
) -> np.ndarray:
    """(size, size) float32 multi-octave value noise normalised to [0, 1]."""
    out = np.zeros((size, size), np.float32)
    amp, cells = 1.0, base_cells
    for _ in range(octaves):
        if cells > size / 2:
            break
        out += amp * value_noise(rng, size, cells)
        amp *= gain
        cells *= 2.0
    return _normalise(out)


def _normalise(a: np.ndarray) -> np.ndarray:
    lo, hi = float(a.min()), float(a.max())
    return ((a - lo) / max(hi - lo, 1e-6)).astype(np.float32)


def random_color(rng: np.random.Generator, saturation: float | None = None) -> np.ndarray:
    """(3,) float32 RGB in [0, 1] from a random hue, saturation and value."""
    h = rng.random()
    # mostly muted colours, like real objects; sometimes saturated ones
    s = 0.9 * rng.random() ** 1.6 if saturation is None else saturation
    v = rng.uniform(0.12, 0.95)
    hsv = np.array([[[h * 180.0, s * 255.0, v * 255.0]]], np.float32)
    rgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0
    return rgb


def color_ramp(rng: np.random.Generator, t: np.ndarray, stops: int | None = None) -> np.ndarray:
    """Map a (H, W) field in [0, 1] through a random piecewise-linear colour ramp -> (H, W, 3)."""
    k = int(stops if stops is not None else rng.integers(2, 5))
    xs = np.sort(rng.random(k).astype(np.float32))
    xs[0], xs[-1] = 0.0, 1.0
    cols = np.stack([random_color(rng) for _ in range(k)])
    out = np.empty(t.shape + (3,), np.float32)
    for c in range(3):
        out[..., c] = np.interp(t, xs, cols[:, c])
    return out


# ---- texture kinds -------------------------------------------------------------------------


def _tex_photo(rng: np.random.Generator, size: int, split: str) -> np.ndarray:
    names = photo_names(split)
    if not names:
        return _tex_noise(rng, size)
    img = load_photo(names[int(rng.integers(len(names)))])
    h, w = img.shape[:2]
    # random crop of a random fraction of the photo, rotated by a multiple of 90 degrees
    frac = rng.uniform(0.35, 1.0)
    side = max(16, int(min(h, w) * frac))
    y0 = int(rng.integers(0, h - side + 1))
    x0 = int(rng.integers(0, w - side + 1))
    crop = img[y0 : y0 + side, x0 : x0 + side]
    crop = np.rot90(crop, int(rng.integers(4)))
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    out = cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=cv2.INTER_AREA)
    grey = float(np.abs(img[::7, ::7, 0] - img[::7, ::7, 1]).max()) < 1e-6
    if grey or rng.random() < 0.3:
        # colourise a grey (or greyed) photo between two random colours
        lum = out.mean(axis=2)
        a, b = random_color(rng), random_color(rng)
        out = a[None, None] * (1 - lum[..., None]) + b[None, None] * lum[..., None]
    # colour shift: per-channel gain, saturation change and contrast
    out = out * rng.uniform(0.7, 1.3, 3).astype(np.float32)
    mean = out.mean(axis=2, keepdims=True)
    out = mean + (out - mean) * rng.uniform(0.5, 1.4)
    out = (out - out.mean()) * rng.uniform(0.6, 1.3) + out.mean()
    return out


def _tex_noise(rng: np.random.Generator, size: int) -> np.ndarray:
    t = fbm(rng, size, rng.uniform(2, 24), int(rng.integers(2, 7)), rng.uniform(0.35, 0.7))
    if rng.random() < 0.3:  # ridged / marbled variants
        t = 1.0 - np.abs(2.0 * t - 1.0)
    if rng.random() < 0.2:
        t = 0.5 + 0.5 * np.sin(t * rng.uniform(6, 30)).astype(np.float32)
    return color_ramp(rng, t)


def _tex_stripes(rng: np.random.Generator, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    ang = rng.uniform(0, np.pi)
    freq = rng.uniform(3, 40)
    warp = fbm(rng, size, rng.uniform(1, 6), 3) * rng.uniform(0, 1.5)
    phase = (np.cos(ang) * xx + np.sin(ang) * yy) * freq + warp
    if rng.random() < 0.5:
        t = (np.mod(phase, 1.0) < rng.uniform(0.2, 0.8)).astype(np.float32)
        t = cv2.GaussianBlur(t, (0, 0), rng.uniform(0.5, 2.0))
    else:
        t = 0.5 + 0.5 * np.sin(2 * np.pi * phase)
    return color_ramp(rng, t.astype(np.float32), 2)


def _tex_checker(rng: np.random.Generator, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    n = rng.uniform(2, 24)
    t = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float32)
    t = cv2.GaussianBlur(t, (0, 0), rng.uniform(0.3, 1.5))
    out = color_ramp(rng, t, 2)
    out *= (0.85 + 0.3 * fbm(rng, size, 8, 4))[..., None]  # dirt, so tiles are distinguishable
    return out


def _tex_cells(rng: np.random.Generator, size: int) -> np.ndarray:
    from scipy.spatial import cKDTree

    n = int(rng.integers(8, 300))
    pts = rng.random((n, 2)) * size
    yy, xx = np.mgrid[0:size, 0:size]
    q = np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float64)
    d, idx = cKDTree(pts).query(q, k=2)
    cols = np.stack([random_color(rng) for _ in range(min(n, 12))])
    out = cols[idx[:, 0] % len(cols)].reshape(size, size, 3)
    jitter = rng.uniform(0.7, 1.3, (n, 1)).astype(np.float32)
    out = out * jitter[idx[:, 0]].reshape(size, size, 1)
    border = (d[:, 1] - d[:, 0]).reshape(size, size) < rng.uniform(1.0, 4.0)
    if rng.random() < 0.7:
        out[border] = random_color(rng) * rng.uniform(0.2, 1.0)
    return out.astype(np.float32)


def _tex_speckle(rng: np.random.Generator, size: int) -> np.ndarray:
    base = _tex_plain(rng, size) if rng.random() < 0.5 else _tex_noise(rng, size)
    n = int(rng.integers(200, 6000))
    mask = np.zeros((size, size), np.float32)
    xy = rng.integers(0, size, (n, 2))
    r = rng.uniform(0.6, 3.5)
    for x, y in xy:
        cv2.circle(mask, (int(x), int(y)), int(max(1, round(r * rng.uniform(0.5, 1.5)))), 1.0, -1)
    mask = cv2.GaussianBlur(mask, (0, 0), 0.7)[..., None]
    dot = random_color(rng)
    return base * (1 - mask) + dot[None, None] * mask


def _tex_plain(rng: np.random.Generator, size: int) -> np.ndarray:
    c = random_color(rng)
    t = fbm(rng, size, rng.uniform(1, 6), 3)
    return c[None, None] * (1.0 + rng.uniform(0.0, 0.06) * (t[..., None] - 0.5))


def _tex_gradient(rng: np.random.Generator, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    ang = rng.uniform(0, 2 * np.pi)
    t = _normalise(np.cos(ang) * xx + np.sin(ang) * yy)
    return color_ramp(rng, t, 2)


def random_texture(
    rng: np.random.Generator,
    size: int = 512,
    split: str = "all",
    kind: str | None = None,
    low_texture: float = 0.12,
) -> tuple[np.ndarray, str]:
    """A random albedo texture.

    Args:
        rng: the random generator (the only source of randomness).
        size: side S of the returned texture.
        split: which photographs may be used (``"all"``, ``"train"``, ``"test"``).
        kind: force one of :data:`TEXTURE_KINDS`; ``None`` picks one at random.
        low_texture: probability of a low-texture kind (``plain`` / ``gradient``) when random.

    Returns:
        ``(texture, kind)`` with texture (S, S, 3) float32 in [0, 1].
    """
    if split not in SPLITS:
        raise ValueError(f"texture split must be one of {SPLITS}, got {split!r}")
    if kind is None:
        if rng.random() < low_texture:
            kind = "plain" if rng.random() < 0.6 else "gradient"
        else:
            kind = str(
                rng.choice(
                    ["photo", "noise", "stripes", "checker", "cells", "speckle"],
                    p=[0.42, 0.22, 0.08, 0.06, 0.12, 0.10],
                )
            )
    if kind == "photo":
        tex = _tex_photo(rng, size, split)
    elif kind == "noise":
        tex = _tex_noise(rng, size)
    elif kind == "stripes":
        tex = _tex_stripes(rng, size)
    elif kind == "checker":
        tex = _tex_checker(rng, size)
    elif kind == "cells":
        tex = _tex_cells(rng, size)
    elif kind == "speckle":
        tex = _tex_speckle(rng, size)
    elif kind == "plain":
        tex = _tex_plain(rng, size)
    elif kind == "gradient":
        tex = _tex_gradient(rng, size)
    else:
        raise ValueError(f"unknown texture kind {kind!r}; valid: {TEXTURE_KINDS}")
    if kind not in ("plain", "gradient") and rng.random() < 0.3:
        # overlay a second, larger-scale noise layer (stains, wear)
        stain = fbm(rng, size, rng.uniform(1, 5), 4)[..., None]
        tex = tex * (1.0 - rng.uniform(0.1, 0.5) * stain)
    if kind not in ("plain", "gradient") and rng.random() < 0.5:
        # fine grain at the texel scale (paper, wood, plastic, ceramic surface structure)
        grain = fbm(rng, size, size / rng.uniform(2, 8), 2)[..., None] - 0.5
        tex = tex * (1.0 + rng.uniform(0.05, 0.35) * grain)
    return np.clip(tex, 0.0, 1.0).astype(np.float32), kind


# ---- mapping -------------------------------------------------------------------------------


def sample_texture(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup with mirrored tiling.

    Args:
        tex: (S, S, 3) float32 texture.
        u, v: (N,) float32 coordinates in tiles (1.0 = one texture side); u along columns.

    Returns:
        (N, 3) float32 colours.
    """
    S = tex.shape[0]
    n = u.shape[0]
    if n == 0:
        return np.zeros((0, 3), np.float32)

    def mirror(t: np.ndarray) -> np.ndarray:
        m = np.mod(t.astype(np.float32) * S, 2.0 * S)
        m = np.where(m > S, 2.0 * S - m, m)
        return (m - 0.5).astype(np.float32)  # texel centres at integers; BORDER_REFLECT at edges

    # cv2.remap wants 2-D maps with sides below 32767: fold the samples into rows of 1024
    cols = 1024
    rows = (n + cols - 1) // cols
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = mirror(u)
    my[:n] = mirror(v)
    out = cv2.remap(
        tex,
        mx.reshape(rows, cols),
        my.reshape(rows, cols),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )
    return out.reshape(-1, 3)[:n]


def sample_triplanar(
    tex: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    tile: float,
    sharpness: float = 6.0,
) -> np.ndarray:
    """Triplanar texture lookup.

    Args:
        tex: (S, S, 3) float32 texture.
        points: (N, 3) float32 surface points in the texture frame (object coordinates).
        normals: (N, 3) float32 unit normals in the same frame.
        tile: world size of one texture tile (same units as ``points``).
        sharpness: exponent on |n| for the blend weights (higher: crisper transitions).

    Returns:
        (N, 3) float32 albedo: the three axis-aligned projections blended by ``|n_axis|^sharpness``.
    """
    a = np.abs(normals).astype(np.float32)
    if sharpness == 6.0:
        a2 = a * a
        w = a2 * a2 * a2
    else:
        w = a**sharpness
    tot = w[:, 0] + w[:, 1] + w[:, 2]
    w *= (1.0 / np.maximum(tot, 1e-12))[:, None]
    w[w < 0.01] = 0.0
    tot = w[:, 0] + w[:, 1] + w[:, 2]
    w *= (1.0 / np.maximum(tot, 1e-12))[:, None]
    q = points.astype(np.float32) / np.float32(tile)
    out = np.zeros((points.shape[0], 3), np.float32)
    # projection along x uses (y, z), along y (x, z), along z (x, y); offsets decorrelate planes
    planes = ((1, 2, 0.0), (0, 2, 0.37), (0, 1, 0.71))
    n = len(points)
    for axis, (a, b, off) in enumerate(planes):
        used = w[:, axis] > 0
        count = int(np.count_nonzero(used))
        if count == 0:
            continue
        if count > n // 2:  # most points use this plane: look all up (no gather / scatter)
            out += w[:, axis : axis + 1] * sample_texture(tex, q[:, a] + off, q[:, b] + off)
            continue
        sel = np.nonzero(used)[0]
        col = sample_texture(tex, q[sel, a] + off, q[sel, b] + off)
        out[sel] += w[sel, axis : axis + 1] * col
    return out
