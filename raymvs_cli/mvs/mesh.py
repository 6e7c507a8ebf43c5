"""A surface from the fused cloud: screened Poisson reconstruction (Kazhdan & Hoppe 2013).

Steps of :func:`poisson_mesh` (open3d, imported inside the functions):

1. keep the finite points with a non-zero normal (at least :data:`MIN_POINTS`);
2. screened Poisson on the oriented points (open3d ``create_from_point_cloud_poisson``, octree
   depth ``depth``: a grid of at most 2^depth cells across the cloud); vertex colours are
   interpolated from the points' colours;
3. trim: drop the faces with a vertex whose Poisson density (how many points support it) is
   below the ``trim`` quantile of the densities: the surface Poisson invents to close holes
   and the open borders of the capture has few points behind it;
4. crop to the cloud's axis-aligned bounding box, padded by ``padding`` times its diagonal (the
   closed surface balloons out past the data where nothing was seen);
5. drop the vertices no face uses; vertex normals are the area-weighted face normals.

:func:`estimate_normals` gives a cloud without normals consistently oriented ones.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..core.errors import RaymvsError
from ..core.progress import ProgressFn, no_progress

log = logging.getLogger(__name__)

MIN_POINTS = 100
"""Fewer usable points than this cannot make a surface."""


@dataclass(frozen=True)
class PoissonMesh:
    """A triangle mesh and what :func:`poisson_mesh` removed to get it.

    Attributes:
        vertices: (V, 3) float64 positions (the cloud's units and frame).
        faces: (F, 3) int64 vertex indices, consistently wound (normals point outwards, the side
            the points' normals face).
        colors: (V, 3) uint8 vertex colours, or None for an uncoloured cloud.
        normals: (V, 3) float64 unit vertex normals (area-weighted face normals).
        faces_poisson: faces of the surface Poisson returned.
        faces_trimmed: faces dropped for a low-density vertex (step 3).
        faces_cropped: faces dropped outside the padded bounding box (step 4).
        density_threshold: the density below which vertices were trimmed.
        points_used: input points the surface was fitted to (step 1).
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    normals: np.ndarray
    faces_poisson: int
    faces_trimmed: int
    faces_cropped: int
    density_threshold: float
    points_used: int


def _o3d():
    try:
        import open3d as o3d
    except Exception as exc:  # noqa: BLE001 - open3d fails with OSError/ImportError variants
        raise RaymvsError(f"open3d cannot be imported ({exc}); it is needed for meshing") from None
    return o3d


def _usable(points: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    """(N,) mask of finite points with (if given) finite, non-zero normals."""
    ok = np.isfinite(points).all(1)
    if normals is not None:
        ok &= np.isfinite(normals).all(1) & (np.linalg.norm(normals, axis=1) > 0)
    return ok


def _check_cloud(points: np.ndarray, what: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{what}: points must be (N, 3), got {points.shape}")
    return points


def estimate_normals(
    points: np.ndarray, cam_centres: np.ndarray | None = None, neighbours: int = 30
) -> np.ndarray:
    """(N, 3) unit normals of a cloud, oriented consistently.

    Each normal is the smallest principal axis of the point's ``neighbours`` nearest
    neighbours. Orientation: towards the nearest camera centre when ``cam_centres`` ((M, 3),
    the cameras that saw the points) are given - a fused point was seen from its outer side;
    otherwise propagated across the cloud (open3d ``orient_normals_consistent_tangent_plane``)
    and then flipped as a whole so that most normals point away from the cloud's centroid.

    Raises:
        RaymvsError: fewer than :data:`MIN_POINTS` finite points.
    """
    from scipy.spatial import cKDTree

    o3d = _o3d()
    points = _check_cloud(points, "estimate_normals")
    ok = np.isfinite(points).all(1)
    if int(ok.sum()) < MIN_POINTS:
        raise RaymvsError(f"{int(ok.sum())} finite points; normals need at least {MIN_POINTS}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[ok]))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=neighbours))
    if cam_centres is not None and len(cam_centres):
        n = np.asarray(pcd.normals)
        centres = np.asarray(cam_centres, dtype=np.float64)
        _, nearest = cKDTree(centres).query(points[ok])
        flip = np.sum(n * (centres[nearest] - points[ok]), axis=1) < 0
        n[flip] *= -1
        normals_ok = n
    else:
        pcd.orient_normals_consistent_tangent_plane(min(15, neighbours))
        normals_ok = np.asarray(pcd.normals)
        outward = np.sum(normals_ok * (points[ok] - points[ok].mean(0)), axis=1)
        if np.mean(outward > 0) < 0.5:
            normals_ok = -normals_ok
    out = np.full(points.shape, np.nan)
    out[ok] = normals_ok
    return out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals of a mesh (zero for unused vertices)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, f[:, k], face_n)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.divide(acc, length, out=np.zeros_like(acc), where=length > 0)


def poisson_mesh(
    points: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray | None = None,
    depth: int = 9,
    trim: float = 0.05,
    padding: float = 0.02,
    threads: int = -1,
    progress: ProgressFn = no_progress,
) -> PoissonMesh:
    """Screened Poisson surface of an oriented cloud, trimmed and cropped (module docstring).

    Args:
        points: (N, 3) positions.
        normals: (N, 3) normals pointing out of the surface (any length > 0; points with a zero
            or non-finite normal are left out). :func:`estimate_normals` makes them.
        colors: optional (N, 3) uint8 colours: the vertices get interpolated colours.
        depth: Poisson octree depth (resolution 2^depth across the cloud; each step up is ~4x
            the faces and time).
        trim: quantile of the vertex densities below which faces are dropped (0: none).
        padding: the crop box is the cloud's bounding box grown by this fraction of its
            diagonal on every side.
        threads: Poisson solver threads (-1: all cores).
        progress: progress callback (``progress(task, done, total)``).
    Raises:
        ValueError: malformed arrays or parameters.
        RaymvsError: fewer than :data:`MIN_POINTS` usable points, or an empty surface.
    """
    points = _check_cloud(points, "poisson_mesh")
    normals = np.asarray(normals, dtype=np.float64)
    if normals.shape != points.shape:
        raise ValueError(f"poisson_mesh: normals must be {points.shape}, got {normals.shape}")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape or colors.dtype != np.uint8:
            raise ValueError(
                f"poisson_mesh: colors must be uint8 {points.shape}, got {colors.dtype} "
                f"{colors.shape}"
            )
    if not 1 <= int(depth) <= 16:
        raise ValueError(f"poisson_mesh: depth must be in 1..16, got {depth}")
    if not 0.0 <= trim < 1.0:
        raise ValueError(f"poisson_mesh: trim must be in [0, 1), got {trim}")
    if padding < 0:
        raise ValueError(f"poisson_mesh: padding must be >= 0, got {padding}")
    ok = _usable(points, normals)
    n_used = int(ok.sum())
    if n_used < MIN_POINTS:
        raise RaymvsError(
            f"{n_used} usable points (finite, with a normal); a surface needs at least {MIN_POINTS}"
        )
    if n_used < len(points):
        log.info("left out %d points without a finite position or normal", len(points) - n_used)
    pts, nrm = points[ok], normals[ok]

    o3d = _o3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm / np.linalg.norm(nrm, axis=1, keepdims=True))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(colors[ok].astype(np.float64) / 255.0)
    task = f"Poisson surface (depth {int(depth)}, {n_used:,} points)"
    progress(task, 0, None)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=int(depth), n_threads=int(threads)
        )
    progress(task, 1, 1)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    density = np.asarray(densities, dtype=np.float64)
    vcol = None
    if colors is not None and mesh.has_vertex_colors():
        rgb = np.asarray(mesh.vertex_colors)
        vcol = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    n_poisson = len(faces)
    if n_poisson == 0:
        raise RaymvsError("Poisson reconstruction returned no surface (are the normals valid?)")

    # 3. trim faces with a low-density vertex
    threshold = float(np.quantile(density, trim)) if trim > 0 else -np.inf
    dense_enough = density >= threshold
    keep = dense_enough[faces].all(1)
    n_trimmed = int((~keep).sum())
    faces = faces[keep]
    # 4. crop to the padded bounding box of the points
    lo, hi = pts.min(0), pts.max(0)
    pad = padding * float(np.linalg.norm(hi - lo))
    inside = np.all((vertices >= lo - pad) & (vertices <= hi + pad), axis=1)
    keep = inside[faces].all(1)
    n_cropped = int((~keep).sum())
    faces = faces[keep]
    if len(faces) == 0:
        raise RaymvsError("no face left after trimming and cropping (try a smaller --trim)")
    # 5. drop unused vertices
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    new_index = np.cumsum(used) - 1
    faces = new_index[faces]
    vertices = vertices[used]
    if vcol is not None:
        vcol = vcol[used]
    return PoissonMesh(
        vertices=vertices,
        faces=faces,
        colors=vcol,
        normals=vertex_normals(vertices, faces),
        faces_poisson=n_poisson,
        faces_trimmed=n_trimmed,
        faces_cropped=n_cropped,
        density_threshold=float(threshold),
        points_used=n_used,
    )
