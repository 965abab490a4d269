"""The precision option on a CPU: bf16 autocast with fp32 master weights for the regressor's inference and
training; its cost in pose accuracy is bounded. (ACE mapping in bf16: tests/test_ace_mapping.py.)"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from marepo import device
from marepo.regressor import MarepoRegressor, RegressorConfig, build_optimizer, build_scheduler, train_step
from marepo.regressor.synthetic import random_correspondences
from pipelines.config import load_config

SMALL = dict(d_model=64, nhead=4, nlayers=3, groups=3)


def batch(b: int = 4, h: int = 12, w: int = 16, seed: int = 0) -> dict[str, torch.Tensor]:
    data = random_correspondences(np.random.default_rng(seed), b, h, w)
    return {k: torch.from_numpy(v) for k, v in data.items()}


def test_bf16_inference_keeps_fp32_weights_and_outputs_and_stays_close():
    torch.manual_seed(0)
    model = MarepoRegressor(RegressorConfig(**SMALL)).eval()
    data = batch()
    with torch.no_grad():
        fp32 = model(data["sc_b3hw"], data["K_b33"], data["mask_b1hw"])
        model.cfg.precision = "bf16"
        bf16 = model(data["sc_b3hw"], data["K_b33"], data["mask_b1hw"])
    assert bf16.dtype == torch.float32 and all(p.dtype == torch.float32 for p in model.parameters())
    diff = (bf16 - fp32).abs()
    # bf16 keeps 8 mantissa bits (~0.4 % per product): the poses move, but by far less than they span.
    assert 0 < float(diff.max()) < 0.05 * float(fp32[:, :3, 3].abs().max() + 1)
    rotation_dev = (bf16[:, :3, :3] @ bf16[:, :3, :3].transpose(1, 2) - torch.eye(3)).abs().max()
    assert float(rotation_dev) < 1e-4  # the pose head still returns rotations (decoded in fp32)


def test_bf16_training_steps_with_fp32_master_weights_and_learns():
    data = {k: v for k, v in batch(b=8, seed=1).items()}
    data["mean_b3"] = torch.zeros(8, 3)
    losses = {}
    for precision in ("fp32", "bf16"):
        torch.manual_seed(0)
        cfg = RegressorConfig(**SMALL, precision=precision)
        optim_cfg = copy.deepcopy(cfg.optim)
        optim_cfg.augment = False
        model = MarepoRegressor(cfg)
        opt = build_optimizer(model, optim_cfg)
        sched = build_scheduler(opt, optim_cfg, 100)
        gen = torch.Generator().manual_seed(0)
        steps = [train_step(model, data, opt, sched, gen, optim_cfg)["loss"] for _ in range(10)]
        assert all(p.dtype == torch.float32 for p in model.parameters())
        losses[precision] = steps
    assert losses["bf16"][-1] < 0.9 * losses["bf16"][0]  # it learns (10 steps on one batch)
    # The same first step to bf16 rounding; the trajectories stay comparable.
    assert abs(losses["bf16"][0] - losses["fp32"][0]) < 0.02 * losses["fp32"][0]
    assert losses["bf16"][-1] < 1.5 * losses["fp32"][-1]


def test_every_component_has_a_precision_setting_with_the_documented_defaults():
    cfg = load_config("demo")
    assert (cfg.regressor.precision, cfg.generate.precision) == ("fp32",) * 2
    # auto: bf16 on a CPU with native bf16, fp32 on other CPUs; fp16 AMP (mapping) or fp32 (evaluate) on CUDA
    assert (cfg.mapping.precision, cfg.pretrain.precision, cfg.evaluate.precision) == ("auto",) * 3


@pytest.mark.parametrize("native", [True, False])
def test_auto_takes_bf16_only_on_a_cpu_with_native_bf16_and_the_components_choice_on_cuda(monkeypatch, native):
    flags = ["amx_bf16", "amx_tile", "avx512_bf16", "avx512f"] if native else ["avx512f"]
    monkeypatch.setattr(device, "native_bf16", lambda: {"native": native, "cpu_flags": flags})
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert device.resolve_precision("auto", cpu) == ("bf16" if native else "fp32")
    assert device.autocast_dtype(cpu, "auto") == (torch.bfloat16 if native else None)
    assert device.resolve_precision("auto", cuda) == "fp16"  # ACE mapping's reference AMP
    assert device.resolve_precision("auto", cuda, cuda_auto="fp32") == "fp32"  # the regressor's inference
    for explicit in ("fp32", "bf16"):
        assert device.resolve_precision(explicit, cpu) == explicit
        assert device.describe_precision(explicit, cpu) == f"{explicit} (as configured)"
    note = device.describe_precision("auto", cpu)
    assert note == ("bf16 (auto on this CPU, native bf16: amx_bf16, avx512_bf16)" if native
                    else "fp32 (auto on this CPU, no native bf16)")
    cfg = load_config("demo")
    assert cfg.resolved_precisions() == {"mapping": note, "generate": "fp32 (as configured)",
                                         "regressor": "fp32 (as configured)", "evaluate": note}
