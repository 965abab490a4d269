"""Optimiser, learning-rate schedule and the training step of the regressor (docs/reference.md, 2.3).

The reference trains with AdamW (weight decay 0.01) and a per-step OneCycleLR whose defaults make the
real schedule ``max_lr/25 -> max_lr (at 30 %) -> max_lr/25/1e4``; fine-tuning (marepo_S) runs at a
constant 1e-5. :func:`train_step` is the one step both the Ray Train loop and fine-tuning call.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from marepo.config import require_at_least
from marepo.regressor.augment import jitter_batch
from marepo.regressor.loss import coarse_to_fine_loss


@dataclass
class RegressorOptimConfig:
    """Training hyper-parameters; defaults are the paper model's (batch 64 over all workers, 150
    epochs, one-cycle peak 2e-3, jitter 180 deg / 1 m) and marepo_S's fine-tuning (2 epochs, 1e-5)."""

    loss: Literal["reference", "paper"] = "reference"
    # Sum the losses of all group outputs (coarse-to-fine) or use only the final one.
    aux_loss: bool = True
    augment: bool = True
    jitter_rot_deg: float = 180.0
    jitter_trans_m: float = 1.0
    weight_decay: float = 0.01
    lr_schedule: Literal["one_cycle", "constant"] = "one_cycle"
    max_lr: float = 2e-3
    pct_start: float = 0.3
    div_factor: float = 25.0
    final_div_factor: float = 1e4
    constant_lr: float = 1e-5
    batch_size: int = 64
    epochs: int = 150
    finetune_lr: float = 1e-5
    finetune_epochs: int = 2
    finetune_batch_size: int = 8

    def validate(self) -> None:
        require_at_least(self, 0, "max_lr", "constant_lr", "finetune_lr", "div_factor", "final_div_factor",
                         strict=True)
        if not 0 < self.pct_start < 1:
            raise ValueError(f"pct_start: expected in (0, 1), got {self.pct_start}")
        require_at_least(self, 1, "batch_size", "epochs", "finetune_epochs", "finetune_batch_size")
        require_at_least(self, 0, "jitter_rot_deg", "jitter_trans_m", "weight_decay")


def for_finetuning(cfg: RegressorOptimConfig) -> RegressorOptimConfig:
    """The same settings with marepo_S's schedule: constant ``finetune_lr``, ``finetune_epochs``,
    ``finetune_batch_size``."""
    return dataclasses.replace(cfg, lr_schedule="constant", constant_lr=cfg.finetune_lr,
                               epochs=cfg.finetune_epochs, batch_size=cfg.finetune_batch_size)


def build_optimizer(model: nn.Module, cfg: RegressorOptimConfig) -> torch.optim.AdamW:
    """AdamW over the regressor's parameters (the one-cycle schedule overwrites the initial lr)."""
    lr = cfg.max_lr / cfg.div_factor if cfg.lr_schedule == "one_cycle" else cfg.constant_lr
    return torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=cfg.weight_decay)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: RegressorOptimConfig,
                    total_steps: int) -> torch.optim.lr_scheduler.LRScheduler:
    """Stepped once per training step. ``total_steps`` = epochs x steps per epoch."""
    if total_steps <= 0:
        raise ValueError(f"total_steps: expected >= 1, got {total_steps}")
    if cfg.lr_schedule == "constant":
        return torch.optim.lr_scheduler.ConstantLR(optimizer, factor=1.0, total_iters=0)
    return torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=cfg.max_lr, total_steps=total_steps, pct_start=cfg.pct_start,
        anneal_strategy="cos", div_factor=cfg.div_factor, final_div_factor=cfg.final_div_factor,
        cycle_momentum=False)


BATCH_KEYS = ("sc_b3hw", "mask_b1hw", "K_b33", "pose_c2w_b44")


def batch_to_tensors(batch: dict, device: torch.device) -> dict[str, torch.Tensor]:
    """The training fields of a shard batch (``pipelines.store.shards.decode_batch``: mean-subtracted
    coordinates and poses) as tensors on ``device``; numpy arrays or tensors accepted."""
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise KeyError(f"training batch: missing {missing}; expected keys {list(BATCH_KEYS)}")
    out = {}
    for key in BATCH_KEYS:
        value = batch[key]
        tensor = torch.from_numpy(np.ascontiguousarray(value)) if isinstance(value, np.ndarray) else value
        out[key] = tensor.to(device=device, dtype=torch.bool if key == "mask_b1hw" else torch.float32)
    return out


def train_step(model: nn.Module, batch: dict, optimizer: torch.optim.Optimizer,
               scheduler: torch.optim.lr_scheduler.LRScheduler | None, generator: torch.Generator,
               cfg: RegressorOptimConfig, scaler: torch.amp.GradScaler | None = None) -> dict[str, float]:
    """One optimisation step on a mean-subtracted batch: jitter (``cfg.augment``), forward through
    ``model(..., all_outputs=True)`` (so a DDP wrapper syncs gradients), loss, backward, step.

    Returns the loss terms (``loss``, ``t_<i>``, ``r_<i>``) and the ``lr`` used. ``scaler`` is for
    fp16 training on CUDA.
    """
    device = next(model.parameters()).device
    data = batch_to_tensors(batch, device)
    sc, pose = data["sc_b3hw"], data["pose_c2w_b44"]
    if cfg.augment:
        sc, pose = jitter_batch(sc, pose, data["mask_b1hw"], cfg.jitter_rot_deg, cfg.jitter_trans_m, generator)
    model.train()
    zero_mean = torch.zeros(sc.shape[0], 3, device=device)
    poses = model(sc, data["K_b33"], data["mask_b1hw"], zero_mean, all_outputs=True)
    terms = coarse_to_fine_loss(poses if cfg.aux_loss else poses[-1:], pose, cfg.loss)
    optimizer.zero_grad(set_to_none=True)
    lr = optimizer.param_groups[0]["lr"]
    if scaler is not None:
        scaler.scale(terms["loss"]).backward()
        scaler.step(optimizer)
        scaler.update()
    else:
        terms["loss"].backward()
        optimizer.step()
    if scheduler is not None:
        scheduler.step()
    out = {k: float(v.detach()) for k, v in terms.items()}
    out["lr"] = lr
    return out
