"""Ray-cast rendering of a synthetic :class:`~raymvs_cli.synthetic.scene.World` with exact depth.

Per view (:meth:`Renderer.render`):
1. GT depth: one ray through each pixel centre (integer pixel coordinates, K convention of
   ``types.View``), direction ``R^T K^-1 [u, v, 1]`` so that the ray parameter *is* the camera z.
   The hit triangle found by embree (open3d ``RaycastingScene``) is re-intersected in float64, so
   the depth is exact up to float64 rounding. No hit -> depth 0.
2. Colour: the pixel-centre ray is shaded; pixels at geometric edges or in high-contrast areas
   (adaptive supersampling) add ``supersample^2`` stratified, jittered sub-pixel rays; at each hit
   ambient + Lambertian + Blinn-Phong from each light, with a cast shadow from an occlusion
   ray towards a random point of the (area) light; albedo from the material's triplanar
   texture in object coordinates; rays hitting nothing get a background gradient. A pixel's
   samples are averaged (box filter).
3. Sensor: exposure and white balance jitter, vignetting, slight Gaussian blur, shot + read
   noise in linear space, gamma 1/2.2, 8-bit quantisation.

Everything is vectorised numpy in float32 (float64 only for the depth re-intersection).
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from ..core.errors import RaymvsError
from .scene import Light, World
from .sensor import Sensor, apply_sensor
from .textures import sample_triplanar

_INVALID = np.uint32(0xFFFFFFFF)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (N, 3) arrays (einsum: much faster than (a * b).sum(1))."""
    return np.einsum("ij,ij->i", a, b)


def _normalize(a: np.ndarray) -> np.ndarray:
    """Rows of (N, 3) scaled to unit length (zero rows stay zero)."""
    n = np.sqrt(_dot(a, a))
    return a * (1.0 / np.maximum(n, 1e-30))[:, None]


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


def import_open3d():
    """Import open3d or raise a :class:`RaymvsError` saying why (e.g. a missing libusb)."""
    try:
        import open3d as o3d
    except Exception as exc:  # noqa: BLE001 - ImportError / OSError from its shared libraries
        raise RaymvsError(
            f"open3d cannot be imported ({exc}); the synthetic renderer needs its "
            "RaycastingScene (on Debian/Ubuntu a missing libusb-1.0.so.0 comes from the "
            "libusb-1.0-0 package)"
        ) from None
    return o3d


class Renderer:
    """Ray caster over one world (builds the BVH once, renders any number of views)."""

    def __init__(self, world: World) -> None:
        o3d = import_open3d()

        self._o3d = o3d
        self.world = world
        self.scene = o3d.t.geometry.RaycastingScene()
        offsets = [0]
        planes, corner_normals = [], []
        for mesh in world.meshes:
            self.scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, np.uint32)),
            )
            offsets.append(offsets[-1] + len(mesh.triangles))
            # float64 plane (unit normal n, offset n.v0) of every triangle, for exact depths
            tri = mesh.vertices.astype(np.float64)[mesh.triangles]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
            planes.append(np.concatenate([n, np.einsum("ij,ij->i", n, tri[:, 0])[:, None]], 1))
            # shading normals at the 3 corners (the face normal for flat meshes)
            if mesh.smooth:
                corner_normals.append(mesh.normals[mesh.triangles])
            else:
                corner_normals.append(np.repeat(n[:, None].astype(np.float32), 3, axis=1))
        self._offsets = np.array(offsets[:-1], np.int64)
        self._planes = np.concatenate(planes)
        self._corner_normals = np.concatenate(corner_normals).astype(np.float32)
        self.eps = float(world.radius) * 2e-5

    def _global_tri(self, gid: np.ndarray, pid: np.ndarray) -> np.ndarray:
        """Index into the concatenated triangles of all meshes (hits only)."""
        return self._offsets[gid.astype(np.int64)] + pid.astype(np.int64)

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
        return self._occluded_rays(rays, tfar)

    def _occluded_rays(self, rays: np.ndarray, tfar: float) -> np.ndarray:
        if len(rays) == 0:
            return np.zeros(0, bool)
        t = self._o3d.core.Tensor(rays)
        return self.scene.test_occlusions(t, tnear=0.0, tfar=tfar).numpy()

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

    @staticmethod
    def pixel_dirs32(
        K: np.ndarray, cam_from_world: np.ndarray, u: np.ndarray, v: np.ndarray
    ) -> np.ndarray:
        """Like :meth:`pixel_dirs` (directions only) in float32, for the shading rays."""
        A = cam_from_world[:3, :3].T @ np.linalg.inv(K)  # world direction per (u, v, 1)
        A = A.astype(np.float32)
        out = np.empty((len(u), 3), np.float32)
        for c in range(3):
            out[:, c] = u * A[c, 0] + v * A[c, 1] + A[c, 2]
        return out

    def exact_depth(
        self, K: np.ndarray, cam_from_world: np.ndarray, u: np.ndarray, v: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Camera-z depth (N,) float64 of the first surface along the rays through (u, v)
        (0 where no surface), re-intersected in float64, plus the raw hit record, the ray
        origin (3,) and directions (N, 3) (float64, camera z = 1)."""
        o, d = self.pixel_dirs(K, cam_from_world, u, v)
        hit = self.cast(np.broadcast_to(o.astype(np.float32), d.shape), d.astype(np.float32))
        depth = np.zeros(len(u), np.float64)
        ok = hit["gid"] != _INVALID
        idx = np.nonzero(ok)[0]
        if idx.size:
            pl = self._planes[self._global_tri(hit["gid"][idx], hit["pid"][idx])]
            n = pl[:, :3]
            denom = np.einsum("ij,ij->i", n, d[idx])
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (pl[:, 3] - n @ o) / denom
            # fall back to embree's t where the plane is nearly parallel to the ray
            bad = (np.abs(denom) < 1e-9) | ~np.isfinite(tt)
            tt[bad] = hit["t"][idx][bad]
            depth[idx] = tt
        return depth, hit, o, d

    # ---- shading ---------------------------------------------------------------------------
    def shading_normals(self, hit: dict[str, np.ndarray], dirs: np.ndarray) -> tuple:
        """Geometric and shading normals (N, 3) float32 facing the ray origin (hits only)."""
        ng = hit["ng"].astype(np.float32)
        cn = self._corner_normals[self._global_tri(hit["gid"], hit["pid"])]
        a, b = hit["uv"][:, 0:1], hit["uv"][:, 1:2]
        ns = _normalize((1 - a - b) * cn[:, 0] + a * cn[:, 1] + b * cn[:, 2])
        return self._face_viewer(ng, ns, dirs)

    @staticmethod
    def _face_viewer(ng: np.ndarray, ns: np.ndarray, dirs: np.ndarray) -> tuple:
        flip = _dot(ng, dirs) > 0
        ng[flip] *= -1
        ns[flip] *= -1
        # shading normals must not face away from the viewer (silhouettes of coarse meshes)
        back = _dot(ns, dirs) > 0
        ns[back] = ng[back]
        return ng, ns

    def _surface(
        self, segments: list[tuple[int, slice]], pid: np.ndarray, uv: np.ndarray,
        ng: np.ndarray, p: np.ndarray, d: np.ndarray,
    ) -> tuple[np.ndarray, ...]:  # fmt: skip
        """Normals, albedo and material of hits sorted by mesh (``segments``: (mesh, slice)).

        Returns ng, ns (N, 3) facing the viewer, albedo (N, 3), kd, ks, shininess (N,).
        """
        n = len(p)
        ns = ng.copy()
        alb = np.empty((n, 3), np.float32)
        kd = np.empty(n, np.float32)
        ks = np.empty(n, np.float32)
        shin = np.empty(n, np.float32)
        for g, sl in segments:
            m = self.world.meshes[g]
            if m.smooth:  # interpolated vertex normals
                cn = self._corner_normals[self._offsets[g] + pid[sl].astype(np.int64)]
                a, b = uv[sl, 0:1], uv[sl, 1:2]
                ns[sl] = _normalize((1 - a - b) * cn[:, 0] + a * cn[:, 1] + b * cn[:, 2])
            kd[sl], ks[sl], shin[sl] = m.material.kd, m.material.ks, m.material.shininess
        ng, ns = self._face_viewer(ng, ns, d)
        for g, sl in segments:
            m = self.world.meshes[g]
            A = m.tex_from_world
            Rl = A[:3, :3].astype(np.float32)
            pl = p[sl] @ Rl.T + A[:3, 3].astype(np.float32)
            nl = ns[sl] @ Rl.T
            alb[sl] = sample_triplanar(m.material.texture, pl, nl, m.material.tile)
            alb[sl] *= m.material.tint
        return ng, ns, alb, kd, ks, shin

    def shade(
        self,
        origin: np.ndarray,
        dirs: np.ndarray,
        hit: dict[str, np.ndarray],
        lights: list[Light],
        ambient: np.ndarray,
        rng: np.random.Generator,
        normals_out: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, 3) float32 linear radiance along rays ``origin + t dirs`` (dirs (N, 3)).

        Hits are processed sorted by mesh, so that per-material work runs on contiguous
        slices. ``normals_out`` (N, 3), when given, receives the shading normals of the hits.
        """
        n = len(dirs)
        out = np.empty((n, 3), np.float32)
        gid = hit["gid"]
        ok = gid != _INVALID
        top, bot = self.world.background
        miss = np.nonzero(~ok)[0]
        if miss.size:  # background gradient by the ray's world elevation
            dm = dirs[miss]
            s = (0.5 + 0.5 * dm[:, 2] / np.sqrt(_dot(dm, dm)))[:, None].astype(np.float32)
            out[miss] = bot[None] * (1 - s) + top[None] * s
        idx = np.nonzero(ok)[0]
        if idx.size == 0:
            return out
        g16 = gid[idx].astype(np.uint16)  # < 65535 meshes: numpy radix-sorts 16-bit keys
        order = np.argsort(g16, kind="stable")
        idx = idx[order]
        present, starts, counts = np.unique(g16[order], return_index=True, return_counts=True)
        segments = [
            (int(g), slice(int(a), int(a + c)))
            for g, a, c in zip(present, starts, counts, strict=True)
        ]
        dh = dirs[idx]
        d = _normalize(dh)
        p = origin.astype(np.float32)[None] + hit["t"][idx, None] * dh
        del dh
        ng, ns, alb, kd, ks, shin = self._surface(
            segments, hit["pid"][idx], hit["uv"][idx], hit["ng"][idx].astype(np.float32), p, d
        )
        if normals_out is not None:
            normals_out[idx] = ns
        spec_segments = [(g, sl) for g, sl in segments if self.world.meshes[g].material.ks > 1e-3]
        diffuse = np.zeros((len(p), 3), np.float32)  # sum of kd * irradiance * colour
        spec_rgb = np.zeros((len(p), 3), np.float32) if spec_segments else None
        c = self.world.center.astype(np.float32)
        m = len(p)
        eps = np.float32(self.eps)
        for L in lights:
            lp = L.position.astype(np.float32)
            Lv = lp[None] - p
            if L.radius > 0:  # a random point of the (cube-shaped) area light: soft shadows
                r = rng.random((m, 3), dtype=np.float32)
                r -= np.float32(0.5)
                r *= np.float32(2 * L.radius)
                Lv += r
                del r
            dist2 = _dot(Lv, Lv)
            inv_dist = 1.0 / np.sqrt(dist2)
            ldir = Lv * inv_dist[:, None]
            ndl = _dot(ns, ldir)
            lit = (ndl > 0) & (_dot(ng, ldir) > 0)
            if not lit.any():
                continue
            # shadow rays from every hit (cheaper than gathering the lit ones first)
            rays = np.empty((m, 6), np.float32)
            off = ng * eps
            np.add(p, off, out=rays[:, :3])
            np.subtract(Lv, off, out=rays[:, 3:])
            del off
            lit &= ~self._occluded_rays(rays, tfar=1.0)
            del rays
            e0 = np.float32(L.irradiance * float(np.sum((lp - c) ** 2)))
            # irradiance facing the light, times visibility
            w = np.where(lit, e0 * inv_dist * inv_dist, np.float32(0)).astype(np.float32)
            col = L.color.astype(np.float32)
            diffuse += (w * kd * np.maximum(ndl, 0))[:, None] * col[None]
            for _, sl in spec_segments:  # Blinn-Phong lobe, normalised by (n + 8) / 8
                hv = _normalize(ldir[sl] - d[sl])
                ndh = np.maximum(_dot(ns[sl], hv), np.float32(0))
                sh = shin[sl]
                sp = w[sl] * ks[sl] * np.power(ndh, sh) * ((sh + 8) * np.float32(1 / 64))
                spec_rgb[sl] += sp[:, None] * col[None]
        # ambient from a sky-like hemisphere: brighter on upward-facing surfaces
        sky = np.float32(self.world.sky)
        amb_w = kd * ((1 - sky) + sky * (0.5 + 0.5 * ns[:, 2]))
        diffuse += ambient[None] * amb_w[:, None]
        rad = alb * diffuse
        if spec_rgb is not None:
            rad += spec_rgb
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
        contrast_threshold: float = 0.06,
    ) -> dict[str, object]:
        """Render one camera under one or more lightings.

        Args:
            K: (3, 3) intrinsics, integer pixel centres.
            cam_from_world: (4, 4) world -> camera.
            width, height: image size.
            rng: randomness of this view (jitter, light samples, noise).
            lightings: list of (lights, ambient (3,)); one image is produced per entry.
            sensor: the sensor model.
            supersample: s: pixels that need it (see :meth:`refine_mask`) average their
                centre ray with s x s stratified jittered sub-pixel rays; 1: centre ray only.
            contrast_threshold: see :meth:`refine_mask`; 0 supersamples every pixel.

        Returns:
            dict with ``images`` (list of (H, W, 3) uint8, one per lighting), ``depth`` (H, W)
            float32 camera z (0 = no surface), ``normals`` (H, W, 3) float32 world normals
            facing the camera (0 where no surface), ``mesh_id`` (H, W) int32 (-1 = none),
            ``refined`` (H, W) bool (pixels that were supersampled).
        """
        H, W = int(height), int(width)
        vv, uu = np.mgrid[0:H, 0:W]
        u = uu.ravel().astype(np.float64)
        v = vv.ravel().astype(np.float64)
        depth, chit, o, dc = self.exact_depth(K, cam_from_world, u, v)
        ok = chit["gid"] != _INVALID
        normals = np.zeros((H * W, 3), np.float32)
        mesh_id = np.where(ok, chit["gid"].astype(np.int64), -1).astype(np.int32)

        dirs_c = dc.astype(np.float32)
        lins = [
            self.shade(o, dirs_c, chit, ls, amb, rng, normals if k == 0 else None)
            for k, (ls, amb) in enumerate(lightings)
        ]
        s = max(1, int(supersample))
        refine = np.zeros(H * W, bool)
        if s > 1:
            # adaptive supersampling: pixels at geometric edges or in high-contrast areas
            refine = self.refine_mask(
                depth.reshape(H, W), mesh_id.reshape(H, W), normals.reshape(H, W, 3),
                lins[0].reshape(H, W, 3), contrast_threshold,
            ).ravel()  # fmt: skip
            ridx = np.nonzero(refine)[0]
            n_sub = s * s
            if ridx.size:
                gy, gx = np.divmod(np.arange(n_sub, dtype=np.float32), s)
                jit = rng.random((2, ridx.size, n_sub), dtype=np.float32)
                su = (u[ridx].astype(np.float32)[:, None] - 0.5 + (gx[None] + jit[0]) / s).ravel()
                sv = (v[ridx].astype(np.float32)[:, None] - 0.5 + (gy[None] + jit[1]) / s).ravel()
                dirs = self.pixel_dirs32(K, cam_from_world, su, sv)
                hit = self.cast(np.broadcast_to(o.astype(np.float32), dirs.shape), dirs)
                for k, (ls, amb) in enumerate(lightings):
                    rad = self.shade(o, dirs, hit, ls, amb, rng).reshape(ridx.size, n_sub, 3)
                    acc = lins[k][ridx]  # the centre sample counts too
                    for j in range(n_sub):
                        acc += rad[:, j]
                    lins[k][ridx] = acc * np.float32(1.0 / (n_sub + 1))
        images = [apply_sensor(lin.reshape(H, W, 3), K, rng, sensor) for lin in lins]
        return {
            "images": images,
            "depth": depth.reshape(H, W).astype(np.float32),
            "normals": normals.reshape(H, W, 3),
            "mesh_id": mesh_id.reshape(H, W),
            "refined": refine.reshape(H, W),
        }

    @staticmethod
    def refine_mask(
        depth: np.ndarray,
        mesh_id: np.ndarray,
        normals: np.ndarray,
        linear: np.ndarray,
        contrast_threshold: float,
    ) -> np.ndarray:
        """(H, W) bool: pixels that need supersampling.

        A pixel is refined when a 4-neighbour sees another mesh, a depth more than 1 % away or
        a normal more than ~25 deg away (geometric edges), or when the gamma-encoded luminance
        of its 3x3 neighbourhood spans more than ``contrast_threshold`` (texture detail, shadow
        and highlight edges) in the one-sample-per-pixel image.
        """
        H, W = depth.shape
        edge = np.zeros((H, W), bool)
        for axis in (0, 1):
            sl_a = (slice(None, -1), slice(None)) if axis == 0 else (slice(None), slice(None, -1))
            sl_b = (slice(1, None), slice(None)) if axis == 0 else (slice(None), slice(1, None))
            da, db = depth[sl_a], depth[sl_b]
            diff = mesh_id[sl_a] != mesh_id[sl_b]
            diff |= np.abs(da - db) > 0.01 * np.maximum(da, db)
            diff |= np.einsum("...c,...c->...", normals[sl_a], normals[sl_b]) < 0.9
            edge[sl_a] |= diff
            edge[sl_b] |= diff
        lum = linear @ np.array([0.25, 0.5, 0.25], np.float32)
        g = np.sqrt(np.clip(lum, 0, None)).astype(np.float32)  # ~ gamma encoding
        kernel = np.ones((3, 3), np.uint8)
        contrast = cv2.dilate(g, kernel) - cv2.erode(g, kernel)
        return edge | (contrast > contrast_threshold)
