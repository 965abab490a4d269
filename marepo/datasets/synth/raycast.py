"""Vectorised ray casting of a :class:`World`: RGB with sun, sky light and hard shadows, and exact z-depth.

Rays go through pixel centres ``(col + 0.5, row + 0.5)`` with directions ``R_c2w K^-1 [u, v, 1]``, so
a ray's parameter ``t`` at its hit *is* the camera-frame z-depth. One numpy pass per primitive over the
rays of the 16x16-pixel tiles its bounding sphere touches (no per-pixel Python), float32 throughout.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from marepo.datasets.synth.textures import fbm
from marepo.datasets.synth.world import World

F32 = np.float32


@dataclass
class Lighting:
    """Illumination and camera response of one scan (scans differ, like two visits to a place)."""

    sun_dir: np.ndarray        # unit vector towards the sun (world, z up)
    sun: float                 # direct light strength
    ambient: float             # sky light strength
    gain: float                # exposure
    gamma: float               # response curve exponent multiplier
    white_balance: np.ndarray  # (3,) per-channel gains
    vignette: float            # brightness loss at the image corners

    @staticmethod
    def random(rng: np.random.Generator, like: "Lighting | None" = None) -> "Lighting":
        """A random lighting; ``like`` gives one of the same scene at another time (sun moved, new exposure)."""
        if like is None:
            azimuth = rng.uniform(0, 2 * np.pi)
            elevation = rng.uniform(np.radians(25), np.radians(65))
        else:
            azimuth = np.arctan2(like.sun_dir[1], like.sun_dir[0]) + rng.uniform(-0.7, 0.7)
            elevation = np.clip(np.arcsin(like.sun_dir[2]) + rng.uniform(-0.25, 0.25), np.radians(20), np.radians(70))
        sun_dir = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation),
                            np.sin(elevation)], dtype=F32)
        return Lighting(sun_dir=sun_dir, sun=float(rng.uniform(0.7, 1.1)), ambient=float(rng.uniform(0.3, 0.5)),
                        gain=float(rng.uniform(0.75, 1.3)), gamma=float(rng.uniform(0.85, 1.15)),
                        white_balance=rng.uniform(0.92, 1.08, 3).astype(F32), vignette=float(rng.uniform(0.0, 0.3)))

    @staticmethod
    def indoor(rng: np.random.Generator, like: "Lighting | None" = None) -> "Lighting":
        """Room light: the ceiling lamps as one steep key light plus strong ambient (light bounced off walls).

        ``like`` gives another visit under the same lamps: only the camera's auto exposure (+-10 %) and
        white balance (+-3 % per channel) change, as between two 7-Scenes or Map-free indoor recordings.
        """
        if like is not None:
            return dataclasses.replace(like, gain=like.gain * float(rng.uniform(0.9, 1.1)),
                                       white_balance=(like.white_balance * rng.uniform(0.97, 1.03, 3)).astype(F32))
        azimuth = rng.uniform(0, 2 * np.pi)
        elevation = rng.uniform(np.radians(55), np.radians(80))
        lamp_dir = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation),
                             np.sin(elevation)], dtype=F32)
        return Lighting(sun_dir=lamp_dir, sun=float(rng.uniform(0.45, 0.7)), ambient=float(rng.uniform(0.5, 0.7)),
                        gain=float(rng.uniform(0.9, 1.2)), gamma=float(rng.uniform(0.9, 1.1)),
                        white_balance=rng.uniform(0.94, 1.06, 3).astype(F32), vignette=float(rng.uniform(0.0, 0.2)))


TILE = 16  # pixels per tile side for the primary-ray culling


@dataclass
class RayBundle:
    """Primary rays in tile-major order with one bounding cone per tile (for culling primitives).

    ``d_n3`` are world directions scaled so that camera-frame z = 1; ``order_n`` maps bundle position
    to row-major pixel index.
    """

    d_n3: np.ndarray
    order_n: np.ndarray
    tile_n: np.ndarray        # tile of each ray
    axis_t3: np.ndarray       # unit cone axis per tile
    cos_half_t: np.ndarray    # cosine of the cone half-angle per tile

    @staticmethod
    def through_pixels(K_33: np.ndarray, R_c2w_33: np.ndarray, width: int, height: int) -> "RayBundle":
        d_c, order, tile_ids, axis_c, cos_half = _camera_rays(tuple(np.asarray(K_33, float).ravel()), width, height)
        return RayBundle(d_n3=(d_c @ R_c2w_33.T).astype(F32), order_n=order, tile_n=tile_ids,
                         axis_t3=axis_c @ R_c2w_33.T, cos_half_t=cos_half)


@functools.lru_cache(maxsize=8)
def _camera_rays(K_flat: tuple, width: int, height: int):
    """Camera-frame rays and tile cones of one intrinsics (all frames of a scene share them)."""
    K_33 = np.array(K_flat).reshape(3, 3)
    v, u = np.mgrid[0:height, 0:width]
    tiles_x = -(-width // TILE)
    tile = ((v // TILE) * tiles_x + u // TILE).ravel()
    order = np.argsort(tile, kind="stable")
    uv1 = np.stack([u.ravel()[order] + 0.5, v.ravel()[order] + 0.5, np.ones(u.size)], axis=1)
    d_c = uv1 @ np.linalg.inv(K_33).T
    tile = tile[order]
    unit = d_c / np.linalg.norm(d_c, axis=1, keepdims=True)
    new_tile = np.r_[True, tile[1:] != tile[:-1]]
    starts = np.flatnonzero(new_tile)
    axis = np.add.reduceat(unit, starts, axis=0)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    tile_ids = np.cumsum(new_tile) - 1
    cos_half = np.minimum.reduceat(np.einsum("ij,ij->i", unit, axis[tile_ids]), starts) - 1e-6
    return d_c, order, tile_ids, axis, np.clip(cos_half, -1, 1)


def trace_primary(world: World, o_3: np.ndarray, rays: RayBundle) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of every primary ray: ``(t_n, primitive index_n)``, ``inf`` / ``-1`` for none.

    A primitive is only intersected with the rays of tiles whose cone meets its bounding sphere.
    """
    d_n3 = rays.d_n3
    t_best = np.full(len(d_n3), np.inf, dtype=F32)
    idx_best = np.full(len(d_n3), -1, dtype=np.int32)
    tile_angle = np.arccos(rays.cos_half_t)
    for k, prim in enumerate(world.primitives):
        centre, radius = prim.bound()
        oc = np.asarray(centre, np.float64) - o_3
        dist = np.linalg.norm(oc)
        if dist <= radius:
            sel = np.arange(len(d_n3))
        else:
            sphere_angle = np.arcsin(radius / dist)
            angle = np.arccos(np.clip(rays.axis_t3 @ (oc / dist), -1, 1))
            tiles = angle <= tile_angle + sphere_angle
            if not tiles.any():
                continue
            sel = np.flatnonzero(tiles[rays.tile_n])
        t = prim.intersect(o_3.astype(F32), d_n3[sel])
        better = t < t_best[sel]
        t_best[sel[better]] = t[better]
        idx_best[sel[better]] = k
    return t_best, idx_best


def occluded(world: World, o_n3: np.ndarray, dir_3: np.ndarray) -> np.ndarray:
    """Whether each ray from ``o_n3`` towards ``dir_3`` (shared, unit) hits a primitive that casts shadows."""
    # Parallel rays: a bounding sphere is a disc in the plane perpendicular to the direction.
    helper = np.array([1.0, 0.0, 0.0]) if abs(dir_3[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(dir_3, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(dir_3, e1)
    a, b, along = o_n3 @ e1.astype(F32), o_n3 @ e2.astype(F32), o_n3 @ dir_3.astype(F32)
    blocked = np.zeros(len(o_n3), dtype=bool)
    for prim in world.primitives[world.shadowless:]:
        centre, radius = prim.bound()
        ca, cb, calong = centre @ e1, centre @ e2, centre @ dir_3
        cand = ((a - F32(ca)) ** 2 + (b - F32(cb)) ** 2 <= F32(radius * radius)) & (along <= F32(calong + radius))
        cand &= ~blocked
        sel = np.flatnonzero(cand)
        if sel.size:
            d_sel = np.broadcast_to(dir_3.astype(F32), (sel.size, 3))
            blocked[sel[np.isfinite(prim.intersect(o_n3[sel], d_sel))]] = True
    return blocked


def _sky(world: World, d_n3: np.ndarray, f_px: float) -> np.ndarray:
    d = d_n3 / np.linalg.norm(d_n3, axis=1, keepdims=True)
    up = np.clip(d[:, 2], 0, 1)
    colour = world.sky_horizon + (world.sky_zenith - world.sky_horizon) * np.sqrt(up)[:, None]
    # Clouds on a plane above the courtyard; footprint grows towards the horizon.
    scale = F32(1.0) / (up + F32(0.08))
    fp = scale * scale / F32(f_px)
    clouds = fbm(d[:, 0] * scale, d[:, 1] * scale, fp, world.sky_seed, 0.4, 5)
    cover = np.clip((clouds - F32(0.45)) * F32(2.5), 0, 1)
    return colour + (F32(0.95) - colour) * cover[:, None] * F32(0.8)


def _shade(world: World, light: Lighting, o_3, d_n3, t_n, idx_n, f_px: float, shadows: bool) -> np.ndarray:
    rgb = np.empty((len(d_n3), 3), dtype=F32)
    miss = idx_n < 0
    if miss.any():
        rgb[miss] = _sky(world, d_n3[miss], f_px)
    # Hits grouped by primitive, so that each material works on a contiguous slice.
    hit = np.flatnonzero(~miss)
    hit = hit[np.argsort(idx_n[hit], kind="stable")]
    if hit.size == 0:
        return rgb
    prim_of_hit = idx_n[hit]
    d_hit = d_n3[hit]
    t_hit = t_n[hit]
    p = o_3 + t_hit[:, None] * d_hit
    normal = np.empty_like(p)
    albedo = np.empty_like(p)
    bounds = np.searchsorted(prim_of_hit, np.arange(len(world.primitives) + 1))
    for k, prim in enumerate(world.primitives):
        lo, hi = bounds[k], bounds[k + 1]
        if lo == hi:
            continue
        n_k, uv = prim.surface(p[lo:hi])
        d_k = d_hit[lo:hi]
        cos = np.abs(np.einsum("ij,ij->i", n_k, d_k)) / np.linalg.norm(d_k, axis=1)
        # Metres per pixel on the surface: z / f across the ray, stretched by the grazing angle.
        fp = t_hit[lo:hi] / F32(f_px) / np.maximum(cos, F32(0.2))
        albedo[lo:hi] = prim.material.shade(uv[:, 0].astype(F32), uv[:, 1].astype(F32), fp.astype(F32))
        normal[lo:hi] = n_k
    facing = np.einsum("ij,ij->i", normal, d_hit) > 0
    normal[facing] *= -1
    lambert = np.clip(normal @ light.sun_dir, 0, None)
    if shadows:
        lit = np.flatnonzero(lambert > 0)
        if lit.size:
            origins = p[lit] + normal[lit] * F32(2e-3)
            lambert[lit[occluded(world, origins, light.sun_dir.astype(np.float64))]] = 0
    sky_light = F32(light.ambient) * (F32(0.65) + F32(0.35) * normal[:, 2])
    rgb[hit] = albedo * (sky_light + F32(light.sun) * lambert)[:, None]
    return rgb


def render(world: World, K_33: np.ndarray, pose_c2w_44: np.ndarray, width: int, height: int, light: Lighting,
           noise_rng: np.random.Generator, sensor_noise: float = 1.5, supersample: int = 1,
           shadows: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Render one frame: ``(rgb_hw3 uint8, depth_hw float32 metres, 0 = sky)``.

    ``pose_c2w_44`` is in the world's own frame (z up); ``K_33`` belongs to the ``width x height`` image.
    """
    R = np.asarray(pose_c2w_44[:3, :3], dtype=np.float64)
    o_3 = np.asarray(pose_c2w_44[:3, 3], dtype=np.float64)
    ss = int(supersample)
    K_ss = np.asarray(K_33, dtype=np.float64).copy()
    K_ss[:2] *= ss
    rays = RayBundle.through_pixels(K_ss, R, width * ss, height * ss)
    t, idx = trace_primary(world, o_3, rays)
    colour_n3 = np.empty((len(t), 3), dtype=F32)
    colour_n3[rays.order_n] = _shade(world, light, o_3.astype(F32), rays.d_n3, t, idx, float(K_ss[0, 0]), shadows)
    colour = colour_n3.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    if ss > 1:
        rays = RayBundle.through_pixels(np.asarray(K_33, np.float64), R, width, height)
        t, _ = trace_primary(world, o_3, rays)
    depth_n = np.empty(len(t), dtype=F32)
    depth_n[rays.order_n] = np.where(np.isfinite(t), t, 0)
    depth = depth_n.reshape(height, width)

    v, u = np.mgrid[0:height, 0:width].astype(F32)
    r2 = ((u - width / 2) ** 2 + (v - height / 2) ** 2) / F32((width / 2) ** 2 + (height / 2) ** 2)
    exposure = F32(light.gain) * (F32(1) - F32(light.vignette) * r2)
    linear = colour * light.white_balance * exposure[..., None]
    display = np.clip(linear, 0, 1) ** F32(light.gamma / 2.2) * F32(255.0)
    if sensor_noise > 0:
        display = display + noise_rng.normal(0, sensor_noise, display.shape).astype(F32)
    rgb = np.clip(np.rint(display), 0, 255).astype(np.uint8)
    return rgb, depth
