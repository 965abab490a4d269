"""Quaternion <-> matrix through scipy's ``Rotation`` keeps the project's (w, x, y, z) order, its ``w >= 0``
sign and the numbers of the explicit formulas it replaced (written out here as the oracle)."""

from __future__ import annotations

import numpy as np

from marepo import geometry as g


def oracle_rotmat(q_n4: np.ndarray) -> np.ndarray:
    """The textbook matrix of unit quaternions (w, x, y, z)."""
    w, x, y, z = (q_n4 / np.linalg.norm(q_n4, axis=-1, keepdims=True)).T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1).reshape(-1, 3, 3)


def oracle_quat(R_33: np.ndarray) -> np.ndarray:
    """Shepperd's method for one matrix, w >= 0."""
    m = R_33
    tr = np.trace(m)
    k = int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]]))
    if k == 0:
        q = [1 + tr, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]
    elif k == 1:
        q = [m[2, 1] - m[1, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2], m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]]
    elif k == 2:
        q = [m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 + m[1, 1] - m[0, 0] - m[2, 2], m[1, 2] + m[2, 1]]
    else:
        q = [m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1 + m[2, 2] - m[0, 0] - m[1, 1]]
    q = np.asarray(q) / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def test_quaternion_to_matrix_agrees_with_the_formula_and_batches():
    q_n4 = np.random.default_rng(0).normal(size=(2000, 4))  # not unit: both normalise
    R = g.quat_wxyz_to_rotmat(q_n4)
    assert R.shape == (2000, 3, 3)
    assert np.abs(R - oracle_rotmat(q_n4)).max() < 1e-12
    assert g.quat_wxyz_to_rotmat(q_n4.reshape(20, 100, 4)).shape == (20, 100, 3, 3)
    assert np.array_equal(g.quat_wxyz_to_rotmat(q_n4[7]), R[7])


def test_matrix_to_quaternion_agrees_with_shepperd_also_slightly_off_orthonormal():
    rng = np.random.default_rng(1)
    R = g.quat_wxyz_to_rotmat(rng.normal(size=(2000, 4)))
    # float32 network outputs are orthonormal only to ~1e-7: taken as they are, not re-orthonormalised.
    off = R.astype(np.float32).astype(np.float64) + rng.normal(0, 3e-7, R.shape)
    special = np.stack([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])])
    for mats in (R, off, special):
        q = g.rotmat_to_quat_wxyz(mats)
        assert np.abs(q - np.stack([oracle_quat(m) for m in mats])).max() < 1e-12
        assert (q[:, 0] >= 0).all()


def test_round_trips_and_sign_convention():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(500, 4))
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    back = g.rotmat_to_quat_wxyz(g.quat_wxyz_to_rotmat(q))
    assert np.abs(back - np.where(q[:, :1] >= 0, q, -q)).max() < 1e-12  # q and -q: one rotation, w >= 0 kept
    R = g.quat_wxyz_to_rotmat(q)
    assert np.abs(g.quat_wxyz_to_rotmat(g.rotmat_to_quat_wxyz(R)) - R).max() < 1e-12
    # 90 degrees about z, w first.
    assert np.allclose(g.rotmat_to_quat_wxyz(g.rotation_z_33(np.pi / 2)), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)],
                       atol=1e-15)
