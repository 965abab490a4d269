"""Hand-held camera paths around the central object (world frame z up; poses c2w, OpenCV camera axes).

Courtyard (:func:`scan_poses`): scan 0 orbits the focus along an arc; scan 1 is either another arc that
overlaps it (other radius, height and direction) or a walk along a straight line past the object.
Indoor (:func:`revisit_scan_poses`): scan 1 revisits part of scan 0's arc from nearby viewpoints. Both look at (a wandering
point near) the focus, with smooth height, distance, roll and pitch variation: different paths that see
the same part of the scene, like Map-free's mapping and query scans.
"""

from __future__ import annotations

import numpy as np

from marepo.geometry import make_pose
from marepo.datasets.synth.world import World


def smooth_wobble(rng: np.random.Generator, s_n: np.ndarray, amplitude: float, cycles: float = 2.0) -> np.ndarray:
    """A smooth random function of the path parameter ``s`` in [0, 1]: three sines of random phase."""
    out = np.zeros_like(s_n)
    for k in range(3):
        freq = rng.uniform(0.5, 1.5) * cycles * (k + 1)
        out += rng.uniform(0.5, 1.0) / (k + 1) * np.sin(2 * np.pi * freq * s_n + rng.uniform(0, 2 * np.pi))
    return amplitude * out / 1.8


def look_at_c2w(centre_n3: np.ndarray, target_n3: np.ndarray, roll_n: np.ndarray) -> np.ndarray:
    """c2w poses ``(N, 4, 4)`` at ``centre`` looking at ``target`` (OpenCV axes, world z up), rolled about z_c."""
    z = target_n3 - centre_n3
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    c, s = np.cos(roll_n)[:, None], np.sin(roll_n)[:, None]
    x_r = c * x + s * y
    y_r = -s * x + c * y
    R = np.stack([x_r, y_r, z], axis=2)
    return make_pose(R, centre_n3)


def _orbit(rng, n: int, world: World, start: float, span: float, radius: float, height: float):
    s = np.linspace(0.0, 1.0, n)
    r_min, r_max = world.free_radius
    angle = start + span * s + smooth_wobble(rng, s, 0.05)
    radius_n = np.clip(radius + smooth_wobble(rng, s, 0.12 * radius), r_min, r_max)
    xy = np.stack([np.cos(angle), np.sin(angle)], axis=1) * radius_n[:, None]
    return s, xy + world.focus[:2].astype(np.float64), height


def _walk(rng, n: int, world: World, azimuth: float, radius: float):
    """A straight walk along the tangent of the circle of ``radius`` at ``azimuth``, inside the free annulus."""
    s = np.linspace(0.0, 1.0, n)
    r_max = world.free_radius[1]
    half = np.sqrt(max(r_max ** 2 - radius ** 2, 0.25)) * rng.uniform(0.6, 0.95)
    normal = np.array([np.cos(azimuth), np.sin(azimuth)])
    tangent = np.array([-normal[1], normal[0]]) * rng.choice([-1.0, 1.0])
    offset = (s * 2 - 1) * half + smooth_wobble(rng, s, 0.1)
    sway = smooth_wobble(rng, s, 0.15)
    xy = normal * radius + offset[:, None] * tangent + sway[:, None] * normal
    return s, xy + world.focus[:2].astype(np.float64)


def scan_poses(rng: np.random.Generator, world: World, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """c2w poses ``(n_frames, 4, 4)`` of the two scans of a scene (world frame z up)."""
    r_min, r_max = world.free_radius
    poses = []
    start0 = rng.uniform(0, 2 * np.pi)
    span0 = rng.uniform(np.radians(110), np.radians(200)) * rng.choice([-1.0, 1.0])
    for scan in range(2):
        if scan == 0:
            s, xy, height = _orbit(rng, n_frames, world, start0, span0, rng.uniform(r_min, r_max) * 0.95,
                                   rng.uniform(1.3, 1.8))
        elif rng.uniform() < 0.5:
            start1 = start0 + span0 * rng.uniform(0.25, 0.6)
            span1 = rng.uniform(np.radians(90), np.radians(180)) * rng.choice([-1.0, 1.0])
            s, xy, height = _orbit(rng, n_frames, world, start1, span1, rng.uniform(r_min, r_max) * 0.95,
                                   rng.uniform(1.1, 1.9))
        else:
            s, xy = _walk(rng, n_frames, world, start0 + span0 * rng.uniform(0.3, 0.7),
                          rng.uniform(r_min * 1.05, (r_min + r_max) / 2))
            height = rng.uniform(1.2, 1.8)
        poses.append(_hand_held(rng, world, s, xy, height))
    return poses[0], poses[1]


def _hand_held(rng, world: World, s: np.ndarray, xy: np.ndarray, height: float) -> np.ndarray:
    """c2w poses along the ground path ``xy``: height bob and shake, a gaze wandering near the focus, roll."""
    z = height + smooth_wobble(rng, s, 0.25) + smooth_wobble(rng, s, 0.01, cycles=20)
    centre = np.concatenate([xy, z[:, None]], axis=1)
    target = np.stack([world.focus[0] + smooth_wobble(rng, s, 0.6), world.focus[1] + smooth_wobble(rng, s, 0.6),
                       world.focus[2] * rng.uniform(0.6, 1.2) + smooth_wobble(rng, s, 0.4)], axis=1)
    roll = smooth_wobble(rng, s, np.radians(4)) + smooth_wobble(rng, s, np.radians(0.6), cycles=15)
    return look_at_c2w(centre, target, roll)


def revisit_scan_poses(rng: np.random.Generator, world: World, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Indoor scans: a mapping arc and a query that revisits part of it from nearby viewpoints.

    Scan 1 covers 40-60 % of scan 0's arc, in either direction, 0-0.2 m nearer or farther and 0-0.2 m
    higher or lower, as a 7-Scenes test sequence walks the room of its training sequences again.
    """
    r_min, r_max = world.free_radius
    start0 = rng.uniform(0, 2 * np.pi)
    span0 = rng.uniform(np.radians(150), np.radians(270)) * rng.choice([-1.0, 1.0])
    radius0, height0 = rng.uniform(r_min, r_max), rng.uniform(1.2, 1.6)
    first = rng.uniform(0.05, 0.35)
    last = first + rng.uniform(0.4, 0.6)
    if rng.uniform() < 0.5:
        first, last = last, first  # walk the revisited part the other way round
    radius1 = float(np.clip(radius0 + rng.uniform(-0.2, 0.2), r_min, r_max))
    height1 = height0 + rng.uniform(-0.2, 0.2)
    poses = []
    for start, span, radius, height in ((start0, span0, radius0, height0),
                                        (start0 + span0 * first, span0 * (last - first), radius1, height1)):
        s, xy, height = _orbit(rng, n_frames, world, start, span, radius, height)
        poses.append(_hand_held(rng, world, s, xy, height))
    return poses[0], poses[1]
