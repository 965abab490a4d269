"""Procedural indoor scenes (``synth.world: indoor``): a furnished room of 7-Scenes / Map-free-indoor size.

Floor, ceiling and four walls, a table with a few things on it in the middle (the focus the scans
circle) and furniture-like pieces against the walls (cabinets, shelves, chairs, bins). Every surface
gets its own non-repeating "marks" material, so no texture is reused within a scene. Same world frame
and primitives as the courtyard (:mod:`marepo.datasets.synth.world`); the parameters and why they
were chosen are in docs/synthetic_world.md.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from marepo.datasets.synth.textures import indoor_material, scene_palette
from marepo.datasets.synth.world import F32, Box, Cylinder, Quad, Sphere, World, vec

ROOM_HALF_X = (2.0, 2.6)     # metres: rooms of 4-5.2 m x 4.6-6 m x 2.4-2.8 m
ROOM_HALF_Y = (2.3, 3.0)
ROOM_HEIGHT = (2.4, 2.8)
WALL_DEPTH_MAX = 0.5         # furniture stands at most this far out from a wall
CAMERA_CLEARANCE = 0.3       # metres kept between the cameras' annulus and any furniture


def _shell(rng, palette, hx: float, hy: float, height: float) -> list:
    """Floor, ceiling and four walls, each its own material (quads are two-sided, orientation is free)."""
    x, y, z = vec(1, 0, 0), vec(0, 1, 0), vec(0, 0, 1)
    return [Quad(vec(0, 0, 0), x, y, hx, hy, indoor_material(rng, palette)),
            Quad(vec(0, 0, height), x, -y, hx, hy, indoor_material(rng, palette)),
            Quad(vec(0, -hy, height / 2), x, z, hx, height / 2, indoor_material(rng, palette)),
            Quad(vec(0, hy, height / 2), -x, z, hx, height / 2, indoor_material(rng, palette)),
            Quad(vec(-hx, 0, height / 2), y, z, hy, height / 2, indoor_material(rng, palette)),
            Quad(vec(hx, 0, height / 2), -y, z, hy, height / 2, indoor_material(rng, palette))]


def _table(rng, palette, centre_xy, half_x: float, half_y: float, top_z: float, yaw: float) -> list:
    """A slab on four legs (local x/y half sizes, top surface at ``top_z``)."""
    mat = partial(indoor_material, rng, palette)  # one fresh material per part
    c, s = np.cos(yaw), np.sin(yaw)
    parts = [Box(vec(centre_xy[0], centre_xy[1], top_z - 0.025), vec(half_x, half_y, 0.025), yaw, mat())]
    for sx in (-1, 1):
        for sy in (-1, 1):
            lx, ly = sx * (half_x - 0.06), sy * (half_y - 0.06)
            leg_xy = centre_xy + vec(c * lx - s * ly, s * lx + c * ly)
            parts.append(Box(vec(leg_xy[0], leg_xy[1], (top_z - 0.05) / 2), vec(0.025, 0.025, (top_z - 0.05) / 2),
                             yaw, mat()))
    return parts


def _centre_group(rng, palette) -> tuple[list, np.ndarray, float]:
    """The table in the middle with two or three things on it: ``(primitives, focus, radius in xy)``."""
    half_x, half_y = rng.uniform(0.3, 0.45), rng.uniform(0.22, 0.35)
    top_z = rng.uniform(0.45, 0.8)
    yaw = rng.uniform(0, np.pi)
    parts = _table(rng, palette, vec(0, 0), half_x, half_y, top_z, yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    for k in range(int(rng.integers(2, 4))):
        lx, ly = rng.uniform(-0.6, 0.6) * half_x, rng.uniform(-0.6, 0.6) * half_y
        xy = vec(c * lx - s * ly, s * lx + c * ly)
        size = rng.uniform(0.06, 0.14)
        kind = ("box", "cylinder", "sphere")[k % 3]
        if kind == "box":
            parts.append(Box(vec(xy[0], xy[1], top_z + size), vec(size, size * rng.uniform(0.5, 1.2), size),
                             float(rng.uniform(0, np.pi)), indoor_material(rng, palette)))
        elif kind == "cylinder":
            parts.append(Cylinder(xy, size * 0.7, top_z, size * rng.uniform(1.5, 4.0), indoor_material(rng, palette)))
        else:
            parts.append(Sphere(vec(xy[0], xy[1], top_z + size), size, indoor_material(rng, palette)))
    # The gaze passes 0.3 m above the table top: hand-held captures look across the room, not at the floor.
    return parts, vec(0, 0, top_z + 0.3), float(np.hypot(half_x, half_y))


def _piece(rng, palette, kind: str, xy, yaw: float, depth: float, width: float) -> list:
    """One piece of wall furniture with its back to the wall; ``depth`` and ``width`` are half sizes."""
    mat = partial(indoor_material, rng, palette)  # one fresh material per part
    if kind == "cabinet":
        h = rng.uniform(0.35, 0.55)
        return [Box(vec(xy[0], xy[1], h), vec(width, depth, h), yaw, mat())]
    if kind == "shelf":
        h = rng.uniform(0.7, 1.0)
        return [Box(vec(xy[0], xy[1], h), vec(width, depth, h), yaw, mat())]
    if kind == "chair":  # seat on a post, with a back: a stack of three boxes
        seat = 0.45
        back_off = vec(-np.sin(yaw), np.cos(yaw)) * (depth - 0.02)  # local +y points away from the wall
        return [Box(vec(xy[0], xy[1], seat / 2), vec(0.03, 0.03, seat / 2), yaw, mat()),
                Box(vec(xy[0], xy[1], seat + 0.025), vec(width, depth, 0.025), yaw, mat()),
                Box(vec(xy[0] - back_off[0], xy[1] - back_off[1], seat + 0.25), vec(width, 0.02, 0.22), yaw, mat())]
    radius = min(depth, width)  # a bin or a standing lamp
    return [Cylinder(np.asarray(xy, F32), radius * 0.8, 0.0, rng.uniform(0.3, 1.4), mat())]


def _wall_furniture(rng, palette, hx: float, hy: float, n: int) -> list:
    """``n`` pieces (fewer when the walls are full) against random walls, never overlapping in xy."""
    # Each wall: its centre, the unit direction along it and the inward normal.
    walls = [(vec(0, -hy), vec(1, 0), vec(0, 1), hx), (vec(0, hy), vec(-1, 0), vec(0, -1), hx),
             (vec(-hx, 0), vec(0, -1), vec(1, 0), hy), (vec(hx, 0), vec(0, 1), vec(-1, 0), hy)]
    prims: list = []
    placed: list[tuple[np.ndarray, float]] = []
    for _ in range(n):
        kind = str(rng.choice(["cabinet", "shelf", "chair", "bin"]))
        for _attempt in range(20):
            centre, along, inward, half_len = walls[int(rng.integers(0, 4))]
            depth = rng.uniform(0.15, WALL_DEPTH_MAX / 2)
            width = rng.uniform(0.15, 0.5) if kind in ("cabinet", "shelf") else rng.uniform(0.15, 0.25)
            offset = rng.uniform(-1, 1) * (half_len - width - 0.05)
            xy = centre + along * F32(offset) + inward * F32(depth + 0.02)
            bound = float(np.hypot(depth, width))
            if all(np.hypot(*(xy - p)) > bound + r for p, r in placed):
                yaw = float(np.arctan2(inward[1], inward[0]) - np.pi / 2)  # local +y = inward
                prims.extend(_piece(rng, palette, kind, xy, yaw, depth, width))
                placed.append((xy, bound))
                break
    return prims


def build_room(rng: np.random.Generator, n_objects: int) -> World:
    """A random furnished room: shell, the central table group and ``n_objects - 1`` pieces along the walls.

    Cameras move in the annulus ``free_radius`` around the table, which no furniture enters.
    """
    palette = scene_palette(rng, 24)
    hx, hy = rng.uniform(*ROOM_HALF_X), rng.uniform(*ROOM_HALF_Y)
    height = rng.uniform(*ROOM_HEIGHT)
    prims = _shell(rng, palette, hx, hy, height)
    centre, focus, centre_radius = _centre_group(rng, palette)
    prims += centre
    prims += _wall_furniture(rng, palette, hx, hy, max(0, n_objects - 1))
    free = (centre_radius + CAMERA_CLEARANCE, min(hx, hy) - WALL_DEPTH_MAX - CAMERA_CLEARANCE)
    return World(primitives=prims, focus=focus, free_radius=free, shadowless=6)
