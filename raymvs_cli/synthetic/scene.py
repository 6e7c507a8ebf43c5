"""Procedural object-on-table scenes as triangle meshes with materials and lights.

World frame of a synthetic scene: z up, the table top is the plane z = 0, the object region is
centred near the origin. Sizes are drawn in millimetres (DTU-like: objects of 30-200 mm in a
region of 160-500 mm) and then every length is multiplied by one global ``scale`` drawn
log-uniformly (default [0.002, 5]), so that a network never learns an absolute unit:
``world units = millimetres * scale``.

Steps of :func:`random_world`:
1. ground: a large table plane or a finite table top; a backdrop (flat wall, curved cyclorama,
   relief wall, an enclosing room, or nothing, which leaves no-hit background pixels; "void"
   has no table either);
2. 3-8 objects from :data:`OBJECT_KINDS` (primitives, noise-displaced blobs and blocks,
   height-field mounds, thin poles and plates, concave bowls/cups/U-shapes/tori, lathed vases),
   random sizes and poses, resting on the table, stacked on each other or intersecting;
3. a material per surface (triplanar texture, tint, diffuse / specular weights, shininess);
4. one or two lights (point or small area lights) above the scene, an ambient term and a
   background gradient for rays that hit nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .shapes import (
    OBJECT_KINDS,
    box_mesh,
    grid_faces,
    noise3,
    quad,
    random_rotation,
    rotation,
    shape,
    vertex_normals,
)
from .textures import random_texture

_KIND_WEIGHTS = np.array([10, 8, 8, 5, 5, 9, 6, 5, 5, 5, 6, 6, 4, 8], np.float64)
BACKDROPS: tuple[str, ...] = ("none", "wall", "cyclorama", "room", "relief", "void")
# "void": no table and no backdrop (an object group on a dark background, like Middlebury's
# temple); "relief": a wall carved with a height field (facade-like, Strecha's fountain).
_BACKDROP_WEIGHTS = {"none": 0.22, "wall": 0.22, "cyclorama": 0.16, "room": 0.14, "relief": 0.14,
                     "void": 0.12}  # fmt: skip
_ORBIT_BACKDROPS = ("none", "room", "void")  # cameras all around: no single wall


@dataclass
class Material:
    """Surface appearance.

    Attributes:
        texture: (S, S, 3) float32 albedo texture in [0, 1].
        texture_kind: which generator made it (see ``textures.TEXTURE_KINDS``).
        tile: size of one texture tile in the mesh's texture frame (millimetres).
        tint: (3,) float32 multiplier on the texture.
        kd: diffuse weight.
        ks: specular weight (Blinn-Phong).
        shininess: Blinn-Phong exponent.
    """

    texture: np.ndarray
    texture_kind: str
    tile: float
    tint: np.ndarray
    kd: float
    ks: float
    shininess: float


@dataclass
class Mesh:
    """One surface of the scene.

    Attributes:
        name: e.g. ``"object_3_bowl"``, ``"table"``.
        kind: object kind or ``"table"`` / backdrop name.
        vertices: (V, 3) float32 world coordinates.
        triangles: (F, 3) int32 vertex indices.
        normals: (V, 3) float32 unit vertex normals (used when ``smooth``).
        smooth: interpolate vertex normals (curved surfaces) or use face normals (flat ones).
        tex_from_world: (4, 4) float64 world -> texture frame (object coordinates), so the
            texture sticks to the object.
        material: its appearance.
        is_object: part of the object region (counts for the bounding box).
    """

    name: str
    kind: str
    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    smooth: bool
    tex_from_world: np.ndarray
    material: Material
    is_object: bool


@dataclass
class Light:
    """A point light, or a small cube-shaped area light when ``radius > 0``.

    Attributes:
        position: (3,) world position.
        radius: area light half-size (shadow rays aim at random points of the cube).
        color: (3,) float32 colour (about unit luminance).
        irradiance: irradiance the light gives at ``World.center`` facing it (1/r^2 falloff).
    """

    position: np.ndarray
    radius: float
    color: np.ndarray
    irradiance: float


@dataclass
class World:
    """A complete synthetic scene (no cameras).

    Attributes:
        meshes: all surfaces.
        lights: one or two lights.
        ambient: (3,) float32 ambient light colour * strength.
        background: ((3,), (3,)) float32 colours of no-hit rays looking up / down (gradient).
        center: (3,) centre of the object region (cameras look at it).
        radius: radius of the object region's bounding sphere.
        bbox: ((3,), (3,)) min / max corners of the object region (objects, plus table under them).
        scale: world units per millimetre.
        backdrop: one of :data:`BACKDROPS`.
        info: small JSON-able description (object kinds, texture kinds...).
        sky: 0..1, how much the ambient light comes from above (0: uniform; 1: none from
            below), a cheap stand-in for sky light and ambient occlusion under objects.
    """

    meshes: list[Mesh]
    lights: list[Light]
    ambient: np.ndarray
    background: tuple[np.ndarray, np.ndarray]
    center: np.ndarray
    radius: float
    bbox: tuple[np.ndarray, np.ndarray]
    scale: float
    backdrop: str
    info: dict = field(default_factory=dict)
    sky: float = 0.0


# ---- mesh helpers (local frames in millimetres) --------------------------------------------


# ---- object shapes: (vertices, faces, smooth) in a local frame, base near z = 0 -------------


# ---- materials ------------------------------------------------------------------------------


def random_material(
    rng: np.random.Generator,
    footprint: float,
    split: str,
    kind: str | None = None,
    low_texture: float = 0.12,
    texture_size: int = 512,
    extent: float | None = None,
) -> Material:
    """A random material.

    Args:
        footprint: pixel footprint at the scene centre (mm).
        extent: size of the surface (mm): one texture tile then covers 0.25-1.5 of it (so that
            an object shows a few repetitions at most); without it texels project to 0.4-2.5
            pixels. Either way texels stay above 0.25 pixel footprints (no extreme aliasing).
    """
    tex, tex_kind = random_texture(rng, texture_size, split, kind, low_texture)
    S = tex.shape[0]
    if extent is not None:
        texel = extent * float(np.exp(rng.uniform(np.log(0.25), np.log(1.5)))) / S
    else:
        texel = footprint * float(np.exp(rng.uniform(np.log(0.4), np.log(2.5))))
    texel = max(texel, 0.25 * footprint)
    tint = (1.0 - rng.uniform(0, 0.25, 3)).astype(np.float32)
    kd = float(rng.uniform(0.6, 1.0))
    r = rng.random()
    if r < 0.35:  # matte
        ks, shin = float(rng.uniform(0.0, 0.05)), float(rng.uniform(2, 10))
    elif r < 0.8:  # satin / plastic
        ks, shin = float(rng.uniform(0.05, 0.35)), float(rng.uniform(10, 80))
    else:  # glossy (small sharp highlights)
        ks, shin = float(rng.uniform(0.3, 0.8)), float(rng.uniform(80, 400))
    return Material(tex, tex_kind, texel * S, tint, kd, ks, shin)


# ---- scene assembly -------------------------------------------------------------------------


def _make_mesh(
    name: str,
    kind: str,
    verts_local: np.ndarray,
    faces: np.ndarray,
    smooth: bool,
    world_from_local: np.ndarray,
    material: Material,
    is_object: bool,
) -> Mesh:
    R, t = world_from_local[:3, :3], world_from_local[:3, 3]
    v = verts_local @ R.T + t
    n = vertex_normals(v, faces)
    tex_from_world = np.linalg.inv(world_from_local)
    return Mesh(
        name,
        kind,
        v.astype(np.float32),
        faces.astype(np.int32),
        n.astype(np.float32),
        smooth,
        tex_from_world,
        material,
        is_object,
    )


def _similarity(R: np.ndarray, s: float, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R * s
    T[:3, 3] = t
    return T


def random_world(
    rng: np.random.Generator,
    num_objects: tuple[int, int] = (3, 8),
    scale_range: tuple[float, float] = (0.002, 5.0),
    texture_split: str = "all",
    image_width: int = 640,
    backdrop: str | None = None,
    low_texture: float = 0.12,
    scale: float | None = None,
    front: np.ndarray | None = None,
    region_mm: float | None = None,
    camera_layout: str = "dtu",
) -> World:
    """A random scene; see the module docstring for the steps.

    Args:
        rng: the only source of randomness.
        num_objects: inclusive range of the number of objects.
        scale_range: global scale (world units per mm) drawn log-uniformly in this range.
        texture_split: photographs usable for textures (``"all"``, ``"train"``, ``"test"``).
        image_width: image width in pixels (sets texel sizes: about a pixel footprint).
        backdrop: force one of :data:`BACKDROPS` (``None``: random).
        low_texture: probability that a surface gets a low-texture material.
        scale: force the global scale (e.g. to match a fixed camera rig).
        front: (3,) unit horizontal direction from the scene towards the cameras (the backdrop
            is put on the opposite side); default -y.
        region_mm: force the object region radius in mm (default: uniform in [80, 250]).
        camera_layout: the cameras' layout; with ``"orbit"`` (cameras all around) only
            backdrops that cannot hide the objects from some side are drawn.
    """
    if scale is None:
        lo, hi = np.log(scale_range[0]), np.log(scale_range[1])
        scale = float(np.exp(rng.uniform(lo, hi)))
    front = np.array([0.0, -1.0, 0.0]) if front is None else np.asarray(front, np.float64)
    front = front / np.linalg.norm(front)
    region = float(rng.uniform(80, 250))  # object region radius in mm
    if region_mm is not None:
        region = float(region_mm)
    footprint_mm = 2.8 * region / max(int(image_width), 1)  # pixel footprint at the centre
    n_obj = int(rng.integers(num_objects[0], num_objects[1] + 1))
    meshes: list[Mesh] = []
    kinds: list[str] = []
    tops: list[tuple[np.ndarray, float]] = []  # (xy centre, top z) of placed objects, mm

    def mat(lt: float = low_texture, extent: float | None = None) -> Material:
        return random_material(rng, footprint_mm, texture_split, None, lt, extent=extent)

    for k in range(n_obj):
        kind = str(rng.choice(OBJECT_KINDS, p=_KIND_WEIGHTS / _KIND_WEIGHTS.sum()))
        size = float(rng.uniform(0.25, 0.9) * region)
        v, f, smooth = shape(rng, kind, size)
        R = rotation([0, 0, 1], rng.uniform(0, 2 * np.pi))
        z0 = 0.0
        if tops and rng.random() < 0.2:  # stacked on an earlier object
            c, top = tops[int(rng.integers(len(tops)))]
            xy = c + rng.normal(0, 0.1 * size, 2)
            z0 = top - rng.uniform(0, 0.1) * size
        else:
            rr = region * np.sqrt(rng.random()) * 0.75
            a = rng.uniform(0, 2 * np.pi)
            xy = np.array([rr * np.cos(a), rr * np.sin(a)])
            if rng.random() < 0.08:  # floating
                z0 = rng.uniform(0.05, 0.4) * region
        if rng.random() < 0.12 and kind not in ("mound", "plate", "pole"):
            R = R @ random_rotation(rng)  # arbitrary pose (may intersect the table)
        vw = v @ R.T
        sink = rng.uniform(0, 0.15) * size if rng.random() < 0.25 else 0.0  # intersect table
        t = np.array([xy[0], xy[1], z0 - vw[:, 2].min() - sink])
        T = _similarity(R, scale, t * scale)
        material = mat(extent=size)
        meshes.append(_make_mesh(f"object_{k}_{kind}", kind, v, f, smooth, T, material, True))
        kinds.append(kind)
        top = float((vw[:, 2] + t[2]).max())
        tops.append((xy, top))

    # object region bounding box (world units), with the table under it
    allv = np.concatenate([m.vertices for m in meshes])
    lo, hi = allv.min(0).astype(np.float64), allv.max(0).astype(np.float64)
    lo[2] = min(lo[2], 0.0)
    center = 0.5 * (lo + hi)
    radius = float(0.5 * np.linalg.norm(hi - lo))

    # ground and backdrop (in mm then scaled)
    choices = BACKDROPS if camera_layout != "orbit" else _ORBIT_BACKDROPS
    if backdrop is None:
        weights = np.array([_BACKDROP_WEIGHTS[b] for b in choices])
        backdrop = str(rng.choice(choices, p=weights / weights.sum()))
    if backdrop not in BACKDROPS:
        raise ValueError(f"backdrop must be one of {BACKDROPS}, got {backdrop!r}")
    big = 12.0 * region
    S = _similarity(np.eye(3), scale, np.zeros(3))
    back_dist = region * rng.uniform(1.3, 3.5)
    right = np.cross(front, [0, 0, 1])
    up = np.array([0.0, 0.0, 1.0])
    table_mat = mat(lt=low_texture * 1.5, extent=region * 2 if rng.random() < 0.5 else None)
    obj_radius_mm = radius / scale
    room = np.inf
    if backdrop == "cyclorama":
        # floor that bends up into a wall behind the objects: profile in (along -front, z)
        bend = region * rng.uniform(0.5, 1.5)
        a = np.linspace(0, np.pi / 2, 24)
        along = np.concatenate([[-big], back_dist + bend * np.sin(a), [back_dist + bend]])
        zs = np.concatenate([[0], bend * (1 - np.cos(a)), [big]])
        across = np.linspace(-big, big, 2)
        P = (
            -front[None, None] * along[:, None, None]
            + right[None, None] * across[None, :, None]
            + up[None, None] * zs[:, None, None]
        ).reshape(-1, 3)
        faces = grid_faces(len(along), 2)
        meshes.append(_make_mesh("cyclorama", "cyclorama", P, faces, True, S, table_mat, False))
    elif backdrop != "void":
        if rng.random() < 0.25 and backdrop != "room":  # finite table top: its edge shows
            half = region * rng.uniform(1.5, 4.0)
            v, f = box_mesh(np.array([2 * half, 2 * half, region * 0.1]), 1)
            v[:, 2] -= region * 0.05
            meshes.append(_make_mesh("table", "table_top", v, f, False, S, table_mat, False))
        else:  # a large table (its far edge shows where there is no backdrop)
            half = big if backdrop != "none" else region * rng.uniform(2.5, 6.0)
            v, f = quad(-half, half, -half, half, 0.0)
            meshes.append(_make_mesh("table", "table", v, f, False, S, table_mat, False))
    walls: list[tuple[np.ndarray, float, bool]] = []  # (outward normal, distance, relief)
    if backdrop in ("wall", "relief"):
        walls.append((-front, back_dist, backdrop == "relief"))
    if backdrop == "room":
        # an enclosing room: its walls lie beyond any camera (cameras frame the region from
        # at most ~4.6 region radii), so no wall ever stands between a camera and the objects
        room = obj_radius_mm * rng.uniform(5.5, 8.0)
        walls += [(n, room * rng.uniform(1.0, 1.3), False) for n in (-front, front, right, -right)]
    for i, (nrm, dist, relief) in enumerate(walls):
        u = np.cross(nrm, up)
        c = nrm * dist
        n_grid = 96 if relief else 2
        t = np.linspace(-1, 1, n_grid)
        gu, gz = np.meshgrid(t * big, (t + 1) / 2 * big - 0.5 * region)
        P = c[None] + u[None] * gu.reshape(-1, 1) + up[None] * gz.reshape(-1, 1)
        if relief:  # a carved facade: height-field relief towards the objects
            q = np.stack([gu.ravel(), gz.ravel(), np.zeros(gu.size)], 1) / region
            h = noise3(rng, q, rng.uniform(0.5, 2.0), 5) * region * rng.uniform(0.1, 0.35)
            P = P - nrm[None] * np.clip(h, 0, None)[:, None]
        f = grid_faces(n_grid, n_grid)
        meshes.append(_make_mesh(f"wall_{i}", "wall", P, f, relief, S, mat(), False))

    # lights: above the scene, in the hemisphere of the cameras
    n_lights = 1 if rng.random() < 0.6 else 2
    lights = []
    cam_dist_mm = region * 3.0
    total = rng.uniform(0.5, 1.1)
    shares = rng.dirichlet(np.ones(n_lights) * 2.0) if n_lights > 1 else np.ones(1)
    for j in range(n_lights):
        az = np.arctan2(front[1], front[0]) + rng.uniform(-2.0, 2.0)
        el = rng.uniform(np.radians(25), np.radians(80))
        d = min(cam_dist_mm * rng.uniform(1.0, 3.0), 0.7 * room)  # inside a room
        pos = center / scale + d * np.array(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
        )
        temp = rng.uniform(-0.12, 0.12)
        color = np.array([1 + temp, 1.0, 1 - temp], np.float32)
        radius_mm = d * (rng.uniform(0.0, 0.08) if rng.random() < 0.7 else 0.0)
        lights.append(Light(pos * scale, radius_mm * scale, color, float(total * shares[j])))
    amb = np.float32(rng.uniform(0.06, 0.35)) * (1 + rng.uniform(-0.08, 0.08, 3)).astype(np.float32)
    top_v = (
        rng.uniform(0.0, 0.12) if backdrop == "void" and rng.random() < 0.8 else rng.uniform(0, 0.9)
    )
    top_c = np.float32(top_v) * (1 + rng.uniform(-0.2, 0.2, 3)).astype(np.float32)
    bot_c = np.clip(top_c * rng.uniform(0.3, 1.2), 0, 1).astype(np.float32)
    info = {
        "objects": kinds,
        "region_mm": region,
        "backdrop": backdrop,
        "textures": [m.material.texture_kind for m in meshes],
        "lights": n_lights,
    }
    return World(
        meshes=meshes,
        lights=lights,
        ambient=amb.astype(np.float32),
        sky=float(rng.uniform(0.2, 0.9)),
        background=(np.clip(top_c, 0, 1), bot_c),
        center=center,
        radius=radius,
        bbox=(lo, hi),
        scale=scale,
        backdrop=backdrop,
        info=info,
    )
