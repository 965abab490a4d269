"""Batched P3P (marepo.ace.p3p) on synthetic round trips, and RANSAC's vectorised 4-point check against
the per-sample OpenCV P3P it replaces."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from marepo.ace.p3p import bearings, p3p_w2c, quartic_roots
from marepo.ace.ransac import _checked_p3p
from marepo.geometry import make_K, quat_wxyz_to_rotmat

K = make_K(300.0, 310.0, 160.0, 120.0)


def random_samples(rng: np.random.Generator, m: int, points: int = 3):
    """``m`` samples of ``points`` world points in front of random w2c cameras, their pixels and poses."""
    X_cam = np.concatenate([rng.uniform(-4, 4, (m, points, 2)), rng.uniform(1, 10, (m, points, 1))], axis=2)
    uv = X_cam @ K.T
    uv = uv[..., :2] / uv[..., 2:]
    R_w2c = np.stack([quat_wxyz_to_rotmat(q / np.linalg.norm(q)) for q in rng.normal(size=(m, 4))])
    t_w2c = rng.uniform(-5, 5, (m, 3))
    X_world = np.einsum("mji,mkj->mki", R_w2c, X_cam - t_w2c[:, None])  # x_w = R^T (x_c - t)
    return X_world, uv, R_w2c, t_w2c


def test_quartic_roots_match_constructed_roots():
    rng = np.random.default_rng(0)
    roots = rng.normal(size=(2000, 4)) * rng.choice([0.1, 1.0, 10.0], size=(2000, 1))
    coeffs = np.stack([np.poly(r) for r in roots]) * rng.uniform(0.5, 2.0, (2000, 1))
    got = quartic_roots(coeffs)
    # Every true root is matched by a computed one (relative error), whatever the order.
    err = np.abs(got[:, :, None] - roots[:, None, :]).min(axis=1) / np.maximum(1.0, np.abs(roots))
    assert np.quantile(err, 0.99) < 1e-9 and err.max() < 1e-6


def test_true_pose_is_among_the_solutions():
    rng = np.random.default_rng(1)
    X_world, uv, R_gt, t_gt = random_samples(rng, 3000)
    f = bearings(uv.reshape(-1, 2), K).reshape(-1, 3, 3)
    R, t, valid = p3p_w2c(X_world, f)
    assert R.shape == (3000, 4, 3, 3) and t.shape == (3000, 4, 3) and valid.shape == (3000, 4)
    err = np.abs(R - R_gt[:, None]).max(axis=(2, 3)) + np.abs(t - t_gt[:, None]).max(axis=2)
    best = np.where(valid, err, np.inf).min(axis=1)
    assert np.mean(best < 1e-6) > 0.995 and best.max() < 1e-3
    # Every valid solution is a rotation that puts the three points in front of the camera.
    Rv = R[valid]
    assert np.allclose(Rv @ np.swapaxes(Rv, 1, 2), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(Rv), 1.0, atol=1e-9)
    z = np.einsum("mkij,mpj->mkpi", R, X_world)[..., 2] + t[..., 2][:, :, None]
    assert np.all(z[valid] > 0)


def test_degenerate_samples_have_no_solution_and_shapes_are_checked():
    rng = np.random.default_rng(2)
    X_world, uv, _, _ = random_samples(rng, 10)
    X_world[:, 2] = X_world[:, 0]  # a repeated point: no triangle
    f = bearings(uv.reshape(-1, 2), K).reshape(-1, 3, 3)
    assert not p3p_w2c(X_world, f)[2].any()
    with pytest.raises(ValueError, match="p3p_w2c"):
        p3p_w2c(X_world[:, :2], f[:, :2])


def _opencv_check(X_43, uv_42, threshold):
    """The per-sample check the vectorised one replaces: cv2's P3P on 4 points + all 4 within threshold."""
    ok, rvec, tvec = cv2.solvePnP(X_43, uv_42, K, None, flags=cv2.SOLVEPNP_P3P)
    if not ok:
        return False
    p = (X_43 @ cv2.Rodrigues(rvec)[0].T + tvec.reshape(1, 3)) @ K.T
    if p[:, 2].min() <= 1e-6:
        return False
    d = p[:, :2] / p[:, 2:] - uv_42
    return bool((d * d).sum(axis=1).max() < threshold * threshold)


def test_four_point_check_agrees_with_opencv_p3p():
    """On samples of a map with 40 % outliers (the RANSAC benchmark's), the vectorised P3P + check
    passes the same samples as OpenCV's P3P + check, up to a few numerically borderline ones."""
    rng = np.random.default_rng(3)
    X_world, uv, _, _ = random_samples(rng, 1500, points=4)
    bad = rng.random((1500, 4)) < 0.4
    X_world[bad] += rng.normal(0.0, 0.3, (int(bad.sum()), 3))  # junk, some of it within the threshold
    f = bearings(uv.reshape(-1, 2), K).reshape(-1, 4, 3)
    passed, R, t = _checked_p3p(X_world, f, uv, K, 10.0)
    expected = np.array([_opencv_check(X_world[i], uv[i], 10.0) for i in range(1500)])
    assert 200 < expected.sum() < 1300  # both outcomes are well represented
    assert np.mean(passed == expected) > 0.99
    # A passing pose reprojects its 4 points within the threshold.
    p = (X_world[passed] @ np.swapaxes(R[passed], 1, 2) + t[passed][:, None]) @ K.T
    assert np.all(np.linalg.norm(p[..., :2] / p[..., 2:] - uv[passed], axis=2) < 10.0)
