"""A small regressor trained with the real training step on synthetic correspondences (random cameras
looking at random depths, lifted to world coordinates with marepo.geometry) learns to regress poses:
on held-out scenes its median translation error drops well below the best constant-pose guess.

Thresholds measured (200 steps, seed 0; see docs/benchmarks/regressor.md): the trained model's
translation error is about 0.27x the baseline's; its rotation error is the baseline's (an untrained
model is ~110 degrees off). An untrained model fails both bounds.
"""

import numpy as np
import torch

from marepo.geometry import rotation_angle_deg
from marepo.regressor import (MarepoRegressor, RegressorConfig, RegressorOptimConfig, build_optimizer,
                              build_scheduler, train_step)
from marepo.regressor.synthetic import random_correspondences

H, W, BATCH, STEPS = 8, 10, 16, 200
POSES = {"rot_deg": 10.0, "trans_m": 2.0, "surface": "iid"}
# Trained median error / the constant baseline's, upper bounds. Measured: translation 0.27x after 200
# steps (0.22x after 300); rotation stays at the baseline's (the model learns the mean rotation, the
# untrained one is off by ~110 degrees) -- within +-10 degrees it needs far more steps than a test has.
T_RATIO, R_RATIO = 0.45, 1.2


def median_errors(model, data):
    model.eval()
    with torch.no_grad():
        pred = model(torch.from_numpy(data["sc_b3hw"]), torch.from_numpy(data["K_b33"]),
                     torch.from_numpy(data["mask_b1hw"]), torch.zeros(len(data["K_b33"]), 3)).double().numpy()
    return errors(pred, data["pose_c2w_b44"])


def errors(pred_c2w, gt_c2w):
    t = np.linalg.norm(pred_c2w[:, :3, 3] - gt_c2w[:, :3, 3], axis=1)
    return float(np.median(t)), float(np.median(rotation_angle_deg(pred_c2w[:, :3, :3], gt_c2w[:, :3, :3])))


def test_small_regressor_learns_poses_on_held_out_scenes():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: a second thread only adds synchronisation
    try:
        _train_and_check()
    finally:
        torch.set_num_threads(threads)


def _train_and_check():
    torch.manual_seed(0)
    cfg = RegressorConfig(d_model=32, nhead=4, nlayers=3, groups=3)
    optim = RegressorOptimConfig(augment=False, max_lr=5e-3, batch_size=BATCH)
    model = MarepoRegressor(cfg)
    held_out = random_correspondences(np.random.default_rng(12345), 64, H, W, **POSES)
    gt = held_out["pose_c2w_b44"].astype(np.float64)
    # Best constant guess: the mean camera centre (0 by construction) and identity rotation (the mean one).
    base_t, base_r = errors(np.tile(np.eye(4), (len(gt), 1, 1)), gt)
    untrained_t, untrained_r = median_errors(model, held_out)
    assert untrained_t > T_RATIO * base_t and untrained_r > R_RATIO * base_r

    opt = build_optimizer(model, optim)
    sched = build_scheduler(opt, optim, STEPS)
    rng, generator = np.random.default_rng(0), torch.Generator().manual_seed(0)
    first = train_step(model, random_correspondences(rng, BATCH, H, W, **POSES), opt, sched, generator, optim)
    for _ in range(STEPS - 1):
        last = train_step(model, random_correspondences(rng, BATCH, H, W, **POSES), opt, sched, generator, optim)
    assert last["loss"] < 0.5 * first["loss"]
    t_err, r_err = median_errors(model, held_out)
    print(f"baseline {base_t:.3f} m {base_r:.2f} deg; trained {t_err:.3f} m {r_err:.2f} deg")
    assert t_err < T_RATIO * base_t, (t_err, base_t)
    assert r_err < R_RATIO * base_r, (r_err, base_r)
