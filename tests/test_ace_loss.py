"""ACE loss pieces, schedule and augmentation geometry (as in the upstream ACE code), without a dataset."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest
import torch

from marepo.ace.buffer import AugmentConfig, cell_mask, color_jitter, rotate_about_principal_point
from marepo.ace.mapping import MappingConfig, make_optimizer, reprojection_loss, soft_clamp
from marepo.config import ConfigError, from_dict
from marepo.device import autocast, native_bf16, pick_device, uses_grad_scaler
from marepo.geometry import invert_pose, make_K, make_pose, project_points, rotation_z_33


def test_paper_defaults_give_reference_iteration_count():
    cfg = MappingConfig()
    assert cfg.iterations_per_epoch() == 1562 and cfg.total_iterations() == 24_992


def test_soft_clamp_circle_schedule():
    cfg, T = MappingConfig(), 24_992
    got = [soft_clamp(int(f * T), T, cfg) for f in (0.0, 0.5, 0.75, 0.9, 1.0)]
    assert got == pytest.approx([51.0, 44.3, 34.07, 22.79, 1.0], abs=0.02)


def test_one_cycle_quirk_real_learning_rates():
    cfg = MappingConfig()
    opt, sched = make_optimizer([torch.nn.Parameter(torch.zeros(1))], cfg, cfg.iterations_per_epoch())
    lrs = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "scheduler.step() before optimizer.step()": no gradients here
        for _ in range(cfg.total_iterations()):
            lrs.append(opt.param_groups[0]["lr"])
            if sched.last_epoch < cfg.total_iterations() - 1:
                sched.step()
    assert lrs[0] == pytest.approx(2e-4)  # not the optimiser's 5e-4
    assert max(lrs) == pytest.approx(5e-3) and abs(int(np.argmax(lrs)) - 7_497) <= 1
    assert lrs[-1] == pytest.approx(2e-8, rel=1e-3)
    assert opt.param_groups[0]["weight_decay"] == 0.01


def _batch(points_w_n3, pose_c2w, K, uv_target_n2):
    n = len(points_w_n3)
    w2c = torch.tensor(invert_pose(pose_c2w)[:3], dtype=torch.float32).expand(n, 3, 4)
    K_t = torch.tensor(K, dtype=torch.float32).expand(n, 3, 3)
    K_inv = torch.tensor(np.linalg.inv(K), dtype=torch.float32).expand(n, 3, 3)
    return (torch.tensor(points_w_n3, dtype=torch.float32), torch.tensor(uv_target_n2, dtype=torch.float32),
            w2c, K_t, K_inv)


def test_loss_valid_term_is_dyntanh_of_l1_error():
    K = make_K(100.0, 100.0, 50.0, 40.0)
    pose = make_pose(rotation_z_33(0.3), [1.0, 2.0, 3.0])
    pts = np.array([[0.5, -0.2, 4.0], [1.0, 0.3, 6.0]]) @ pose[:3, :3].T + pose[:3, 3]
    uv, _ = project_points(pts, invert_pose(pose), K)
    target = uv + np.array([[3.0, -4.0], [0.0, 0.0]])  # L1 errors 7 and 0
    loss, valid = reprojection_loss(*_batch(pts, pose, K, target), clamp_px=10.0, cfg=MappingConfig())
    assert valid.all()
    assert float(loss) == pytest.approx(10.0 * math.tanh(0.7) / 2, rel=1e-5)


def test_loss_invalid_term_pulls_towards_10m_along_the_ray():
    K = make_K(100.0, 100.0, 50.0, 40.0)
    pose = np.eye(4)
    pts = np.array([[0.0, 0.0, -2.0], [0.0, 0.0, 2000.0]])  # behind the camera; beyond depth_max
    target = np.array([[50.0, 40.0], [60.0, 40.0]])
    loss, valid = reprojection_loss(*_batch(pts, pose, K, target), clamp_px=10.0, cfg=MappingConfig())
    assert not valid.any()
    # targets: (0, 0, 10) and (1, 0, 10) in the camera frame
    expected = (abs(0 - 0) + abs(0 - 0) + abs(10 + 2)) + (abs(1 - 0) + 0 + abs(10 - 2000))
    assert float(loss) == pytest.approx(expected / 2, rel=1e-5)


def test_in_plane_rotation_matches_pose_times_rz():
    """A bright dot in the rotated image sits where pose_c2w @ Rz(a) projects its world point."""
    K = make_K(200.0, 200.0, 80.0, 60.0)
    pose = make_pose(np.eye(3), [0.0, 0.0, 0.0])
    point = np.array([[1.2, -0.8, 5.0]])
    uv, _ = project_points(point, invert_pose(pose), K)
    image = np.zeros((120, 160), np.float32)
    u, v = uv[0]
    image[int(v - 0.5) - 1:int(v - 0.5) + 2, int(u - 0.5) - 1:int(u - 0.5) + 2] = 1.0  # 3x3 blob
    for angle_deg in (12.0, -9.0):
        a = math.radians(angle_deg)
        rotated = rotate_about_principal_point(image, K, a, cv2.BORDER_CONSTANT)
        new_pose = pose.copy()
        new_pose[:3, :3] = pose[:3, :3] @ rotation_z_33(a)
        uv_new, _ = project_points(point, invert_pose(new_pose), K)
        ys, xs = np.nonzero(rotated > 0.5)
        centre = np.array([xs.mean() + 0.5, ys.mean() + 0.5])  # index -> K's pixel-centre coordinates
        assert np.linalg.norm(centre - uv_new[0]) < 1.0
        assert np.linalg.norm(centre - uv[0]) > 5.0  # the rotation moved it


def test_mask_downsampling_and_jitter():
    mask = np.zeros((16, 24), bool)
    mask[8:, :] = True
    cells = cell_mask(mask, 2, 3)
    assert cells.tolist() == [[False] * 3, [True] * 3]
    rng = np.random.default_rng(0)
    img = rng.uniform(0.2, 0.8, (10, 10))
    out = color_jitter(img, AugmentConfig(), rng)
    assert out.min() >= 0 and out.max() <= 1 and not np.allclose(out, img)
    ratio = (out - out.mean()).std() / (img - img.mean()).std()
    assert 0.8 <= ratio <= 1.22  # contrast x brightness within (0.9..1.1)^2


def test_config_validation_and_device_helpers():
    with pytest.raises(ConfigError, match="batch_size"):
        from_dict(MappingConfig, {"batch_size": 1024, "buffer_size": 512})
    with pytest.raises(ConfigError, match="augment: scale_min"):
        from_dict(MappingConfig, {"augment": {"scale_min": 2.0, "scale_max": 1.5}})
    assert pick_device("cpu").type == "cpu"
    cpu = pick_device("cpu")
    with autocast(cpu, "auto"):
        x = torch.ones(2, 2) @ torch.ones(2, 2)
    # "auto" (the reference's fp16 AMP on a GPU) is bf16 on a CPU with native bf16, exact fp32 on others
    assert x.dtype == (torch.bfloat16 if native_bf16()["native"] else torch.float32)
    with autocast(cpu, "bf16"):
        x = torch.ones(2, 2) @ torch.ones(2, 2)
    assert x.dtype == torch.bfloat16
    with pytest.raises(ValueError, match="precision fp16: CUDA only"):
        autocast(cpu, "fp16")
    assert not uses_grad_scaler(cpu, "bf16") and not uses_grad_scaler(cpu, "auto")
