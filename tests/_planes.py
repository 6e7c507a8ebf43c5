"""Shared helpers for the filtering / fusion tests: exact depth maps of a plane."""

from __future__ import annotations

import numpy as np


def look_at(center, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """(4, 4) cam_from_world for a camera at ``center`` looking at ``target`` (y down)."""
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, float), z)  # right = down x forward
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def plane_depth(K, cam_from_world, normal, offset, width, height) -> np.ndarray:
    """(H, W) camera-z depth of the plane ``normal . X = offset`` (0 where behind / parallel)."""
    normal = np.asarray(normal, float)
    world_from_cam = np.linalg.inv(cam_from_world)
    R, C = world_from_cam[:3, :3], world_from_cam[:3, 3]
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    pix = np.stack([u, v, np.ones_like(u)], -1)
    rays = pix @ np.linalg.inv(K).T @ R.T  # world direction with camera z = 1
    denom = rays @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        d = (offset - normal @ C) / denom
    d[~np.isfinite(d) | (d <= 0)] = 0.0
    return d.astype(np.float32)


def project(K, cam_from_world, X):
    """(N, 3) world -> (N, 2) pixels, (N,) depth."""
    cam = X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    uvw = cam @ np.asarray(K).T
    return uvw[:, :2] / uvw[:, 2:3], cam[:, 2]
