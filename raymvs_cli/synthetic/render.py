"""Ray-cast rendering of a synthetic :class:`~raymvs_cli.synthetic.scene.World` with exact depth.

Per view (:meth:`Renderer.render`):
1. GT depth: one ray through each pixel centre (integer pixel coordinates, K convention of
   ``types.View``), direction ``R^T K^-1 [u, v, 1]`` so that the ray parameter *is* the camera z.
   The hit triangle found by embree (open3d ``RaycastingScene``) is re-intersected in float64, so
   the depth is exact up to float64 rounding. No hit -> depth 0.
2. Colour: ``supersample^2`` stratified, jittered sub-pixel rays per pixel; at each hit
   ambient + Lambertian + Blinn-Phong from each light, with a cast shadow from an occlusion
   ray towards a random point of the (area) light; albedo from the material's triplanar
   texture in object coordinates; rays hitting nothing get a background gradient. Sub-samples
   are averaged (box filter).
3. Sensor: exposure and white balance jitter, vignetting, slight Gaussian blur, shot + read
   noise in linear space, gamma 1/2.2, 8-bit quantisation.

Everything is vectorised numpy in float32 (float64 only for the depth re-intersection).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .scene import Light, World
from .textures import sample_triplanar

_INVALID = np.uint32(0xFFFFFFFF)


@dataclass(frozen=True)
class Sensor:
    """Per-scene camera sensor model (per-view jitter is applied on top).

    Attributes:
        exposure: linear gain applied to the radiance.
        exposure_jitter: relative per-view exposure jitter (uniform +-).
        wb_jitter: std of the per-view, per-channel white-balance gain.
        vignetting: relative darkening at the image corners (0 = none).
        blur_sigma: Gaussian blur sigma in pixels (0 = none).
        shot_noise: variance per unit of linear signal (Poisson-like noise).
        read_noise: std of the signal-independent noise (linear units).
        gamma: display gamma (encoded = linear ** (1 / gamma)).
    """

    exposure: float = 1.0
    exposure_jitter: float = 0.08
    wb_jitter: float = 0.02
    vignetting: float = 0.15
    blur_sigma: float = 0.3
    shot_noise: float = 0.001
    read_noise: float = 0.003
    gamma: float = 2.2


def random_sensor(rng: np.random.Generator) -> Sensor:
    """A random but plausible sensor."""
    return Sensor(
        exposure=float(rng.uniform(0.8, 1.25)),
        exposure_jitter=float(rng.uniform(0.0, 0.12)),
        wb_jitter=float(rng.uniform(0.0, 0.03)),
        vignetting=float(rng.uniform(0.0, 0.35)),
        blur_sigma=float(rng.uniform(0.0, 0.7)),
        shot_noise=float(np.exp(rng.uniform(np.log(1e-4), np.log(4e-3)))),
        read_noise=float(np.exp(rng.uniform(np.log(5e-4), np.log(1e-2)))),
        gamma=float(rng.uniform(1.9, 2.4)),
    )


def jitter_lights(lights: list[Light], rng: np.random.Generator, amount: float) -> list[Light]:
    """Per-view variation of the lights: intensity, position and colour jitter of ``amount``.

    ``amount`` 0 returns the lights unchanged; 0.1 means ~10 % intensity and ~5 % of the light
    distance in position.
    """
    if amount <= 0:
        return list(lights)
    out = []
    for L in lights:
        d = float(np.linalg.norm(L.position))
        pos = L.position + rng.normal(0, 0.5 * amount * d, 3)
        col = (L.color * (1 + rng.normal(0, 0.3 * amount, 3))).astype(np.float32)
        irr = L.irradiance * float(np.clip(1 + rng.normal(0, amount), 0.3, 2.0))
        out.append(replace(L, position=pos, color=np.clip(col, 0, None), irradiance=irr))
    return out


def lighting_variants(
    world: World, rng: np.random.Generator, n: int = 7
) -> list[tuple[list[Light], np.ndarray]]:
    """``n`` distinct lightings (lights, ambient) like DTU's 7 LED settings.

    Variant 0 is the world's own lighting; the others rotate the lights about the vertical axis
    through the scene centre, change their elevation and strength, and change the ambient level
    (from a dim directional light to a bright diffuse one).
    """
    out = [(list(world.lights), world.ambient)]
    c = world.center
    for _ in range(1, n):
        lights = []
        for L in world.lights:
            rel = L.position - c
            a = rng.uniform(-1.2, 1.2)
            ca, sa = np.cos(a), np.sin(a)
            rel = np.array([ca * rel[0] - sa * rel[1], sa * rel[0] + ca * rel[1], rel[2]])
            rel[2] *= rng.uniform(0.7, 1.3)
            irr = L.irradiance * rng.uniform(0.5, 1.4)
            lights.append(replace(L, position=c + rel, irradiance=float(irr)))
        amb = (world.ambient * rng.uniform(0.4, 2.5)).astype(np.float32)
        out.append((lights, amb))
    return out


class Renderer:
    """Ray caster over one world (builds the BVH once, renders any number of views)."""

    def __init__(self, world: World) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.world = world
        self.scene = o3d.t.geometry.RaycastingScene()
        for mesh in world.meshes:
            self.scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, np.uint32)),
            )
        self.eps = float(world.radius) * 2e-5

    # ---- ray casting -----------------------------------------------------------------------
    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        """Cast rays: origins, dirs (N, 3) float32 -> dict of t (N,), gid (N,), pid (N,),
        uv (N, 2), ng (N, 3) geometric normals; t = inf and gid = 0xFFFFFFFF for no hit."""
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        out = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        return {
            "t": out["t_hit"].numpy(),
            "gid": out["geometry_ids"].numpy(),
            "pid": out["primitive_ids"].numpy(),
            "uv": out["primitive_uvs"].numpy(),
            "ng": out["primitive_normals"].numpy(),
        }

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tfar: float = 1.0) -> np.ndarray:
        """(N,) bool: something lies on ``origins + t dirs`` for t in (0, tfar)."""
        if len(origins) == 0:
            return np.zeros(0, bool)
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        return self.scene.test_occlusions(self._o3d.core.Tensor(rays), tnear=0.0, tfar=tfar).numpy()

    @staticmethod
    def pixel_dirs(
        K: np.ndarray, cam_from_world: np.ndarray, u: np.ndarray, v: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """World ray origin (3,) float64 and directions (N, 3) float64 through pixel coordinates
        (u, v) (N,), scaled so that the camera-space z of each direction is 1."""
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        Kinv = np.linalg.inv(K)
        pix = np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64)
        d_cam = pix @ Kinv.T
        d_cam /= d_cam[:, 2:3]
        return -R.T @ t, d_cam @ R  # (R^T d)^T = d^T R

    def exact_depth(
        self, K: np.ndarray, cam_from_world: np.ndarray, u: np.ndarray, v: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Camera-z depth (N,) float64 of the first surface along the rays through (u, v)
        (0 where no surface), re-intersected in float64, plus the raw hit record."""
        o, d = self.pixel_dirs(K, cam_from_world, u, v)
        hit = self.cast(np.broadcast_to(o.astype(np.float32), d.shape), d.astype(np.float32))
        depth = np.zeros(len(u), np.float64)
        ok = hit["gid"] != _INVALID
        idx = np.nonzero(ok)[0]
        if idx.size:
            tri = np.empty((idx.size, 3, 3), np.float64)
            gid, pid = hit["gid"][idx], hit["pid"][idx]
            for g in np.unique(gid):
                m = self.world.meshes[int(g)]
                sel = gid == g
                tri[sel] = m.vertices[m.triangles[pid[sel]]]
            e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
            n = np.cross(e1, e2)
            denom = np.einsum("ij,ij->i", n, d[idx])
            tt = np.einsum("ij,ij->i", n, tri[:, 0] - o[None]) / np.where(denom == 0, 1, denom)
            # fall back to embree's t where the plane is nearly parallel to the ray
            bad = (np.abs(denom) < 1e-12 * np.linalg.norm(n, axis=1)) | ~np.isfinite(tt)
            tt[bad] = hit["t"][idx][bad]
            depth[idx] = tt
        return depth, hit

    # ---- shading ---------------------------------------------------------------------------
    def shading_normals(self, hit: dict[str, np.ndarray], dirs: np.ndarray) -> tuple:
        """Geometric and shading normals (N, 3) float32 facing the ray origin."""
        ng = hit["ng"].astype(np.float32)
        ns = ng.copy()
        gid, pid, uv = hit["gid"], hit["pid"], hit["uv"]
        for g in np.unique(gid[gid != _INVALID]):
            m = self.world.meshes[int(g)]
            if not m.smooth:
                continue
            sel = np.nonzero(gid == g)[0]
            tri = m.triangles[pid[sel]]
            a, b = uv[sel, 0:1], uv[sel, 1:2]
            n = (1 - a - b) * m.normals[tri[:, 0]] + a * m.normals[tri[:, 1]]
            n += b * m.normals[tri[:, 2]]
            ns[sel] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        flip = np.einsum("ij,ij->i", ng, dirs) > 0
        ng[flip] *= -1
        ns[flip] *= -1
        # shading normals must not face away from the viewer (silhouettes of coarse meshes)
        back = np.einsum("ij,ij->i", ns, dirs) > 0
        ns[back] = ng[back]
        return ng, ns

    def albedo(self, hit: dict[str, np.ndarray], points: np.ndarray, normals: np.ndarray):
        """(N, 3) float32 albedo and (N,) kd, ks, shininess of each hit."""
        n = len(points)
        alb = np.zeros((n, 3), np.float32)
        kd = np.zeros(n, np.float32)
        ks = np.zeros(n, np.float32)
        shin = np.ones(n, np.float32)
        gid = hit["gid"]
        for g in np.unique(gid[gid != _INVALID]):
            m = self.world.meshes[int(g)]
            mat = m.material
            sel = np.nonzero(gid == g)[0]
            A = m.tex_from_world
            Rl = A[:3, :3].astype(np.float32)
            pl = points[sel] @ Rl.T + A[:3, 3].astype(np.float32)
            nl = normals[sel] @ Rl.T
            col = sample_triplanar(mat.texture, pl, nl, mat.tile)
            alb[sel] = col * mat.tint
            kd[sel], ks[sel], shin[sel] = mat.kd, mat.ks, mat.shininess
        return alb, kd, ks, shin

    def shade(
        self,
        origin: np.ndarray,
        dirs: np.ndarray,
        hit: dict[str, np.ndarray],
        lights: list[Light],
        ambient: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """(N, 3) float32 linear radiance along rays ``origin + t dirs`` (dirs (N, 3))."""
        n = len(dirs)
        out = np.empty((n, 3), np.float32)
        ok = hit["gid"] != _INVALID
        # background gradient by the ray's world elevation
        dn = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        top, bot = self.world.background
        s = (0.5 + 0.5 * dn[:, 2:3]).astype(np.float32)
        out[:] = bot[None] * (1 - s) + top[None] * s
        idx = np.nonzero(ok)[0]
        if idx.size == 0:
            return out
        h = {k: v[idx] for k, v in hit.items()}
        d = dn[idx].astype(np.float32)
        p = (origin[None].astype(np.float32) + h["t"][:, None] * dirs[idx]).astype(np.float32)
        ng, ns = self.shading_normals(h, d)
        alb, kd, ks, shin = self.albedo(h, p, ns)
        rad = (ambient[None] * kd[:, None]) * alb
        c = self.world.center.astype(np.float32)
        for L in lights:
            lp = L.position.astype(np.float32)
            if L.radius > 0:  # a random point of the area light per sample: soft shadows
                r = rng.normal(size=(idx.size, 3)).astype(np.float32)
                r *= (L.radius * rng.random(idx.size) ** (1 / 3)).astype(np.float32)[
                    :, None
                ] / np.linalg.norm(r, axis=1, keepdims=True)
                lpos = lp[None] + r
            else:
                lpos = np.broadcast_to(lp[None], (idx.size, 3))
            Lv = lpos - p
            dist2 = np.einsum("ij,ij->i", Lv, Lv)
            ldir = Lv / np.sqrt(dist2)[:, None]
            ndl = np.einsum("ij,ij->i", ns, ldir)
            lit = (ndl > 0) & (np.einsum("ij,ij->i", ng, ldir) > 0)
            li = np.nonzero(lit)[0]
            if li.size == 0:
                continue
            orig = p[li] + ng[li] * np.float32(self.eps)
            shadow = self.occluded(orig, lpos[li] - orig, tfar=1.0)
            li = li[~shadow]
            if li.size == 0:
                continue
            e0 = np.float32(L.irradiance * float(np.sum((lp - c) ** 2)))
            E = (e0 / dist2[li])[:, None] * L.color[None]  # irradiance facing the light
            hv = ldir[li] - d[li]
            hv /= np.maximum(np.linalg.norm(hv, axis=1, keepdims=True), 1e-12)
            ndh = np.maximum(np.einsum("ij,ij->i", ns[li], hv), 0)
            spec = ks[li] * ndh ** shin[li] * (shin[li] + 8) / (8 * 8)
            rad[li] += E * (kd[li, None] * alb[li] * ndl[li, None] + spec[:, None])
        out[idx] = rad
        return out

    # ---- one view --------------------------------------------------------------------------
    def render(
        self,
        K: np.ndarray,
        cam_from_world: np.ndarray,
        width: int,
        height: int,
        rng: np.random.Generator,
        lightings: list[tuple[list[Light], np.ndarray]],
        sensor: Sensor,
        supersample: int = 2,
    ) -> dict[str, object]:
        """Render one camera under one or more lightings.

        Args:
            K: (3, 3) intrinsics, integer pixel centres.
            cam_from_world: (4, 4) world -> camera.
            width, height: image size.
            rng: randomness of this view (jitter, light samples, noise).
            lightings: list of (lights, ambient (3,)); one image is produced per entry.
            sensor: the sensor model.
            supersample: s, s x s sub-pixel rays per pixel (1: one ray at the pixel centre).

        Returns:
            dict with ``images`` (list of (H, W, 3) uint8, one per lighting), ``depth`` (H, W)
            float32 camera z (0 = no surface), ``normals`` (H, W, 3) float32 world normals
            facing the camera (0 where no surface), ``mesh_id`` (H, W) int32 (-1 = none).
        """
        H, W = int(height), int(width)
        vv, uu = np.mgrid[0:H, 0:W]
        u = uu.ravel().astype(np.float64)
        v = vv.ravel().astype(np.float64)
        depth, chit = self.exact_depth(K, cam_from_world, u, v)
        o, dc = self.pixel_dirs(K, cam_from_world, u, v)
        ok = chit["gid"] != _INVALID
        normals = np.zeros((H * W, 3), np.float32)
        if ok.any():
            sub = {k: x[ok] for k, x in chit.items()}
            _, ns_c = self.shading_normals(sub, dc[ok].astype(np.float32))
            normals[ok] = ns_c
        mesh_id = np.where(ok, chit["gid"].astype(np.int64), -1).astype(np.int32)

        s = max(1, int(supersample))
        if s == 1:
            hit, dirs = chit, dc.astype(np.float32)
            n_sub = 1
        else:
            n_sub = s * s
            gy, gx = np.divmod(np.arange(n_sub), s)
            jit = rng.random((H * W, n_sub, 2))
            su = (u[:, None] - 0.5 + (gx[None] + jit[..., 0]) / s).ravel()
            sv = (v[:, None] - 0.5 + (gy[None] + jit[..., 1]) / s).ravel()
            _, d_sub = self.pixel_dirs(K, cam_from_world, su, sv)
            dirs = d_sub.astype(np.float32)
            hit = self.cast(np.broadcast_to(o.astype(np.float32), dirs.shape), dirs)

        images = []
        for lights, ambient in lightings:
            rad = self.shade(o, dirs, hit, lights, ambient, rng)
            lin = rad.reshape(H * W, n_sub, 3).mean(axis=1).reshape(H, W, 3)
            images.append(apply_sensor(lin, K, rng, sensor))
        return {
            "images": images,
            "depth": depth.reshape(H, W).astype(np.float32),
            "normals": normals.reshape(H, W, 3),
            "mesh_id": mesh_id.reshape(H, W),
        }


def apply_sensor(
    linear: np.ndarray, K: np.ndarray, rng: np.random.Generator, sensor: Sensor
) -> np.ndarray:
    """(H, W, 3) float32 linear radiance -> (H, W, 3) uint8 image (see module docstring)."""
    H, W = linear.shape[:2]
    gain = sensor.exposure * (1 + rng.uniform(-1, 1) * sensor.exposure_jitter)
    wb = 1 + rng.normal(0, sensor.wb_jitter, 3)
    wb /= wb[1]
    img = linear * np.float32(gain) * wb.astype(np.float32)[None, None]
    if sensor.vignetting > 0:
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        r2 = ((xx - K[0, 2]) / (W / 2)) ** 2 + ((yy - K[1, 2]) / (H / 2)) ** 2
        img *= (1 - sensor.vignetting * r2 / 2)[..., None].astype(np.float32)
    if sensor.blur_sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sensor.blur_sigma)
    img = np.clip(img, 0, None)
    sigma = np.sqrt(sensor.shot_noise * img + sensor.read_noise**2).astype(np.float32)
    img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    img = np.clip(img, 0, 1) ** np.float32(1 / sensor.gamma)
    return np.round(img * 255).astype(np.uint8)
