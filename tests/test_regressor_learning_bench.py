"""``benchmarks/regressor_learning.py`` at smoke scale: the held-out scene of a hand-built tiny run (random
encoder, briefly mapped head; no Ray) and synthetic training samples. Checks the curve's measurement
points, that a seed reproduces a curve exactly, the constant pose against the evaluate stage's formula,
and the row syntax."""

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from eval_helpers import SCENE, tiny_eval_run
from marepo.geometry import mean_pose_c2w
from marepo.metrics import pose_errors
from marepo.regressor.synthetic import random_correspondences
from pipelines.store.units import map_scan_index, query_scan_index

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import regressor_learning  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    cfg, scene, run_storage = tiny_eval_run(tmp_path_factory.mktemp("rlworld"), "rl",
                                            {"regressor": {"optim": {"batch_size": 4}}})
    held = regressor_learning.held_out(cfg, run_storage, SCENE)
    samples = random_correspondences(np.random.default_rng(0), 24, 6, 8)
    samples["variant"] = np.tile(np.array([-1, 0, 1], np.int16), 8)  # 8 frames x 3 stored versions
    return cfg, scene, held, samples


def test_held_out_has_head_and_true_coordinates_and_the_constant_pose(tiny):
    cfg, scene, held, _ = tiny
    query = scene.scans[query_scan_index("orig")].frames
    for source in ("head", "true"):
        sc_b3hw, K_b33, _ = held[source]
        assert sc_b3hw.shape[0] == len(query) and K_b33.shape == (len(query), 3, 3)
    assert held["true"][2] is not None and held["head"][2] is None  # depth masks cells; a head predicts all
    quality = held["head_coordinate_error"]  # a random encoder's head: far from the truth
    assert quality["cells"] == int(held["true"][2].sum()) and quality["median_m"] > 0.1
    constant = mean_pose_c2w(np.stack([f.pose_c2w_44 for f in scene.scans[map_scan_index("orig")].frames]))
    t_err, r_err = pose_errors(np.broadcast_to(constant, (len(query), 4, 4)), np.stack([f.pose_c2w_44 for f in query]))
    assert held["constant"] == pytest.approx((np.median(t_err), np.median(r_err)))


def test_curve_is_measured_at_each_mark_and_reproduced_by_its_seed(tiny):
    cfg, _, held, samples = tiny
    optim = dataclasses.replace(cfg.regressor.optim, augment=False)
    curve = regressor_learning.learning_curve(cfg, optim, samples, held, steps=9, evals=3, seed=0)
    assert [p["step"] for p in curve] == [3, 6, 9]
    assert all(np.isfinite([p["loss_t_m"], p["loss_r_rad"], *p["fit"], *p["held_head"], *p["held_true"]]).all()
               for p in curve)
    again = regressor_learning.learning_curve(cfg, optim, samples, held, steps=9, evals=3, seed=0)
    assert [p["fit"] for p in again] == [p["fit"] for p in curve]
    other = regressor_learning.learning_curve(cfg, optim, samples, held, steps=9, evals=3, seed=1)
    assert [p["fit"] for p in other] != [p["fit"] for p in curve]


def test_rows_are_names_with_optim_overrides():
    assert regressor_learning.parse_row("paper") == ("paper", [])
    assert regressor_learning.parse_row("fast:max_lr=0.004,augment=false") == (
        "fast", ["regressor.optim.max_lr=0.004", "regressor.optim.augment=false"])
    with pytest.raises(argparse.ArgumentTypeError, match="expected KEY=VALUE, got 'augment'"):
        regressor_learning.parse_row("x:augment")
