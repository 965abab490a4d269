"""Checkpoint selection (``train.select``) without Ray: what the training loop validates and reports, how
the driver picks among stored checkpoints, the default, and what the evaluation report says. The same
through real Ray Train checkpointing is in tests/test_train_ray.py."""

import copy
import hashlib
import io
import json
import math

import pytest
import torch

from marepo.config import ConfigError, from_dict
from marepo.regressor import MarepoRegressor, RegressorConfig
from marepo.regressor.checkpoint import save_marepo_regressor
from orchestration.train_runner import checkpoint_dir_name, selected_checkpoint
from pipelines.config import PipelineConfig, load_config
from pipelines.stages import evaluate, train_data
from pipelines.stages.train import SCORE, TrainConfig, WorkerEnv, parameter_digest, train_worker
from pipelines.store.storage import Storage
from tests.train_helpers import write_dataset

SCENES = ["s00000", "s00001", "s00002"]
REGRESSOR = {"d_model": 16, "nhead": 2, "nlayers": 3, "groups": 3, "optim": {"epochs": 3, "batch_size": 8}}


def _train(tmp_path, **train):
    """A 3-epoch single-process training on 2 tiny scenes, validated on a third; the reports it made
    (metrics, state) and the weights it started from."""
    storage = Storage.from_uri(str(tmp_path))
    index = train_data.index_from_manifest(write_dataset(storage, SCENES, 12, 1, seed=3))
    reg_cfg = from_dict(RegressorConfig, REGRESSOR)
    train_cfg = from_dict(TrainConfig, {"val_scenes": ["s00002"], "val_every_epochs": 5, "shuffle_window": 16,
                                        **train})
    torch.manual_seed(7)
    init = MarepoRegressor(reg_cfg).state_dict()
    reports, logged = [], []
    # A copy of each state as reported (its tensors are the live model's; Ray's report saves them at once).
    env = WorkerEnv(report=lambda metrics, state: reports.append((metrics, copy.deepcopy(state))),
                    log_metrics=lambda metrics, step: logged.append((step, dict(metrics))))
    train_worker(reg_cfg, train_cfg, storage, index, env, init_weights=init)
    return reports, logged, init, reg_cfg


def _digest(state_dict, reg_cfg) -> str:
    model = MarepoRegressor(reg_cfg)
    model.load_state_dict(state_dict)
    return parameter_digest(model)


def test_best_val_checkpoints_the_validated_start_as_step_0_and_scores_every_checkpoint(tmp_path):
    reports, logged, init, reg_cfg = _train(tmp_path, select="best_val")
    checkpoints = [(m, s) for m, s in reports if s is not None]
    # The start first: step 0, its validation score, the init's weights exactly.
    first_metrics, first_state = checkpoints[0]
    assert first_metrics["global_step"] == 0 and first_state["global_step"] == 0
    assert _digest(first_state["model"], reg_cfg) == _digest(init, reg_cfg)
    assert first_state["validation"]["global_step"] == 0
    # Every checkpoint (3 epochs, val_every_epochs 5) carries its own validation score.
    assert [m["global_step"] for m, _ in checkpoints] == [0, 3, 6, 9]
    for metrics, state in checkpoints:
        assert math.isfinite(metrics[SCORE])
        assert state["validation"]["global_step"] == metrics["global_step"]
        assert state["validation"]["average"]["median_t_m"] == metrics[SCORE]
    assert [step for step, m in logged if SCORE in m] == [0, 3, 6, 9]


def test_last_validates_and_checkpoints_as_before(tmp_path):
    reports, logged, _, _ = _train(tmp_path, select="last")
    checkpoints = [m for m, s in reports if s is not None]
    assert [m["global_step"] for m in checkpoints] == [3, 6, 9]  # no step 0
    assert [m["global_step"] for m in checkpoints if SCORE in m] == [9]  # validated at the last epoch only
    assert [step for step, m in logged if SCORE in m] == [9]


def test_select_defaults_to_best_val_where_validation_scenes_are_set():
    assert from_dict(TrainConfig, {"val_scenes": ["s00002"]}).selection() == "best_val"
    assert from_dict(TrainConfig, {}).selection() == "last"
    assert from_dict(TrainConfig, {"val_scenes": ["s00002"], "select": "last"}).selection() == "last"
    with pytest.raises(ConfigError, match="train: select: best_val scores checkpoints on train.val_scenes"):
        from_dict(PipelineConfig, {"train": {"select": "best_val"}})
    with pytest.raises(ConfigError, match="select"):
        from_dict(PipelineConfig, {"train": {"select": "best"}})


def test_the_demo_validates_on_a_room_of_its_own():
    cfg = load_config("demo")
    rooms = {f"s{i:05d}" for i in range(cfg.synth.scenes)}
    assert cfg.train.selection() == "best_val"
    # A rendered room, mapped like the training rooms (so it has shards), never the evaluated one.
    assert cfg.train.val_scenes and set(cfg.train.val_scenes) <= rooms - set(cfg.run.eval_scenes)
    assert len(rooms - set(cfg.run.eval_scenes) - set(cfg.train.val_scenes)) == 4  # 4 training rooms still


def _store_checkpoint(storage, tcfg, step: int, score: float | None, complete: bool = True) -> None:
    folder = f"train/{tcfg.name}/{checkpoint_dir_name(step)}"
    data = f"state of step {step}".encode()
    storage.write_bytes(f"{folder}/state.pt", data)
    sha = hashlib.sha256(data if complete else b"another upload").hexdigest()
    storage.write_bytes(f"{folder}/meta.json", json.dumps(
        {"state_sha256": sha, "global_step": step, "epoch": step // 10, SCORE: score}).encode())


def test_selection_among_stored_checkpoints(tmp_path):
    storage = Storage.from_uri(str(tmp_path))
    tcfg = from_dict(TrainConfig, {"val_scenes": ["s00002"]})
    for step, score, complete in [(0, 0.40, True), (10, 0.30, True), (20, 0.30, True), (30, 0.10, False),
                                  (40, None, True), (50, 0.35, True)]:
        _store_checkpoint(storage, tcfg, step, score, complete)
    # The lowest score of a complete checkpoint; the later of equal ones; none without a score.
    assert selected_checkpoint(storage, tcfg)["global_step"] == 20
    last = from_dict(TrainConfig, {"val_scenes": ["s00002"], "select": "last"})
    assert selected_checkpoint(storage, last)["global_step"] == 50
    # The start wins when no step beats it.
    _store_checkpoint(storage, tcfg, 0, 0.05)
    assert selected_checkpoint(storage, tcfg)["global_step"] == 0


def test_the_evaluation_report_says_which_checkpoint(tmp_path):
    storage = Storage.from_uri(str(tmp_path))
    cfg = load_config("demo")
    model = MarepoRegressor(cfg.regressor)
    selection = {"select": "best_val", "global_step": 80, "epoch": 2, "last_step": 200,
                 "val_median_t_m": 0.4321, "val_median_r_deg": 7.5}
    buf = io.BytesIO()
    save_marepo_regressor(model, buf, meta={"started_from": "weights/x.pt sha256 ab", "selection": selection})
    storage.write_bytes(evaluate.regressor_key(cfg.train.name), buf.getvalue())
    _, provenance = evaluate.trained_regressors(cfg, storage, torch.device("cpu"), "fp32")
    assert provenance == {"marepo_started_from": "weights/x.pt sha256 ab", "marepo_selection": selection}
    assert evaluate.selection_line(selection) == (
        "step 80 of 200, the lowest validation error (train.val_scenes: median 43.2 cm / 7.50 deg)")
    assert evaluate.selection_line({**selection, "global_step": 0}).startswith("step 0 of 200 (the start)")
    assert evaluate.selection_line({"select": "last", "global_step": 200, "last_step": 200}) == "step 200 of 200, the last"
