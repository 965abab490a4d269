"""ACE mapping: train one scene head on a training buffer of the mapping scan (ACE paper, Section 3; docs/reference.md, 1.3).

Loss per entry (camera point ``c = [R|t]_w2c y``, projection ``p = K c`` with ``p_z`` clamped at
``depth_min`` before dividing, L1 pixel error ``e``):

* invalid if ``c_z < depth_min`` or ``e > hard_clamp`` or ``c_z > depth_max``; those are pulled
  towards ``depth_target * K^-1 [u*, v*, 1]`` with an L1 loss on the camera point;
* valid entries get ``w tanh(e / w)`` with the circle schedule ``w = soft_clamp sqrt(1 - (t/T)^2) + soft_clamp_min``;
* total = (sum valid + sum invalid) / batch size.

Optimiser: AdamW(lr=lr_min, weight_decay 0.01) driven by OneCycleLR(max_lr=lr_max), which overwrites
the optimiser's lr with ``max_lr/25`` (so the real schedule is 2e-4 -> 5e-3 -> 2e-8, as the official ACE code runs it).
``precision`` (``marepo.device``): ``auto`` is the reference's fp16 autocast with a GradScaler on CUDA
(the scheduler only steps when the scaler really stepped), bf16 on a CPU with native bf16 and exact fp32
on other CPUs; ``bf16`` runs the buffer's encoder pass and the head under bf16 autocast with fp32 master
weights, on CPU or CUDA.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from marepo.ace.buffer import AugmentConfig, TrainingBuffer, fill_buffer
from marepo.ace.encoder import FEATURE_DIM, Encoder
from marepo.ace.formulation import HEAD_FORMULATIONS, HeadFormulation, head_step, resolve
from marepo.ace.head import Head, HeadConfig
from marepo.config import require_at_least
from marepo.device import Precision, autocast, uses_grad_scaler
from marepo.image import PreprocessConfig
from marepo.logs import Progress

log = logging.getLogger(__name__)


@dataclass
class MappingConfig:
    """ACE mapping hyper-parameters; defaults are train_ace.py's."""

    buffer_size: int = 8_000_000
    samples_per_image: int = 1024
    batch_size: int = 5120
    epochs: int = 16
    lr_min: float = 5e-4
    lr_max: float = 5e-3
    weight_decay: float = 0.01
    depth_min: float = 0.1
    depth_target: float = 10.0
    depth_max: float = 1000.0
    repro_loss_hard_clamp: float = 1000.0
    repro_loss_soft_clamp: float = 50.0
    repro_loss_soft_clamp_min: float = 1.0
    precision: Precision = "auto"  # auto: fp16 AMP on CUDA; bf16 on a CPU with native bf16, else fp32 (marepo.device)
    # flat | conv | auto: the faster of the two on this machine, only if beyond the spread (marepo.ace.formulation)
    head_formulation: HeadFormulation = "flat"
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def iterations_per_epoch(self) -> int:
        return self.buffer_size // self.batch_size  # the last partial batch is dropped

    def total_iterations(self) -> int:
        return self.epochs * self.iterations_per_epoch()

    def validate(self) -> None:
        if self.batch_size < 1 or self.buffer_size < self.batch_size:
            raise ValueError(f"batch_size/buffer_size: expected 1 <= batch_size <= buffer_size, "
                             f"got {self.batch_size}, {self.buffer_size}")
        require_at_least(self, 1, "epochs", "samples_per_image")
        require_at_least(self, 0, "lr_min", "lr_max", strict=True)
        if self.head_formulation not in HEAD_FORMULATIONS:
            raise ValueError(f"head_formulation: expected one of {HEAD_FORMULATIONS}, got {self.head_formulation!r}")


def soft_clamp(iteration: int, total: int, cfg: MappingConfig) -> float:
    """Circle schedule of the dyntanh clamp: 51 px at the start, 1 px at the end (reference values)."""
    frac = min(iteration / total, 1.0)
    return cfg.repro_loss_soft_clamp * math.sqrt(1.0 - frac * frac) + cfg.repro_loss_soft_clamp_min


def reprojection_loss(sc_n3: torch.Tensor, uv_n2: torch.Tensor, w2c_n34: torch.Tensor, K_n33: torch.Tensor,
                      K_inv_n33: torch.Tensor, clamp_px: float, cfg: MappingConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """ACE's loss (normalised by the batch size) and the boolean valid mask, all in fp32."""
    c_n3 = (w2c_n34[:, :, :3] @ sc_n3[:, :, None]).squeeze(2) + w2c_n34[:, :, 3]
    p_n3 = (K_n33 @ c_n3[:, :, None]).squeeze(2)
    z_n = p_n3[:, 2].clamp(min=cfg.depth_min)
    err_n = (p_n3[:, :2] / z_n[:, None] - uv_n2).abs().sum(dim=1)
    invalid = (c_n3[:, 2] < cfg.depth_min) | (err_n > cfg.repro_loss_hard_clamp) | (c_n3[:, 2] > cfg.depth_max)
    valid = ~invalid
    loss_valid = (clamp_px * torch.tanh(err_n[valid] / clamp_px)).sum()
    uv1_n3 = torch.cat([uv_n2, torch.ones_like(uv_n2[:, :1])], dim=1)
    target_n3 = cfg.depth_target * (K_inv_n33 @ uv1_n3[:, :, None]).squeeze(2)
    loss_invalid = (target_n3[invalid] - c_n3[invalid]).abs().sum()
    return (loss_valid + loss_invalid) / sc_n3.shape[0], valid


def camera_centres_n3(frames) -> np.ndarray:
    """World-frame camera centres ``(N, 3)`` float64 of dataset frames (their c2w translations)."""
    return np.stack([np.asarray(f.pose_c2w_44, np.float64)[:3, 3] for f in frames])


def camera_centre_mean(frames) -> np.ndarray:
    """ACE's map mean: the mean camera centre of the mapping frames (un-augmented c2w translations)."""
    return camera_centres_n3(frames).mean(axis=0)


def round_to_fp16(head: Head) -> Head:
    """Give the in-memory head exactly the values its (fp16) file holds."""
    with torch.no_grad():
        for tensor in head.state_dict().values():
            tensor.copy_(tensor.half().to(tensor.dtype))
    return head


def new_head(head_cfg: HeadConfig, mean_3: np.ndarray, seed: int) -> Head:
    """PyTorch-default initialisation, reproducible from ``seed`` without touching the global RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return Head(head_cfg, in_channels=FEATURE_DIM, mean_3=torch.as_tensor(mean_3, dtype=torch.float32))


def make_optimizer(params, cfg: MappingConfig, steps_per_epoch: int):
    """AdamW + OneCycleLR with the reference's arguments (the scheduler sets the real start lr)."""
    opt = torch.optim.AdamW(params, lr=cfg.lr_min, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr_max, epochs=cfg.epochs,
                                                steps_per_epoch=steps_per_epoch, cycle_momentum=False)
    return opt, sched


def optimise_head(head: Head, buffer: TrainingBuffer, cfg: MappingConfig, gen: torch.Generator,
                  device: torch.device) -> dict:
    """The training loop over the buffer: ``epochs`` shuffled passes of ``batch_size`` entries."""
    n, B = len(buffer), cfg.batch_size
    per_epoch = n // B
    total = cfg.epochs * per_epoch
    scaled = uses_grad_scaler(device, cfg.precision)
    head.to(device).train()
    formulation = resolve(cfg.head_formulation, head, buffer.features_nC, B, device, cfg.precision)
    forward = head_step(head, formulation["choice"])
    opt, sched = make_optimizer(head.parameters(), cfg, per_epoch)
    scaler = torch.amp.GradScaler("cuda", enabled=scaled)
    iteration, valid_frac, loss_value = 0, 0.0, float("nan")
    t0 = time.perf_counter()
    with Progress("mapping", total, log) as bar:
        for _ in range(cfg.epochs):
            perm = torch.randperm(n, generator=gen).to(device)
            for b in range(per_epoch):
                idx = perm[b * B:(b + 1) * B]
                view = buffer.view_n[idx]
                with autocast(device, cfg.precision):
                    sc_n3 = forward(buffer.features_nC[idx])
                loss, valid = reprojection_loss(sc_n3.float(), buffer.uv_n2[idx], buffer.w2c_v34[view],
                                                buffer.K_v33[view], buffer.K_inv_v33[view],
                                                soft_clamp(iteration, total, cfg), cfg)
                opt.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scale_before = scaler.get_scale() if scaled else 1.0
                scaler.step(opt)
                scaler.update()
                stepped = not scaled or scaler.get_scale() >= scale_before
                # The reference never takes the final scheduler step (it would run past total_steps).
                if stepped and sched.last_epoch < total - 1:
                    sched.step()
                iteration += 1
                bar.update()
        loss_value = float(loss.detach())
        valid_frac = float(valid.float().mean())
    seconds = time.perf_counter() - t0
    return {"iterations": total, "train_s": seconds, "it_per_s": total / max(seconds, 1e-9),
            "final_loss": loss_value, "final_valid_fraction": valid_frac, "final_lr": opt.param_groups[0]["lr"],
            "head_formulation": formulation}


def train_head(frames, encoder: Encoder, head_cfg: HeadConfig, mapping_cfg: MappingConfig,
               preprocess_cfg: PreprocessConfig, seed: int, device: torch.device) -> tuple[Head, dict]:
    """Map one scan: fill the buffer from ``frames`` (dataset Frames) and train a head on it.

    Returns the head in eval mode on ``device`` with every value rounded to fp16, i.e. exactly what
    ``save_ace_head`` writes and ``load_ace_head`` reads back, and the stats of the run.
    """
    device = torch.device(device)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    mean_3 = camera_centre_mean(frames)
    head = new_head(head_cfg, mean_3, seed)
    buffer, fill_stats = fill_buffer(frames, encoder, preprocess_cfg, mapping_cfg.augment, mapping_cfg.buffer_size,
                                     mapping_cfg.samples_per_image, rng, gen, device, mapping_cfg.precision)
    train_stats = optimise_head(head, buffer, mapping_cfg, gen, device)
    head = round_to_fp16(head).eval()
    stats = {"buffer": fill_stats, "train": train_stats, "mean_fp32": mean_3.tolist(),
             "mean_fp16": head.mean.flatten().tolist(), "device": str(device)}
    return head, stats
