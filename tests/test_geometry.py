"""Pose conventions: round trips on random poses (kornia-style synthetic checks)."""

from __future__ import annotations

import numpy as np
import pytest

from marepo import geometry as g
from marepo.metrics import average_over_scenes, pose_errors, scene_metrics


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return g.quat_wxyz_to_rotmat(q / np.linalg.norm(q))


def test_quaternion_round_trip_and_orthonormality():
    rng = np.random.default_rng(0)
    for _ in range(200):
        R = random_rotation(rng)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        q = g.rotmat_to_quat_wxyz(R)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        assert np.allclose(g.quat_wxyz_to_rotmat(q), R, atol=1e-10)


def test_quaternion_known_case_z90():
    # 90 degrees about z: x axis -> y axis.
    q = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    assert np.allclose(g.quat_wxyz_to_rotmat(q) @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(g.rotation_z_33(np.pi / 2), g.quat_wxyz_to_rotmat(q))


def test_invert_pose_and_mapfree_w2c_record():
    rng = np.random.default_rng(1)
    pose_c2w = g.make_pose(random_rotation(rng), rng.normal(size=3) * 5)
    pose_w2c = g.invert_pose(pose_c2w)
    assert np.allclose(pose_w2c @ pose_c2w, np.eye(4), atol=1e-12)
    q, t = g.quat_t_from_pose_w2c(pose_w2c)
    assert np.allclose(g.pose_w2c_from_quat_t(q, t), pose_w2c, atol=1e-10)
    # Map-free: the camera centre is -R^T t of the w2c record.
    assert np.allclose(-g.quat_wxyz_to_rotmat(q).T @ t, pose_c2w[:3, 3])


def test_project_backproject_round_trip():
    rng = np.random.default_rng(2)
    K = g.make_K(300.0, 310.0, 160.0, 120.0)
    pose_c2w = g.make_pose(random_rotation(rng), rng.normal(size=3))
    depth = rng.uniform(1.0, 20.0, size=(24, 32))
    X_w = g.backproject_depth(depth, K, pose_c2w)
    uv, z = g.project_points(X_w.reshape(-1, 3), g.invert_pose(pose_c2w), K)
    v, u = np.mgrid[0:24, 0:32]
    assert np.allclose(uv, np.stack([u + 0.5, v + 0.5], -1).reshape(-1, 2), atol=1e-8)
    assert np.allclose(z, depth.reshape(-1))


def test_points_behind_camera_project_to_nan():
    uv, z = g.project_points(np.array([[0.0, 0.0, -1.0]]), np.eye(4), g.make_K(100, 100, 50, 50))
    assert z[0] < 0 and np.isnan(uv).all()


def test_shape_validation_message():
    with pytest.raises(ValueError, match=r"pose_44: expected shape \(\.\.\., 4, 4\)"):
        g.invert_pose(np.eye(3))


def test_cell_centres_follow_ace_convention():
    uv = g.cell_centres_uv(2, 3)
    assert uv[0, 0].tolist() == [4.0, 4.0] and uv[1, 2].tolist() == [20.0, 12.0]


def test_scene_coordinates_from_depth_of_a_rotated_rescaled_cropped_view():
    # A depth camera in front of a wall at z = 4 m (its own frame, fronto-parallel: the nearest-pixel
    # lookup is exact), one corner of the image without depth. The view: same centre, rolled 10 deg,
    # half the resolution, principal point shifted by a crop.
    rng = np.random.default_rng(0)
    pose_d = g.make_pose(random_rotation(rng), rng.uniform(-3, 3, 3))
    K_d = g.make_K(100.0, 100.0, 32.0, 24.0)
    depth = np.full((48, 64), 4.0)
    depth[:8, :8] = 0.0
    K_v = g.make_K(50.0, 50.0, 16.0 - 3.0, 12.0 + 2.0)
    pose_v = pose_d @ g.make_pose(g.rotation_z_33(np.radians(10.0)), np.zeros(3))
    sc_3hw, valid_hw = g.scene_coordinates_from_depth(depth, K_d, pose_d, K_v, pose_v, (4, 5))
    X_w = sc_3hw.reshape(3, -1).T[valid_hw.reshape(-1)]
    assert 0 < valid_hw.sum() < valid_hw.size  # the corner without depth and rays outside are invalid
    assert np.all(sc_3hw[:, ~valid_hw] == 0)
    # On the wall, and each point projects into the view at its own cell centre.
    X_d = (X_w - pose_d[:3, 3]) @ pose_d[:3, :3]
    assert np.allclose(X_d[:, 2], 4.0, atol=1e-9)
    uv, _ = g.project_points(X_w, g.invert_pose(pose_v), K_v)
    assert np.allclose(uv, g.cell_centres_uv(4, 5).reshape(-1, 2)[valid_hw.reshape(-1)], atol=1e-6)
    # Same camera: the plain back-projection of the cell centres.
    sc_same, valid_same = g.scene_coordinates_from_depth(depth, K_d, pose_d, K_d, pose_d, (6, 8))
    uv_n2 = g.cell_centres_uv(6, 8).reshape(-1, 2)
    expected = g.backproject_depth(np.full(len(uv_n2), 4.0), K_d, pose_d, uv_n2)
    assert valid_same.reshape(-1).tolist() == [not (u < 8 and v < 8) for u, v in uv_n2]
    assert np.allclose(sc_same.reshape(3, -1).T[valid_same.reshape(-1)], expected[valid_same.reshape(-1)])
    with pytest.raises(ValueError, match="centre"):
        g.scene_coordinates_from_depth(depth, K_d, pose_d, K_v, g.make_pose(pose_v[:3, :3], pose_v[:3, 3] + 0.1), (4, 5))
    with pytest.raises(ValueError, match="depth_hw"):
        g.scene_coordinates_from_depth(depth[None], K_d, pose_d, K_v, pose_v, (4, 5))


def test_pose_errors_and_aggregation():
    rng = np.random.default_rng(3)
    gt = np.stack([g.make_pose(random_rotation(rng), rng.normal(size=3)) for _ in range(5)])
    est = gt.copy()
    est[:, :3, 3] += np.array([0.03, 0.0, 0.04])  # 5 cm off
    est[0] = gt[0] @ g.make_pose(g.rotation_z_33(np.radians(10.0)), np.zeros(3))
    t_err, r_err = pose_errors(est, gt)
    assert np.allclose(t_err[1:], 0.05) and np.isclose(r_err[0], 10.0) and np.allclose(r_err[1:], 0.0, atol=1e-6)
    m = scene_metrics("s", t_err, r_err)
    assert m.pct["10cm5deg"] == 80.0 and m.pct["5cm5deg"] == 0.0  # strict thresholds: 5 cm is not < 5 cm
    other = scene_metrics("o", np.zeros(3), np.zeros(3))
    avg = average_over_scenes([m, other])
    assert avg["pct"]["10cm5deg"] == pytest.approx(90.0)  # mean over scenes, not pooled over frames
    nan_est = est.copy()
    nan_est[2] = np.nan
    t_nan, r_nan = pose_errors(nan_est, gt)
    assert np.isinf(t_nan[2]) and r_nan[2] == 180.0


def test_mean_pose_is_the_mean_centre_and_the_middle_rotation():
    base_33 = g.quat_wxyz_to_rotmat(np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2]))
    poses = np.stack([g.make_pose(base_33 @ g.rotation_z_33(a), np.array([a, 2 * a, 1.0])) for a in (-0.4, 0.0, 0.4)])
    mean_44 = g.mean_pose_c2w(poses)
    np.testing.assert_allclose(mean_44[:3, :3], base_33, atol=1e-9)  # symmetric about the base rotation
    np.testing.assert_allclose(mean_44[:3, 3], [0.0, 0.0, 1.0], atol=1e-12)
    assert np.linalg.det(mean_44[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="poses_c2w_n44"):
        g.mean_pose_c2w(np.zeros((0, 4, 4)))
