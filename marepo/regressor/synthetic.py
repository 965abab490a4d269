"""Synthetic training samples for the regressor: random cameras looking at random depth, lifted to world
coordinates with :mod:`marepo.geometry`. Same fields as a correspondence shard batch
(``pipelines.store.shards.decode_batch``), already mean-subtracted. Used by tests, benchmarks and sizing
experiments; the real samples come from ACE heads (``generate`` stage).
"""

from __future__ import annotations

import numpy as np
import torch

from marepo.geometry import ACE_SUBSAMPLE, backproject_depth, cell_centres_uv, make_K, make_pose
from marepo.regressor.augment import euler_zyx_extrinsic_to_matrix


def random_correspondences(rng: np.random.Generator, batch: int, h: int, w: int, rot_deg: float = 30.0,
                           trans_m: float = 1.0, depth_m: tuple[float, float] = (1.0, 6.0),
                           invalid_fraction: float = 0.1, surface: str = "plane") -> dict[str, np.ndarray]:
    """``batch`` samples of an ``h x w`` map: c2w poses with Euler angles ``U[+-rot_deg]`` and centres
    ``U[+-trans_m]^3``, a random focal length, and a random ``invalid_fraction`` of cells masked
    (coordinates 0) as the generation stage does.

    ``surface``: ``"plane"`` = a plane at a distance ``U[depth_m]`` tilted up to 40 degrees, with 5 %
    depth noise per cell (piecewise-smooth like real scenes); ``"iid"`` = independent depths ``U[depth_m]``.
    """
    if surface not in ("plane", "iid"):
        raise ValueError(f"surface: expected 'plane' or 'iid', got {surface!r}")
    angles = rng.uniform(-1, 1, (batch, 3)) * np.radians(rot_deg)
    R = euler_zyx_extrinsic_to_matrix(torch.from_numpy(angles)).numpy()
    pose = make_pose(R, rng.uniform(-trans_m, trans_m, (batch, 3)))
    width_px, height_px = w * ACE_SUBSAMPLE, h * ACE_SUBSAMPLE
    uv = cell_centres_uv(h, w)
    sc = np.empty((batch, h, w, 3))
    K = np.empty((batch, 3, 3))
    for b in range(batch):
        f = rng.uniform(0.8, 1.2) * max(width_px, height_px)
        K[b] = make_K(f, f, width_px / 2, height_px / 2)
        depth = _plane_depth(rng, K[b], uv, depth_m) if surface == "plane" else rng.uniform(*depth_m, (h, w))
        sc[b] = backproject_depth(depth, K[b], pose[b], uv_n2=uv)
    mask = rng.random((batch, 1, h, w)) >= invalid_fraction
    sc_b3hw = np.transpose(sc, (0, 3, 1, 2)) * mask
    return {"sc_b3hw": sc_b3hw.astype(np.float32), "mask_b1hw": mask, "K_b33": K.astype(np.float32),
            "pose_c2w_b44": pose.astype(np.float32)}


def _plane_depth(rng: np.random.Generator, K_33: np.ndarray, uv_hw2: np.ndarray,
                 depth_m: tuple[float, float]) -> np.ndarray:
    """z-depth of a random tilted plane seen through the cells (camera frame), with 5 % noise."""
    tilt = np.radians(40.0) * np.sqrt(rng.uniform())
    azimuth = rng.uniform(0, 2 * np.pi)
    normal = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    distance = rng.uniform(*depth_m)  # along the optical axis
    rays = np.concatenate([uv_hw2, np.ones(uv_hw2.shape[:-1] + (1,))], axis=-1) @ np.linalg.inv(K_33).T
    z = distance * normal[2] / np.maximum(rays @ normal, 0.2)  # rays with z = 1: depth = z-depth
    return np.clip(z, depth_m[0] / 2, depth_m[1] * 2) * rng.uniform(0.95, 1.05, z.shape)
