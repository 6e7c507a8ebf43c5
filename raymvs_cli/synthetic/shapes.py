"""Triangle meshes of the synthetic scenes' objects: primitives, lathed and displaced shapes.

Each shape is (vertices, faces, smooth) in a local frame with its base near z = 0; sizes are in
the scene's millimetres before its global scale (see :mod:`raymvs_cli.synthetic.scene`).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates

OBJECT_KINDS: tuple[str, ...] = (
    "box",
    "sphere",
    "cylinder",
    "cone",
    "torus",
    "blob",
    "rock_box",
    "mound",
    "pole",
    "plate",
    "bowl",
    "cup",
    "u_shape",
    "vase",
)


def grid_faces(rows: int, cols: int, offset: int = 0) -> np.ndarray:
    """Triangles of a (rows, cols) vertex grid stored row-major -> (2 (rows-1)(cols-1), 3)."""
    r, c = np.mgrid[0 : rows - 1, 0 : cols - 1]
    a = (r * cols + c).ravel() + offset
    b, d, e = a + 1, a + cols, a + cols + 1
    return np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, e], 1)]).astype(np.int32)


def lathe(r: np.ndarray, z: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about the z axis of the profile (r[i], z[i]).

    Repeat a profile point to get a sharp crease there (the degenerate ring in between adds
    nothing to the area-weighted normals).
    """
    theta = np.linspace(0.0, 2 * np.pi, segments + 1)[:-1]
    ct, st = np.cos(theta), np.sin(theta)
    verts = np.stack(
        [r[:, None] * ct[None], r[:, None] * st[None], np.repeat(z[:, None], segments, 1)], -1
    ).reshape(-1, 3)
    rows, cols = len(r), segments
    # wrap around: build faces on a (rows, cols+1) grid and fold the last column onto the first
    faces = grid_faces(rows, cols + 1)
    row, col = faces // (cols + 1), faces % (cols + 1)
    faces = row * cols + col % cols
    return verts, faces.astype(np.int32)


def box_mesh(size: np.ndarray, subdiv: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box centred on the origin, each face an (n+1)^2 grid (not welded)."""
    n = max(1, subdiv) + 1
    t = np.linspace(-0.5, 0.5, n)
    uu, vv = np.meshgrid(t, t)
    verts, faces = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((n * n, 3))
            a, b = [i for i in range(3) if i != axis]
            p[:, axis] = 0.5 * sign
            p[:, a], p[:, b] = uu.ravel(), vv.ravel()
            faces.append(grid_faces(n, n, offset=sum(len(x) for x in verts)))
            verts.append(p)
    return np.concatenate(verts) * np.asarray(size)[None], np.concatenate(faces)


def weld(verts: np.ndarray, faces: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Merge coincident vertices (so that displacement and normals are continuous)."""
    key = np.round(verts / tol).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return verts[first], inverse.reshape(-1)[faces].astype(np.int32)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals."""
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    fn = np.cross(v1 - v0, v2 - v0)
    n = np.zeros_like(verts)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-20)


def noise3(rng: np.random.Generator, pts: np.ndarray, freq: float, octaves: int = 4) -> np.ndarray:
    """Smooth 3-D value noise in ~[-1, 1] at (N, 3) points, ``freq`` features per unit."""
    out = np.zeros(len(pts))
    amp, total = 1.0, 0.0
    for _ in range(octaves):
        lattice = rng.uniform(-1, 1, (16, 16, 16))
        coords = (pts * freq + rng.uniform(0, 16, 3)).T
        out += amp * map_coordinates(lattice, coords, order=3, mode="grid-wrap")
        total += amp
        amp *= 0.5
        freq *= 2.0
    return out / total


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def shape(rng: np.random.Generator, kind: str, size: float) -> tuple[np.ndarray, np.ndarray, bool]:
    s = size
    if kind == "box":
        dims = s * rng.uniform(0.35, 1.0, 3)
        v, f = box_mesh(dims, 1)
        v[:, 2] += dims[2] / 2
        return v, f, False
    if kind == "sphere":
        t = np.linspace(0, np.pi, 48)
        r0 = s / 2
        v, f = lathe(r0 * np.sin(t), r0 * (1 - np.cos(t)), 96)
        v *= np.array([1.0, rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.2)])  # ellipsoids too
        return v, f, True
    if kind == "cylinder":
        r0, h = s * rng.uniform(0.15, 0.5), s * rng.uniform(0.4, 1.3)
        r = np.array([0, r0, r0, r0, r0, 0])
        z = np.array([0, 0, 0, h, h, h])
        v, f = lathe(r, z, 96)
        return v, f, True
    if kind == "cone":
        r0, h = s * rng.uniform(0.2, 0.5), s * rng.uniform(0.5, 1.2)
        r1 = r0 * (rng.uniform(0.0, 0.6) if rng.random() < 0.6 else 0.0)
        r = np.array([0, r0, r0, r1, r1, 0])
        z = np.array([0, 0, 0, h, h, h])
        v, f = lathe(r, z, 96)
        return v, f, True
    if kind == "torus":
        R0 = s * rng.uniform(0.25, 0.45)
        r0 = R0 * rng.uniform(0.15, 0.5)
        t = np.linspace(0, 2 * np.pi, 33)
        v, f = lathe(R0 + r0 * np.cos(t), r0 * np.sin(t), 96)
        if rng.random() < 0.5:  # standing up like a ring, else lying on the table
            v = v @ rotation([1, 0, 0], np.pi / 2).T
            v[:, 2] += R0 + r0
        else:
            v[:, 2] += r0
        return v, f, True
    if kind == "blob":
        v, f = weld(*box_mesh(np.ones(3), 24))
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
        amp = rng.uniform(0.08, 0.3)
        v = v * (1 + amp * noise3(rng, v, rng.uniform(0.8, 2.5), 4))[:, None]
        v *= s / 2 * rng.uniform(0.6, 1.0, 3)
        return v, f, True
    if kind == "rock_box":
        dims = s * rng.uniform(0.4, 1.0, 3)
        v, f = weld(*box_mesh(dims, 20))
        d = noise3(rng, v / s, rng.uniform(1.5, 5.0), 4) * s * rng.uniform(0.02, 0.07)
        v = v + vertex_normals(v, f) * d[:, None]
        v[:, 2] -= v[:, 2].min()
        return v, f, True
    if kind == "mound":
        n = 64
        t = np.linspace(-1, 1, n)
        xx, yy = np.meshgrid(t, t)
        pts = np.stack([xx.ravel(), yy.ravel(), np.zeros(n * n)], 1)
        h = 0.5 + 0.5 * noise3(rng, pts, rng.uniform(0.7, 2.0), 5)
        window = np.clip(1 - (xx.ravel() ** 2 + yy.ravel() ** 2), 0, 1) ** 0.7
        z = h * window * s * rng.uniform(0.15, 0.5)
        v = np.stack([xx.ravel() * s / 2, yy.ravel() * s / 2, z], 1)
        f = grid_faces(n, n)
        return v, f, True
    if kind == "pole":
        r0, h = s * rng.uniform(0.015, 0.05), s * rng.uniform(0.8, 2.0)
        v, f = lathe(np.array([0, r0, r0, r0, r0, 0]), np.array([0, 0, 0, h, h, h]), 32)
        if rng.random() < 0.4:  # leaning
            v = v @ rotation([1, 0, 0], rng.uniform(0.1, 0.8)).T
            v[:, 2] -= v[:, 2].min()
        return v, f, True
    if kind == "plate":
        dims = np.array([s * rng.uniform(0.5, 1.2), s * rng.uniform(0.01, 0.04), s])
        dims[2] *= rng.uniform(0.4, 1.1)
        v, f = box_mesh(dims, 1)
        if rng.random() < 0.35:  # lying flat
            v = v @ rotation([1, 0, 0], np.pi / 2).T
        elif rng.random() < 0.5:  # leaning
            v = v @ rotation([1, 0, 0], rng.uniform(0.1, 0.5)).T
        v[:, 2] -= v[:, 2].min()
        return v, f, False
    if kind == "bowl":
        R0 = s / 2
        th = R0 * rng.uniform(0.03, 0.1)
        a = np.linspace(0, np.pi / 2 * rng.uniform(0.7, 1.0), 24)
        outer_r, outer_z = R0 * np.sin(a), R0 * (1 - np.cos(a))
        inner_r, inner_z = (R0 - th) * np.sin(a[::-1]), th + (R0 - th) * (1 - np.cos(a[::-1]))
        inner_z = np.minimum(inner_z, outer_z[-1])
        r = np.concatenate([outer_r, [outer_r[-1]], inner_r])
        z = np.concatenate([outer_z, [outer_z[-1]], inner_z])
        v, f = lathe(r, z, 96)
        v[:, 2] *= rng.uniform(0.5, 1.0)
        return v, f, True
    if kind == "cup":
        r0, h = s * rng.uniform(0.2, 0.45), s * rng.uniform(0.5, 1.2)
        th = r0 * rng.uniform(0.05, 0.15)
        r = np.array([0, r0, r0, r0, r0, r0 - th, r0 - th, r0 - th, r0 - th, 0])
        z = np.array([0, 0, 0, h, h, h, h, th, th, th])
        v, f = lathe(r, z, 96)
        return v, f, True
    if kind == "u_shape":
        w, d, h = s * rng.uniform(0.6, 1.0), s * rng.uniform(0.15, 0.4), s * rng.uniform(0.5, 1.0)
        th = s * rng.uniform(0.06, 0.15)
        parts = [
            (np.array([w, d, th]), np.array([0, 0, th / 2])),
            (np.array([th, d, h]), np.array([-(w - th) / 2, 0, h / 2])),
            (np.array([th, d, h]), np.array([(w - th) / 2, 0, h / 2])),
        ]
        vs, fs, off = [], [], 0
        for dims, c in parts:
            pv, pf = box_mesh(dims, 1)
            vs.append(pv + c)
            fs.append(pf + off)
            off += len(pv)
        v, f = np.concatenate(vs), np.concatenate(fs)
        if rng.random() < 0.4:  # an arch: U upside down
            v[:, 2] = h - v[:, 2]
        return v, f, False
    if kind == "vase":
        h = s * rng.uniform(0.7, 1.6)
        zz = np.linspace(0, h, 40)
        prof = 0.5 + 0.5 * noise3(rng, np.stack([zz / h, 0 * zz, 0 * zz], 1), 1.5, 2)
        rr = s * (0.12 + 0.3 * prof)
        th = rr.min() * 0.15
        r = np.concatenate([[0, rr[0]], rr, [rr[-1] - th], (rr - th)[::-1][:-3], [0]])
        z = np.concatenate([[0, 0], zz, [h], zz[::-1][:-3], [zz[3]]])
        v, f = lathe(r, z, 96)
        return v, f, True
    raise ValueError(f"unknown object kind {kind!r}; valid: {OBJECT_KINDS}")


def quad(x0: float, x1: float, y0: float, y1: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]], np.int32)
