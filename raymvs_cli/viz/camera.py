"""Where the renderer looks from: a camera that frames a cloud, upright by the photos' own up.

:func:`auto_camera` places a virtual camera outside the cloud, looking at its centre from the side
most photos saw it, with the photos' up as the picture's up (so a report picture is upright);
:func:`point_spacing` and :func:`local_spacing` give the splat sizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

SURROUND_MEAN = 0.5
"""Cameras whose mean unit viewing direction (their optical axes; without those, their unit
directions from the cloud centre) is shorter than this surround the scene (a ring has
~sin(elevation)); :func:`auto_camera` then looks from the first of them."""


UP_AGREEMENT = 0.25
"""When the photos' unit up vectors average to less than this (photos turned every which way),
image up is the up of the camera looked from (the first camera) instead of their mean."""


@dataclass(frozen=True)
class RenderCamera:
    """A pinhole camera for rendering.

    Attributes:
        K: (3, 3) intrinsics in pixels, integer pixel centres.
        cam_from_world: (4, 4) world -> camera.
        width, height: image size in pixels.
    """

    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int


def point_spacing(xyz: np.ndarray, sample: int = 20_000, seed: int = 0) -> float:
    """Median distance from (a sample of) the points to their nearest neighbour (0 if unknown)."""
    if len(xyz) < 2:
        return 0.0
    q = xyz
    if len(xyz) > sample:
        q = xyz[np.random.default_rng(seed).choice(len(xyz), sample, replace=False)]
    d, _ = cKDTree(xyz).query(q, k=2, workers=-1)
    d = d[:, 1]
    d = d[d > 0]
    return float(np.median(d)) if len(d) else 0.0


def local_spacing(xyz: np.ndarray, k: int = 4) -> np.ndarray:
    """(N,) distance of each point to its ``k``-th nearest neighbour, clipped to 0.5-3x the median.

    On a regular surface sampling with spacing s this is about s (about 1.1 s for random
    sampling), the splat size that closes the gaps between neighbours.
    """
    n = len(xyz)
    if n <= k:
        return np.full(n, point_spacing(xyz))
    d, _ = cKDTree(xyz).query(xyz, k=k + 1, workers=-1)
    s = d[:, k]
    med = float(np.median(s[s > 0])) if np.any(s > 0) else 0.0
    return np.clip(s, 0.5 * med, 3.0 * med)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(4, 4) cam_from_world of a camera at ``eye`` looking at ``target``, ``up`` up in the image.

    Camera axes: z towards the target, y down (opposite to ``up``), x = y cross z (right).
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    norm = np.linalg.norm(z)
    if norm == 0:
        raise ValueError("look_at: eye and target coincide")
    z /= norm
    u = np.asarray(up, dtype=np.float64)
    u = u - (u @ z) * z
    if np.linalg.norm(u) < 1e-9:  # up parallel to the view direction: take any perpendicular
        u = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    y = -u / np.linalg.norm(u)
    x = np.cross(y, z)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation of ``v`` about the unit ``axis`` by ``angle`` radians."""
    axis = axis / np.linalg.norm(axis)
    return (
        v * np.cos(angle)
        + np.cross(axis, v) * np.sin(angle)
        + axis * (axis @ v) * (1 - np.cos(angle))
    )


def camera_direction(
    offsets: np.ndarray, forwards: np.ndarray | None = None
) -> tuple[np.ndarray | None, int | None]:
    """Viewing direction from the photos' camera positions (``offsets``: (M, 3) centres minus
    the cloud centre, in photo order): the mean of their unit directions, or, when the cameras
    surround the scene, the direction of the first camera. Returns ``(direction, index of the
    camera looked from or None)``; ``(None, None)`` when no camera is away from the centre.

    The cameras surround the scene when the mean of their unit viewing directions
    (``forwards``: (M, 3) optical axes, camera ``+z`` in the world) is shorter than
    :data:`SURROUND_MEAN`: a ring looks at the scene from every side. Without ``forwards`` the
    unit directions from the centre are used instead; those misjudge a walk along a facade
    (cameras spread far to both sides, all looking the same way) as surrounding it, and the
    view would then be edge-on from the end of the walk."""
    norms = np.linalg.norm(offsets, axis=1)
    ok = np.flatnonzero(norms > 1e-12)
    if not len(ok):
        return None, None
    dirs = offsets[ok] / norms[ok, None]
    mean = dirs.mean(0)
    spread = np.linalg.norm(mean)
    if forwards is not None and len(forwards) == len(offsets):
        fwd = np.asarray(forwards, dtype=np.float64)[ok]
        fwd = fwd / np.maximum(np.linalg.norm(fwd, axis=1, keepdims=True), 1e-12)
        spread = np.linalg.norm(fwd.mean(0))
        if spread >= SURROUND_MEAN and np.linalg.norm(mean) < 1e-6:
            mean = -fwd.mean(0)  # cameras symmetric about the centre: look as they look
    if spread >= SURROUND_MEAN:
        return mean, None
    return dirs[0], int(ok[0])


def photos_up(ups: np.ndarray, k: int | None = None) -> np.ndarray:
    """Image up from the photos' world up vectors (``ups``: (M, 3), camera ``-y``): their mean
    unit vector, or, when they disagree (mean shorter than :data:`UP_AGREEMENT`), the up of
    camera ``k`` (the one looked from; default the first)."""
    ups = np.asarray(ups, dtype=np.float64)
    unit = ups / np.maximum(np.linalg.norm(ups, axis=1, keepdims=True), 1e-12)
    mean = unit.mean(0)
    if np.linalg.norm(mean) >= UP_AGREEMENT:
        return mean
    return unit[0 if k is None else k]


def auto_camera(
    xyz: np.ndarray,
    width: int = 1280,
    height: int = 960,
    normals: np.ndarray | None = None,
    cam_centres: np.ndarray | None = None,
    cam_ups: np.ndarray | None = None,
    azimuth: float = 0.0,
    elevation: float = 0.0,
    distance: float | None = None,
    fov_deg: float = 50.0,
    cam_forwards: np.ndarray | None = None,
) -> RenderCamera:
    """A camera framing the cloud (module docstring).

    Args:
        xyz: (N, 3) points.
        width, height: image size.
        normals: optional (N, 3) normals: choose the side of the principal axis they face.
        cam_centres: optional (M, 3) centres of the cameras that took the photos: view from their
            mean direction as seen from the cloud centre (:func:`camera_direction`).
        cam_ups: optional (M, 3) world "up" of those cameras (``-y`` axis): image up, whichever
            side the view is from (:func:`photos_up`).
        cam_forwards: optional (M, 3) viewing directions of those cameras (``+z`` axis): tell
            whether they surround the scene (:func:`camera_direction`).
        azimuth, elevation: degrees, orbit from the automatic direction (about image up, then
            about image right; positive elevation looks from higher up).
        distance: eye distance from the centre (default: outside the cloud's robust extent).
        fov_deg: field of view across the smaller image side when ``distance`` is given;
            otherwise the focal length is chosen so that the central 98 % of the points fill
            about 90 % of the image.
    """
    pts = np.asarray(xyz, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        raise ValueError("auto_camera: no finite points")
    centre = np.median(pts, axis=0)
    offsets = pts - centre
    radius = float(np.percentile(np.linalg.norm(offsets, axis=1), 98)) or 1.0
    # principal axes of the central 98 %
    core = offsets[np.linalg.norm(offsets, axis=1) <= radius]
    if len(core) >= 3:
        _, _, Vt = np.linalg.svd(core - core.mean(0), full_matrices=False)
    else:
        Vt = np.eye(3)
    axis_big, axis_small = Vt[0], Vt[2]
    up = np.cross(axis_small, axis_big)  # second principal axis: image up, longest side across
    # SVD's sign is arbitrary: point up along world -y (OpenCV / SfM frames, y down) or, if up
    # is nearer the z axis than the y axis, along +z (z-up frames)
    if (up[1] > 0) if abs(up[1]) >= abs(up[2]) else (up[2] < 0):
        up = -up
    if cam_centres is not None and len(cam_centres):
        forwards = None if cam_forwards is None else np.asarray(cam_forwards, dtype=np.float64)
        cam_offsets = np.asarray(cam_centres, dtype=np.float64) - centre
        direction, k = camera_direction(cam_offsets, forwards)
        if direction is None:
            direction = axis_small
        if cam_ups is not None and len(cam_ups):
            up = photos_up(cam_ups, k)
    else:
        direction = axis_small.copy()
        if normals is not None and len(normals):
            mean_n = np.nanmean(np.asarray(normals, dtype=np.float64), axis=0)
            if np.all(np.isfinite(mean_n)) and mean_n @ direction < 0:
                direction = -direction
    direction = direction / np.linalg.norm(direction)
    up = up - (up @ direction) * direction
    if np.linalg.norm(up) < 1e-9:
        up = np.cross(direction, [1.0, 0.0, 0.0] if abs(direction[0]) < 0.9 else [0, 1.0, 0])
    up /= np.linalg.norm(up)
    if azimuth:
        direction = _rotate(direction, up, np.radians(azimuth))
    if elevation:
        right = np.cross(up, direction)  # rotating towards up
        direction = _rotate(direction, right, -np.radians(elevation))
        up = _rotate(up, right, -np.radians(elevation))
    half = np.radians(fov_deg) / 2
    fit = distance is None
    if fit:
        distance = 1.1 * radius / np.sin(half)
    f = 0.5 * min(width, height) / np.tan(half)
    eye = centre + distance * direction
    T = look_at(eye, centre, up)
    cx, cy = (width - 1) / 2, (height - 1) / 2
    if fit:  # zoom and shift so that the robust projected extent fills ~90 % of the frame
        cam = core @ T[:3, :3].T + (T[:3, :3] @ centre + T[:3, 3])
        cam = cam[cam[:, 2] > 1e-9 * distance]
        if len(cam):
            lo_x, hi_x = np.percentile(cam[:, 0] / cam[:, 2], [1, 99])
            lo_y, hi_y = np.percentile(cam[:, 1] / cam[:, 2], [1, 99])
            f_fit = min(
                0.9 * width / max(hi_x - lo_x, 1e-12), 0.9 * height / max(hi_y - lo_y, 1e-12)
            )
            f = float(np.clip(f_fit, 0.05 * f, 50.0 * f))
            cx -= f * (lo_x + hi_x) / 2
            cy -= f * (lo_y + hi_y) / 2
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    return RenderCamera(K, T, int(width), int(height))
