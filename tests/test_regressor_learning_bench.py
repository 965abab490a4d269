"""``benchmarks/regressor_learning.py`` at smoke scale: the held-out scene of a hand-built tiny run (random
encoder, briefly mapped head; no Ray) and synthetic training samples. Checks the curve's measurement
points, that a seed reproduces a curve exactly, that a row stopped or killed and resumed from its
checkpoint gives the uninterrupted row's result and one of other arguments is refused, the first steps
below the targets, the CSV and plot, the constant pose against the evaluate stage's formula, and the row
syntax."""

import argparse
import dataclasses
import functools
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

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
    curve = regressor_learning.learning_curve(cfg, optim, samples, held, steps=9, evals=3, seed=0)["curve"]
    assert [p["step"] for p in curve] == [3, 6, 9]
    assert all(np.isfinite([p["loss_t_m"], p["loss_r_rad"], *p["fit"], *p["held_head"], *p["held_true"]]).all()
               for p in curve)
    for p in curve:  # the held-out error against the constant pose's
        assert p["held_head_over_constant"] == pytest.approx(np.divide(p["held_head"], held["constant"]))
    again = regressor_learning.learning_curve(cfg, optim, samples, held, steps=9, evals=3, seed=0)["curve"]
    assert [p["fit"] for p in again] == [p["fit"] for p in curve]
    other = regressor_learning.learning_curve(cfg, optim, samples, held, steps=9, evals=3, seed=1)["curve"]
    assert [p["fit"] for p in other] != [p["fit"] for p in curve]


def without_seconds(result: dict) -> str:
    """The result as its JSON, the wall-clock seconds left out (the one thing a resumed run changes)."""
    curve = [{k: v for k, v in p.items() if k != "seconds"} for p in result["curve"]]
    return json.dumps({**result, "curve": curve})


def test_an_interrupted_and_resumed_row_gives_the_straight_runs_result(tiny, tmp_path, monkeypatch):
    cfg, _, held, samples = tiny  # with the paper's jitter: its generator's state is part of the checkpoint
    arguments = {"seed": 0, "steps": 8}
    run = functools.partial(regressor_learning.learning_curve, cfg, cfg.regressor.optim, samples, held, 8, 4, 0, "row")
    straight = run(regressor_learning.Checkpointing(tmp_path / "straight", 3, arguments))
    # Stopped by its session budget after 4 steps (checkpointed there), then continued.
    session = regressor_learning.Checkpointing(tmp_path / "session", 3, arguments, session_steps=4)
    assert run(session) is None
    assert torch.load(session.path("row"), weights_only=True)["step"] == 4
    session.session_steps = 0
    assert without_seconds(run(session)) == without_seconds(straight)
    # Killed at step 6: the rerun continues from the checkpoint of step 3 and redoes steps 4-6.
    real_step, calls = regressor_learning.train_step, []

    def dies_at_the_sixth_step(*a, **k):
        calls.append(1)
        if len(calls) == 6:
            raise KeyboardInterrupt
        return real_step(*a, **k)

    monkeypatch.setattr(regressor_learning, "train_step", dies_at_the_sixth_step)
    killed = regressor_learning.Checkpointing(tmp_path / "killed", 3, arguments)
    with pytest.raises(KeyboardInterrupt):
        run(killed)
    assert torch.load(killed.path("row"), weights_only=True)["step"] == 3
    monkeypatch.setattr(regressor_learning, "train_step", real_step)
    assert without_seconds(run(killed)) == without_seconds(straight)
    assert without_seconds(run(killed)) == without_seconds(straight)  # a finished row is read back
    first = straight["first_below"]
    assert set(first) == {"train_loss", "held_head", "held_true"}
    assert all(set(v) == {"translation_m", "rotation_rad"} for v in first.values())
    # Other arguments are refused, naming them.
    with pytest.raises(SystemExit, match=r"killed/row.pt: a checkpoint of this row made with other arguments "
                                         r"\(they differ in seed\)"):
        run(regressor_learning.Checkpointing(tmp_path / "killed", 3, {"seed": 1, "steps": 8}))


def test_first_steps_below_the_targets():
    first: dict = {}
    for step, (t_m, r_rad) in enumerate([(0.5, 0.3), (0.29, 0.25), (0.4, 0.19), (0.1, 0.1)], start=1):
        regressor_learning._record_first_below(first, "train_loss", step, t_m, r_rad)
    assert first == {"train_loss": {"translation_m": 2, "rotation_rad": 3}}


def test_csv_and_plot_of_a_report(tiny):
    cfg, _, held, samples = tiny
    optim = dataclasses.replace(cfg.regressor.optim, augment=False)
    rows = {name: regressor_learning.learning_curve(cfg, optim, samples, held, steps=4, evals=2, seed=seed)
            for name, seed in (("a", 0), ("b, other", 1))}
    report = {"scene": SCENE, "train_coordinates": "head", "rows": rows}
    lines = regressor_learning.curves_csv(report).splitlines()
    assert lines[0].split(",") == list(regressor_learning.CSV_COLUMNS) and len(lines) == 5
    assert lines[3].startswith('"b, other",2,')
    assert float(lines[1].split(",")[6]) == pytest.approx(rows["a"]["curve"][0]["held_head"][0], rel=1e-5)
    assert regressor_learning.curves_png(report)[:4] == b"\x89PNG"
    both = regressor_learning.combine_reports([report, {**report, "train_coordinates": "depth"}])
    assert list(both["rows"]) == ["head: a", "head: b, other", "depth: a", "depth: b, other"]
    assert both["train_coordinates"] == "head + depth"
    with pytest.raises(SystemExit, match="different held-out scenes"):
        regressor_learning.combine_reports([report, {**report, "scene": "s00009"}])


def test_rows_are_names_with_optim_overrides():
    assert regressor_learning.parse_row("paper") == ("paper", [])
    assert regressor_learning.parse_row("fast:max_lr=0.004,augment=false") == (
        "fast", ["regressor.optim.max_lr=0.004", "regressor.optim.augment=false"])
    with pytest.raises(argparse.ArgumentTypeError, match="expected KEY=VALUE, got 'augment'"):
        regressor_learning.parse_row("x:augment")
