"""Losses, optimiser and schedule, and the training step."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from marepo.regressor import (MarepoRegressor, RegressorConfig, RegressorOptimConfig, build_optimizer,
                              build_scheduler, for_finetuning, train_step)
from marepo.regressor.loss import coarse_to_fine_loss, geodesic_angle_rad, pose_loss
from marepo.regressor.synthetic import random_correspondences


def pose(rotvec, t):
    out = torch.eye(4).repeat(len(t), 1, 1)
    out[:, :3, :3] = torch.from_numpy(Rotation.from_rotvec(rotvec).as_matrix()).float()
    out[:, :3, 3] = torch.tensor(t)
    return out


def test_reference_loss_is_l1_translation_plus_geodesic_radians():
    gt = pose(np.zeros((2, 3)), [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    pred = pose(np.array([[0.0, 0.0, math.radians(30)], [math.radians(90), 0.0, 0.0]]),
                [[0.3, 0.0, 0.0], [1.0, 1.0, 1.6]])
    t_term, r_term = pose_loss(pred, gt)
    assert t_term.item() == pytest.approx((0.3 + 0.6) / 6, rel=1e-5)
    assert r_term.item() == pytest.approx((math.radians(30) + math.radians(90)) / 2, rel=1e-5)
    # The clip at 0.99999 bounds the angle away from 0 (finite gradient at identity).
    same = geodesic_angle_rad(torch.eye(3)[None].requires_grad_(), torch.eye(3)[None])
    assert same.item() == pytest.approx(math.acos(0.99999), rel=1e-3)
    same.sum().backward()
    t_p, r_p = pose_loss(pred, gt, "paper")
    assert t_p == t_term and r_p.item() == pytest.approx((pred[:, :3, :3] - gt[:, :3, :3]).abs().mean().item())
    terms = coarse_to_fine_loss([pred, gt, pred], gt)
    assert terms["loss"].item() == pytest.approx(2 * (t_term + r_term).item() + same.item(), rel=1e-5)
    assert set(terms) == {"loss", "t_0", "r_0", "t_1", "r_1", "t_2", "r_2"}


def test_one_cycle_as_the_reference_runs_it_and_constant_finetuning():
    model = torch.nn.Linear(2, 2)
    cfg = RegressorOptimConfig()
    opt = build_optimizer(model, cfg)
    assert opt.defaults["weight_decay"] == 0.01 and isinstance(opt, torch.optim.AdamW)
    sched = build_scheduler(opt, cfg, total_steps=100)
    lrs = []
    for _ in range(100):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(8e-5) and max(lrs) == pytest.approx(2e-3)
    assert int(np.argmax(lrs)) in (29, 30) and lrs[-1] == pytest.approx(8e-9, rel=1e-3)
    ft = for_finetuning(cfg)
    assert (ft.lr_schedule, ft.constant_lr, ft.epochs, ft.batch_size) == ("constant", 1e-5, 2, 8)
    opt = build_optimizer(model, ft)
    sched = build_scheduler(opt, ft, total_steps=10)
    for _ in range(20):
        assert opt.param_groups[0]["lr"] == 1e-5
        opt.step()
        sched.step()


def test_train_step_is_deterministic_and_updates_the_model():
    cfg = RegressorConfig(d_model=32, nhead=4, nlayers=3, groups=3)
    batch = random_correspondences(np.random.default_rng(0), 4, 6, 8)
    results = []
    for _ in range(2):
        torch.manual_seed(0)
        model = MarepoRegressor(cfg)
        before = {k: v.clone() for k, v in model.state_dict().items()}
        opt = build_optimizer(model, cfg.optim)
        sched = build_scheduler(opt, cfg.optim, 10)
        out = train_step(model, batch, opt, sched, torch.Generator().manual_seed(5), cfg.optim)
        results.append((out, model.state_dict()))
    (out, state), (out2, state2) = results
    assert set(out) == {"loss", "t_0", "r_0", "t_1", "r_1", "t_2", "r_2", "lr"} and out["lr"] == pytest.approx(8e-5)
    assert out == out2 and all(torch.equal(state[k], state2[k]) for k in state)
    assert not torch.equal(state["fc_t.weight"], before["fc_t.weight"])
    assert torch.equal(state["transformer_pose_mean"], before["transformer_pose_mean"])
    with pytest.raises(KeyError, match="missing \\['K_b33'\\]"):
        train_step(model, {k: v for k, v in batch.items() if k != "K_b33"}, opt, sched, torch.Generator(), cfg.optim)
