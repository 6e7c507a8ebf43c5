"""Camera rigs for synthetic scenes (OpenCV convention: x right, y down, z forward).

Layouts (:data:`CAMERA_LAYOUTS`):
- ``dtu``: like DTU's robot arm, views on several rings of a spherical cap in front of the
  scene (elevations ~10-65 deg, an azimuth span of ~70-110 deg), visited in serpentine order,
  looking at the scene centre with small aim / distance / roll jitter;
- ``orbit``: a full 360 deg ring (two rings for many views), turntable-like;
- ``forward``: forward-facing captures with a small baseline (LLFF-like), nearly parallel axes.

Intrinsics: one horizontal field of view per scene (35-65 deg by default) with a tiny per-view
focal jitter, square pixels up to 0.2 %, principal point within ~1.5 % of the image centre.
"""

from __future__ import annotations

import numpy as np

CAMERA_LAYOUTS: tuple[str, ...] = ("dtu", "orbit", "forward")


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) cam_from_world of a camera at ``eye`` whose +z axis points at ``target``.

    The image y axis (down) is as close as possible to ``-up`` (default world +z up).
    """
    eye = np.asarray(eye, np.float64)
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, np.float64)
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:  # looking straight along up
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def _roll(T: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    Rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    return Rz @ T


def intrinsics(
    width: int, height: int, hfov_deg: float, rng: np.random.Generator | None = None
) -> np.ndarray:
    """(3, 3) K for a horizontal field of view; with ``rng``: small realistic deviations."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    fx = fy = f
    cx, cy = (width - 1) / 2, (height - 1) / 2
    if rng is not None:
        fy = f * (1 + rng.normal(0, 0.001))
        cx += float(np.clip(rng.normal(0, 0.008), -0.015, 0.015)) * width
        cy += float(np.clip(rng.normal(0, 0.008), -0.015, 0.015)) * height
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def framing_distance(radius: float, K: np.ndarray, width: int, height: int, fill: float) -> float:
    """Distance at which a sphere of ``radius`` spans ``fill`` of the narrower image side."""
    half = min(width / K[0, 0], height / K[1, 1]) / 2  # tan of the narrower half-FOV
    return float(radius / (np.sin(np.arctan(half)) * fill))


def _sph(az: float, el: float) -> np.ndarray:
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def dtu_positions(
    rng: np.random.Generator, n_views: int, front_az: float
) -> list[tuple[float, float]]:
    """(azimuth, elevation) in radians of ``n_views`` cameras on rings of a spherical cap."""
    if n_views <= 0:
        return []
    n_rings = int(np.clip(round(np.sqrt(n_views / 2.0)), 1, 7))
    el_lo, el_hi = np.radians(rng.uniform(10, 25)), np.radians(rng.uniform(45, 65))
    els = np.linspace(el_lo, el_hi, n_rings) if n_rings > 1 else np.array([(el_lo + el_hi) / 2])
    span = np.radians(rng.uniform(70, 110))
    w = np.cos(els)
    counts = np.maximum(1, np.floor(w / w.sum() * n_views)).astype(int)
    while counts.sum() < n_views:
        counts[int(np.argmax(w / w.sum() * n_views - counts))] += 1
    while counts.sum() > n_views:
        counts[int(np.argmax(counts))] -= 1
    out = []
    for r, (el, c) in enumerate(zip(els, counts, strict=True)):
        ring_span = span * (0.8 + 0.2 * np.cos(el) / np.cos(els[0]))
        azs = front_az + (np.linspace(-0.5, 0.5, c) * ring_span if c > 1 else np.zeros(1))
        if r % 2 == 1:
            azs = azs[::-1]  # serpentine, like the robot arm's path
        out += [(float(a), float(el)) for a in azs]
    return out


def make_rig(
    rng: np.random.Generator,
    layout: str,
    n_views: int,
    width: int,
    height: int,
    center: np.ndarray,
    radius: float,
    front: np.ndarray | None = None,
    hfov_range: tuple[float, float] = (35.0, 65.0),
    roll_prob: float = 0.0,
) -> tuple[list[np.ndarray], list[np.ndarray], dict]:
    """Cameras around a scene.

    Args:
        rng: the only source of randomness.
        layout: one of :data:`CAMERA_LAYOUTS`.
        n_views: number of cameras.
        width, height: image size in pixels.
        center: (3,) point the cameras look at.
        radius: radius of the region to frame.
        front: (3,) horizontal unit direction from the scene towards the cameras (dtu/forward).
        hfov_range: horizontal field of view range in degrees.
        roll_prob: probability that the whole rig is rolled about the optical axes by one
            uniform angle (photos taken in portrait or upside down, like Middlebury's temple).
            0 draws nothing from ``rng``, so older scenes are unchanged.

    Returns:
        ``(Ks, cam_from_worlds, info)``: lists of (3, 3) and (4, 4) float64 arrays, and a dict
        with ``hfov_deg``, ``distance`` and ``layout``.
    """
    if layout not in CAMERA_LAYOUTS:
        raise ValueError(f"camera layout must be one of {CAMERA_LAYOUTS}, got {layout!r}")
    center = np.asarray(center, np.float64)
    front = np.array([0.0, -1.0, 0.0]) if front is None else np.asarray(front, np.float64)
    front_az = float(np.arctan2(front[1], front[0]))
    hfov = float(rng.uniform(*hfov_range))
    K0 = intrinsics(width, height, hfov, rng)
    # the bounding sphere of the object region overestimates what the objects cover: "fill"
    # > 1 makes the object group fill a DTU-like 30-70 % of the image (edges may be cut)
    fill = rng.uniform(1.2, 2.0) if layout != "forward" else rng.uniform(1.3, 2.2)
    dist = framing_distance(radius, K0, width, height, fill)
    Ks, Ts = [], []
    if layout == "dtu":
        for az, el in dtu_positions(rng, n_views, front_az):
            d = dist * (1 + rng.normal(0, 0.02))
            eye = center + d * _sph(az + rng.normal(0, 0.01), el + rng.normal(0, 0.01))
            aim = center + rng.normal(0, 0.04 * radius, 3)
            Ts.append(_roll(look_at(eye, aim), rng.normal(0, np.radians(1.0))))
    elif layout == "orbit":
        n_rings = 1 if n_views < 24 else 2
        els = np.radians(rng.uniform(15, 50, n_rings))
        counts = [n_views // n_rings + (1 if i < n_views % n_rings else 0) for i in range(n_rings)]
        start = rng.uniform(0, 2 * np.pi)
        for el, c in zip(els, counts, strict=True):
            for a in np.linspace(0, 2 * np.pi, c, endpoint=False):
                d = dist * (1 + rng.normal(0, 0.02))
                eye = center + d * _sph(start + a + rng.normal(0, 0.01), el + rng.normal(0, 0.01))
                aim = center + rng.normal(0, 0.04 * radius, 3)
                Ts.append(_roll(look_at(eye, aim), rng.normal(0, np.radians(1.0))))
    else:  # forward
        el = np.radians(rng.uniform(5, 40))
        axis_from = _sph(front_az + rng.uniform(-0.3, 0.3), el)
        eye0 = center + dist * axis_from
        base = look_at(eye0, center)
        R0 = base[:3, :3]
        baseline = dist * rng.uniform(0.04, 0.15)
        cols = int(np.ceil(np.sqrt(n_views * 1.5)))
        rows = int(np.ceil(n_views / cols))
        grid = [(i % cols, i // cols) for i in range(n_views)]
        for gx, gy in grid:
            ox = (gx / max(cols - 1, 1) - 0.5) * 2 * baseline + rng.normal(0, 0.05 * baseline)
            oy = (gy / max(rows - 1, 1) - 0.5) * baseline + rng.normal(0, 0.05 * baseline)
            eye = eye0 + R0[0] * ox + R0[1] * oy
            aim = center + R0[0] * ox * 0.3 + rng.normal(0, 0.02 * radius, 3)
            Ts.append(_roll(look_at(eye, aim), rng.normal(0, np.radians(0.7))))
    for _ in Ts:
        K = K0.copy()
        s = 1 + rng.normal(0, 0.002)
        K[0, 0] *= s
        K[1, 1] *= s
        Ks.append(K)
    roll = 0.0
    if roll_prob > 0 and rng.random() < roll_prob:
        roll = float(rng.uniform(-np.pi, np.pi))
        Ts = [_roll(T, roll) for T in Ts]
    info = {"layout": layout, "hfov_deg": hfov, "distance": dist}
    if roll_prob > 0:
        info["roll_deg"] = float(np.degrees(roll))
    return Ks, Ts, info
