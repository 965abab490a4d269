"""Procedural courtyard scenes: a textured ground, facade segments around it, objects in the middle.

World frame used while building (z up, metres, origin at the courtyard centre). Every primitive has
``intersect(o_n3, d_n3) -> t_n`` (ray parameter of the first hit in front of the origin, ``inf`` for
none; directions need not be unit length, so ``t`` is in units of ``|d|``) and
``surface(p_n3) -> (normal_n3, uv_n2)`` at hit points. ``o`` broadcasts: one camera centre for
primary rays, one origin per ray for shadow rays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from marepo.datasets.synth.textures import (KINDS_GROUND, KINDS_OBJECT, KINDS_WALL, Material, random_material,
                                            scene_palette)

F32 = np.float32
INF = F32(np.inf)


def _safe(d: np.ndarray) -> np.ndarray:
    return np.where(np.abs(d) < 1e-12, F32(1e-12), d)


@dataclass
class Quad:
    """Vertical or horizontal rectangle: centre, two unit axes, half sizes."""

    centre: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    half_u: float
    half_v: float
    material: Material

    def __post_init__(self):
        self.normal = np.cross(self.axis_u, self.axis_v).astype(F32)

    def intersect(self, o_n3, d_n3):
        denom = _safe(d_n3 @ self.normal)
        t = ((self.centre - o_n3) @ self.normal) / denom
        p = o_n3 + t[:, None] * d_n3 - self.centre
        pu, pv = p @ self.axis_u, p @ self.axis_v
        ok = (t > 1e-4) & (np.abs(pu) <= self.half_u) & (np.abs(pv) <= self.half_v)
        return np.where(ok, t, INF)

    def surface(self, p_n3):
        rel = p_n3 - self.centre
        uv = np.stack([rel @ self.axis_u, rel @ self.axis_v], axis=1)
        return np.broadcast_to(self.normal, p_n3.shape), uv

    def bound(self):
        return self.centre, float(np.hypot(self.half_u, self.half_v))


@dataclass
class Box:
    """Box rotated by ``yaw`` about z."""

    centre: np.ndarray
    half: np.ndarray
    yaw: float
    material: Material

    def __post_init__(self):
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        self.R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=F32)  # local -> world

    def intersect(self, o_n3, d_n3):
        o_l = (o_n3 - self.centre) @ self.R
        d_l = _safe(d_n3 @ self.R)
        t1 = (-self.half - o_l) / d_l
        t2 = (self.half - o_l) / d_l
        t_near = np.minimum(t1, t2).max(axis=1)
        t_far = np.maximum(t1, t2).min(axis=1)
        ok = (t_far >= t_near) & (t_near > 1e-4)
        return np.where(ok, t_near, INF)

    def surface(self, p_n3):
        p_l = (p_n3 - self.centre) @ self.R
        rel = np.abs(p_l) / self.half
        axis = rel.argmax(axis=1)
        n_l = np.zeros_like(p_l)
        rows = np.arange(len(p_l))
        n_l[rows, axis] = np.sign(p_l[rows, axis])
        # Surface coordinates: the two other local axes, shifted per face so faces don't repeat.
        u = np.where(axis == 0, p_l[:, 1], p_l[:, 0]) + F32(7.0) * axis + F32(3.0) * (n_l[rows, axis] > 0)
        v = np.where(axis == 2, p_l[:, 1], p_l[:, 2])
        return n_l @ self.R.T, np.stack([u, v], axis=1)

    def bound(self):
        return self.centre, float(np.linalg.norm(self.half))


@dataclass
class Cylinder:
    """Vertical cylinder standing on z = base with a top cap."""

    centre_xy: np.ndarray
    radius: float
    base: float
    height: float
    material: Material

    def intersect(self, o_n3, d_n3):
        ox = o_n3[..., 0] - self.centre_xy[0]
        oy = o_n3[..., 1] - self.centre_xy[1]
        dx, dy, dz = d_n3[:, 0], d_n3[:, 1], d_n3[:, 2]
        a = _safe(dx * dx + dy * dy)
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - F32(self.radius ** 2)
        disc = b * b - a * c
        root = np.sqrt(np.maximum(disc, 0))
        t_side = (-b - root) / a
        z = o_n3[..., 2] + t_side * dz
        side_ok = (disc >= 0) & (t_side > 1e-4) & (z >= self.base) & (z <= self.base + self.height)
        top = self.base + self.height
        t_cap = (top - o_n3[..., 2]) / _safe(dz)
        cx = ox + t_cap * dx
        cy = oy + t_cap * dy
        cap_ok = (t_cap > 1e-4) & (cx * cx + cy * cy <= F32(self.radius ** 2))
        return np.minimum(np.where(side_ok, t_side, INF), np.where(cap_ok, t_cap, INF))

    def surface(self, p_n3):
        x = p_n3[:, 0] - self.centre_xy[0]
        y = p_n3[:, 1] - self.centre_xy[1]
        on_cap = p_n3[:, 2] >= self.base + self.height - 1e-3
        r = np.maximum(np.hypot(x, y), F32(1e-6))
        normal = np.where(on_cap[:, None], np.array([0, 0, 1], dtype=F32),
                          np.stack([x / r, y / r, np.zeros_like(x)], axis=1))
        u = np.where(on_cap, x + F32(11.0), np.arctan2(y, x) * F32(self.radius))
        v = np.where(on_cap, y, p_n3[:, 2])
        return normal.astype(F32), np.stack([u, v], axis=1)

    def bound(self):
        centre = np.array([*self.centre_xy, self.base + self.height / 2], dtype=F32)
        return centre, float(np.hypot(self.radius, self.height / 2))


@dataclass
class Sphere:
    centre: np.ndarray
    radius: float
    material: Material

    def intersect(self, o_n3, d_n3):
        oc = o_n3 - self.centre
        a = np.einsum("ij,ij->i", d_n3, d_n3)
        b = (oc * d_n3).sum(axis=-1)
        c = (oc * oc).sum(axis=-1) - F32(self.radius ** 2)
        disc = b * b - a * c
        t = (-b - np.sqrt(np.maximum(disc, 0))) / a
        return np.where((disc >= 0) & (t > 1e-4), t, INF)

    def surface(self, p_n3):
        rel = p_n3 - self.centre
        normal = rel / F32(self.radius)
        lon = np.arctan2(rel[:, 1], rel[:, 0]) * F32(self.radius)
        return normal, np.stack([lon, rel[:, 2]], axis=1)

    def bound(self):
        return self.centre, self.radius


@dataclass
class World:
    """Everything needed to render one scene."""

    primitives: list                       # the first `shadowless` ones cast no shadows (ground; a room's shell)
    focus: np.ndarray                      # the central object's centre (trajectories look here)
    free_radius: tuple[float, float]       # annulus (min, max) kept free of objects for the cameras
    sky_horizon: np.ndarray = field(default_factory=lambda: np.array([0.75, 0.82, 0.9], dtype=F32))
    sky_zenith: np.ndarray = field(default_factory=lambda: np.array([0.25, 0.4, 0.75], dtype=F32))
    sky_seed: int = 0
    shadowless: int = 1                    # the ground plane: the sun is above it


def vec(*xs) -> np.ndarray:
    """A float32 vector (the primitives' dtype) from its components: a 3-D point or direction, or an
    x/y position on the floor."""
    return np.array(xs, dtype=F32)


def _facades(rng, palette, extent_m: float) -> list:
    """Walls around a rectangle of half sizes ~extent, split into segments of different height and material."""
    hx = extent_m * rng.uniform(0.9, 1.15)
    hy = extent_m * rng.uniform(0.9, 1.15)
    z_axis = vec(0, 0, 1)
    out = []
    # (centre of the side, direction along it, inward-facing normal follows from cross(axis_u, z)).
    sides = [(vec(0, -hy, 0), vec(1, 0, 0), 2 * hx), (vec(hx, 0, 0), vec(0, 1, 0), 2 * hy),
             (vec(0, hy, 0), vec(-1, 0, 0), 2 * hx), (vec(-hx, 0, 0), vec(0, -1, 0), 2 * hy)]
    for centre, along, length in sides:
        n_seg = int(rng.integers(1, 4))
        cuts = np.sort(rng.uniform(0.2, 0.8, n_seg - 1)) if n_seg > 1 else np.array([])
        edges = np.concatenate([[0.0], cuts, [1.0]]) * length - length / 2
        inward = -np.cross(along, z_axis)
        for a, b in zip(edges[:-1], edges[1:]):
            height = rng.uniform(2.5, 7.0)
            setback = rng.uniform(-0.06, 0.06) * extent_m
            seg_centre = centre + along * F32((a + b) / 2) + z_axis * F32(height / 2) - inward * F32(setback)
            # axis_u x axis_v must point into the courtyard: along x z = -inward, so flip "along".
            out.append(Quad(seg_centre.astype(F32), (-along).astype(F32), z_axis, float((b - a) / 2),
                            float(height / 2), random_material(rng, palette, KINDS_WALL)))
    return out


def _object(rng, palette, centre_xy: np.ndarray, max_radius: float, on_top_of: float = 0.0):
    kind = rng.choice(["box", "box", "cylinder", "sphere"])
    material = random_material(rng, palette, KINDS_OBJECT)
    if kind == "box":
        half = vec(*rng.uniform(0.25, 1.0, 3) * max_radius)
        half[2] = rng.uniform(0.2, 1.1) * max_radius
        return Box(vec(centre_xy[0], centre_xy[1], on_top_of + half[2]), half, float(rng.uniform(0, np.pi)), material)
    if kind == "cylinder":
        radius = float(rng.uniform(0.25, 0.7) * max_radius)
        return Cylinder(centre_xy.astype(F32), radius, on_top_of, float(rng.uniform(0.5, 2.2) * max_radius), material)
    radius = float(rng.uniform(0.35, 0.8) * max_radius)
    sunk = rng.uniform(0.0, 0.3) * radius
    return Sphere(vec(centre_xy[0], centre_xy[1], on_top_of + radius - sunk), radius, material)


def build_world(rng: np.random.Generator, extent_m: float, n_objects: int) -> World:
    """A random courtyard: ground, facades, a central cluster and objects along the walls.

    Cameras move in the annulus ``free_radius`` (0.42..0.65 of the extent), which no object enters.
    """
    palette = scene_palette(rng)
    prims: list = []
    ground_half = 3.0 * extent_m
    prims.append(Quad(vec(0, 0, 0), vec(1, 0, 0), vec(0, 1, 0), ground_half, ground_half,
                      random_material(rng, palette, KINDS_GROUND)))
    prims.extend(_facades(rng, palette, extent_m))

    cluster_r = 0.3 * extent_m
    n_centre = max(1, min(n_objects, int(round(n_objects * 0.45))))
    main = _object(rng, palette, vec(0, 0), 0.15 * extent_m)
    prims.append(main)
    focus = main.bound()[0].copy()
    placed = [(np.zeros(2, dtype=F32), main.bound()[1])]
    for _ in range(n_centre - 1):
        for _attempt in range(20):
            r = rng.uniform(0.3, 1.0) * cluster_r
            a = rng.uniform(0, 2 * np.pi)
            xy = vec(r * np.cos(a), r * np.sin(a))
            size = rng.uniform(0.04, 0.1) * extent_m
            inside = np.hypot(*xy) + size * 1.4 <= cluster_r
            if inside and all(np.hypot(*(xy - p)) > s * 0.8 + size for p, s in placed[1:]):
                obj = _object(rng, palette, xy, size)
                prims.append(obj)
                placed.append((xy, obj.bound()[1]))
                break
    for _ in range(n_objects - n_centre):
        r = rng.uniform(0.82, 0.92) * extent_m
        a = rng.uniform(0, 2 * np.pi)
        prims.append(_object(rng, palette, vec(r * np.cos(a), r * np.sin(a)), rng.uniform(0.04, 0.07) * extent_m))
    sky = scene_palette(rng, 2)
    return World(primitives=prims, focus=focus.astype(F32), free_radius=(0.42 * extent_m, 0.65 * extent_m),
                 sky_horizon=np.clip(vec(0.7, 0.78, 0.88) * 0.8 + sky[0] * 0.2, 0, 1),
                 sky_zenith=np.clip(vec(0.2, 0.35, 0.7) * 0.85 + sky[1] * 0.15, 0, 1),
                 sky_seed=int(rng.integers(1, 2**31 - 1)))
