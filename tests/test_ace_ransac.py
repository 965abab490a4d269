"""DSAC*-style RANSAC on scene-coordinate maps built from known geometry (as in the upstream ACE code)."""

from __future__ import annotations

import numpy as np
import pytest

from marepo.ace.ransac import RansacConfig, relocalize
from marepo.geometry import cell_centres_uv, make_K, make_pose, quat_wxyz_to_rotmat, rotation_angle_deg


def synthetic_map(seed: int, h: int = 60, w: int = 80, outliers: float = 0.4):
    """SC map of a random scene seen from a random c2w pose; a fraction of cells replaced by junk."""
    rng = np.random.default_rng(seed)
    K = make_K(480.0, 480.0, w * 4.0, h * 4.0)
    q = rng.normal(size=4)
    pose_c2w = make_pose(quat_wxyz_to_rotmat(q / np.linalg.norm(q)), rng.uniform(-5, 5, 3))
    uv = cell_centres_uv(h, w).reshape(-1, 2)
    depth = rng.uniform(1.0, 12.0, h * w)
    X_c = np.concatenate([(uv - K[:2, 2]) / K[0, 0] * depth[:, None], depth[:, None]], axis=1)
    X_w = X_c @ pose_c2w[:3, :3].T + pose_c2w[:3, 3]
    bad = rng.random(h * w) < outliers
    X_w[bad] += rng.normal(0.0, 2.0, (int(bad.sum()), 3))
    return X_w.T.reshape(3, h, w), K, pose_c2w, int((~bad).sum())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_pose_with_40_percent_outliers(seed):
    sc, K, pose_gt, n_good = synthetic_map(seed)
    pose, n_inliers = relocalize(sc, K, RansacConfig(seed=seed))
    t_err_cm = 100 * np.linalg.norm(pose[:3, 3] - pose_gt[:3, 3])
    r_err_deg = rotation_angle_deg(pose[:3, :3], pose_gt[:3, :3])
    assert t_err_cm < 0.5 and r_err_deg < 0.05
    # Every clean cell is an inlier; a few junk cells may land within 10 px by chance.
    assert n_good <= n_inliers <= n_good + 0.05 * (sc.shape[1] * sc.shape[2] - n_good)


def test_deterministic_under_seed_and_any_map_size():
    sc, K, pose_gt, _ = synthetic_map(3, h=17, w=23)
    a = relocalize(sc, K, RansacConfig(seed=7))
    b = relocalize(sc, K, RansacConfig(seed=7))
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    assert np.linalg.norm(a[0][:3, 3] - pose_gt[:3, 3]) < 0.01


def test_junk_map_fails_cleanly():
    rng = np.random.default_rng(4)
    sc = rng.normal(0.0, 5.0, (3, 30, 40))
    K = make_K(300.0, 300.0, 160.0, 120.0)
    pose, n_inliers = relocalize(sc, K, RansacConfig(max_tries=200))
    # Either no hypothesis passes the 4-point check (NaN pose), or the best one explains almost nothing.
    assert np.all(np.isnan(pose)) or n_inliers < 0.05 * 30 * 40


def test_ignores_non_finite_cells_and_validates_shapes():
    sc, K, pose_gt, _ = synthetic_map(5, h=30, w=40, outliers=0.2)
    sc[:, :5] = np.nan
    pose, _ = relocalize(sc, K, RansacConfig())
    assert np.linalg.norm(pose[:3, 3] - pose_gt[:3, 3]) < 0.01
    with pytest.raises(ValueError, match="sc_3hw"):
        relocalize(sc[0], K)
    with pytest.raises(ValueError, match="K_33"):
        relocalize(sc, K[:2])
