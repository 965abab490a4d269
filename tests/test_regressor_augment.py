"""Online jitter: a world-frame rigid transform applied to coordinates and pose together leaves the
camera-frame geometry unchanged (the invariance the regressor is trained on)."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from marepo.geometry import invert_pose
from marepo.regressor.augment import (apply_rigid_transform, euler_zyx_extrinsic_to_matrix, jitter_batch,
                                      random_rigid_transforms)
from marepo.regressor.synthetic import random_correspondences


def camera_frame(sc_b3hw, pose_c2w_b44):
    """Camera coordinates ``[B, H, W, 3]`` of world scene coordinates (float64)."""
    w2c = invert_pose(np.asarray(pose_c2w_b44, dtype=np.float64))
    sc = np.transpose(np.asarray(sc_b3hw, dtype=np.float64), (0, 2, 3, 1))
    return np.einsum("bij,bhwj->bhwi", w2c[:, :3, :3], sc) + w2c[:, None, None, :3, 3]


def test_euler_matches_scipy_extrinsic_zyx():
    angles = np.random.default_rng(0).uniform(-np.pi, np.pi, (20, 3))
    R = euler_zyx_extrinsic_to_matrix(torch.from_numpy(angles)).numpy()
    assert np.allclose(R, Rotation.from_euler("zyx", angles).as_matrix(), atol=1e-12)


def test_random_rigid_transform_is_applied_consistently():
    data = random_correspondences(np.random.default_rng(1), 4, 6, 8, invalid_fraction=0.25)
    sc, pose, mask = (torch.from_numpy(data[k]) for k in ("sc_b3hw", "pose_c2w_b44", "mask_b1hw"))
    # A generic random rigid transform (uniform rotation), then the jitter the trainer uses.
    R = Rotation.random(4, random_state=3).as_matrix()
    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, np.random.default_rng(4).uniform(-5, 5, (4, 3))
    for sc2, pose2 in (apply_rigid_transform(torch.from_numpy(T).float(), sc, pose, mask),
                       jitter_batch(sc, pose, mask, 180.0, 1.0, torch.Generator().manual_seed(0))):
        valid = data["mask_b1hw"][:, 0]
        before, after = camera_frame(sc, pose), camera_frame(sc2, pose2)
        assert np.allclose(after[valid], before[valid], atol=2e-4)  # metres, fp32 inputs
        assert torch.all(sc2.permute(0, 2, 3, 1)[~mask[:, 0]] == 0)  # invalid cells stay 0
        assert not np.allclose(sc2.numpy(), sc.numpy(), atol=1e-2)  # the world frame really moved


def test_jitter_ranges_determinism_and_batching():
    g = torch.Generator().manual_seed(7)
    T = random_rigid_transforms(2000, 15.0, 0.5, g)
    R = T[:, :3, :3].double()
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(2000, 3, 3), atol=1e-6)
    assert T[:, :3, 3].abs().max() <= 0.5 and T[:, :3, 3].abs().max() > 0.45
    angles = Rotation.from_matrix(R.numpy()).as_euler("zyx", degrees=True)
    assert np.abs(angles).max() <= 15.0 + 1e-3 and np.abs(angles).max() > 14.0
    assert np.all(np.std(angles, axis=0) > 7.5)  # uniform on [-15, 15]: std 8.66 per angle
    assert torch.equal(T, random_rigid_transforms(2000, 15.0, 0.5, torch.Generator().manual_seed(7)))
    assert not torch.equal(T[:1000], T[1000:])  # one transform per sample


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match="T_b44 / pose_c2w_b44"):
        apply_rigid_transform(torch.eye(4).expand(3, 4, 4), torch.zeros(2, 3, 4, 4), torch.eye(4).expand(2, 4, 4))
