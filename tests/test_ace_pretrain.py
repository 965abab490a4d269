"""Encoder pretraining (:mod:`marepo.ace.pretrain`) on a tiny rendered world: it learns, it is
deterministic under its seed, it writes the official key format, a time budget bounds it, and an
interrupted run continues from its checkpoint."""

import dataclasses

import pytest
import torch

from marepo.ace.head import HeadConfig
from marepo.ace import pretrain
from marepo.ace.pretrain import CALIBRATION_STEPS, PretrainConfig, budget_steps, pretrain_encoder, run
from marepo.checkpoints import load_ace_encoder
from marepo.datasets import list_scenes, read_scene
from marepo.datasets.synth import SynthConfig, generate_dataset

WORLD = SynthConfig(scenes=2, frames_per_scan=4, width=48, height=64, objects=4, seed=1000)


def tiny(tmp_path, **kw) -> PretrainConfig:
    kw = {"lr": 2e-3, **kw}
    return PretrainConfig(synth=WORLD, dataset=str(tmp_path / "pretrain"), short_side=48,
                          head=HeadConfig(width=32, num_blocks=0), images_per_step=2, **kw)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrainworld")
    generate_dataset(WORLD, "mapfree", root)
    return [read_scene(root / sid, "mapfree") for sid in list_scenes(root, "mapfree")]


@pytest.mark.slow
def test_pretraining_learns_and_is_deterministic(scenes, tmp_path):
    cfg = tiny(tmp_path, steps=60)
    encoder, stats = pretrain_encoder(scenes, cfg, torch.device("cpu"))
    again, stats_again = pretrain_encoder(scenes, cfg, torch.device("cpu"))
    # The same seed draws the same images and augmentations, so a run that cannot learn (LR ~0) is a
    # paired baseline: measured 3.69 m against 4.27 m of L2 error to the depth points over the last
    # tenth of the steps (the first step: 4.52 m in both).
    _, frozen = pretrain_encoder(scenes, tiny(tmp_path, steps=60, lr=1e-12), torch.device("cpu"))
    assert stats["steps"] == 60 and stats["scenes"] == 2
    assert frozen["first_loss_m"] == pytest.approx(stats["first_loss_m"], rel=1e-6)
    assert stats["final_loss_m"] < 0.92 * frozen["final_loss_m"]
    assert stats_again["final_loss_m"] == stats["final_loss_m"]
    assert all(torch.equal(a, b) for a, b in zip(encoder.state_dict().values(), again.state_dict().values()))


def test_run_writes_the_official_keys_and_rejects_a_negative_budget(tmp_path):
    cfg = tiny(tmp_path, steps=3)
    cfg.validate()
    path = run(cfg, tmp_path / "encoder.pt", "cpu")  # renders the world first
    encoder = load_ace_encoder(path)  # strict load of the official key layout
    assert set(encoder.state_dict()) >= {"conv1.weight", "res2_skip.bias"}
    with pytest.raises(ValueError, match="time_budget_s"):
        tiny(tmp_path, time_budget_s=-1.0).validate()


class TickingClock:
    """A clock that advances ``tick_s`` per reading: the step rate it measures is known exactly."""

    def __init__(self, tick_s: float):
        self.tick_s, self.now = tick_s, 0.0

    def __call__(self) -> float:
        self.now += self.tick_s
        return self.now


def test_time_budget_sizes_the_schedule_from_the_measured_rate(scenes, tmp_path):
    # Readings 1 s apart: start, before and after the CALIBRATION_STEPS - 1 timed steps (rate: 11
    # steps/s), then the budget left: 4 s - 3 s = 1 s, i.e. 11 more steps after the calibration.
    cfg = tiny(tmp_path, steps=100_000, time_budget_s=4.0)
    _, stats = pretrain_encoder(scenes, cfg, torch.device("cpu"), clock=TickingClock(1.0))
    assert stats["steps_per_s"] == pytest.approx(CALIBRATION_STEPS - 1)
    assert stats["budget_left_s"] == pytest.approx(1.0)
    assert stats["steps"] == CALIBRATION_STEPS + CALIBRATION_STEPS - 1
    assert stats["calibration_steps"] == CALIBRATION_STEPS


def test_budget_steps_clips_to_one_step_more_and_to_the_step_cap():
    assert budget_steps(12, 10.0, 2.5, 100_000) == 37
    assert budget_steps(12, 10.0, -5.0, 100_000) == 13  # the calibration alone overran the budget
    assert budget_steps(12, 1e6, 10.0, 500) == 500


def test_bf16_pretraining_autocasts_and_keeps_fp32_master_weights(scenes, tmp_path):
    encoder, bf16 = pretrain_encoder(scenes, tiny(tmp_path, steps=2, precision="bf16"), torch.device("cpu"))
    _, fp32 = pretrain_encoder(scenes, tiny(tmp_path, steps=2, precision="fp32"), torch.device("cpu"))
    assert all(p.dtype == torch.float32 for p in encoder.parameters())
    # Same seed, same images: only the autocast dtype differs, so the losses differ a little.
    assert bf16["first_loss_m"] != fp32["first_loss_m"]
    assert bf16["first_loss_m"] == pytest.approx(fp32["first_loss_m"], rel=0.05)


class Killed(Exception):
    """Stands for the process dying mid-step."""


def test_an_interrupted_run_continues_from_its_checkpoint_to_the_same_encoder(scenes, tmp_path, monkeypatch):
    cfg = tiny(tmp_path, steps=10, checkpoint=str(tmp_path / "state.pt"), checkpoint_every_s=1e-9)
    straight, straight_stats = pretrain_encoder(scenes, dataclasses.replace(cfg, checkpoint=""), torch.device("cpu"))

    real_step, calls = pretrain._PretrainState.step, []

    def dies_at_step_7(self):
        calls.append(1)
        if len(calls) == 7:
            raise Killed
        real_step(self)

    monkeypatch.setattr(pretrain._PretrainState, "step", dies_at_step_7)
    with pytest.raises(Killed):
        pretrain_encoder(scenes, cfg, torch.device("cpu"))
    assert len(torch.load(cfg.checkpoint, weights_only=True)["losses"]) == 6  # saved after every step
    monkeypatch.setattr(pretrain._PretrainState, "step", real_step)

    resumed, resumed_stats = pretrain_encoder(scenes, cfg, torch.device("cpu"))
    assert resumed_stats["steps"] == 10 and resumed_stats["final_loss_m"] == straight_stats["final_loss_m"]
    assert all(torch.equal(a, b) for a, b in zip(straight.state_dict().values(), resumed.state_dict().values()))
    with pytest.raises(ValueError, match=r"other settings \(lr\)"):
        pretrain_encoder(scenes, dataclasses.replace(cfg, lr=1e-3), torch.device("cpu"))
