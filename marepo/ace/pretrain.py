"""Encoder pretraining the way ACE describes it: one shared encoder, one head per scene, trained jointly.

The released ACE encoder is non-commercial and not downloadable here, so the project trains its own
on synthetic scenes (scenes disjoint from every benchmark world: a different ``synth.seed``). Each
step draws ``images_per_step`` frames from random scenes, augments them as ACE's mapping does, and
supervises every head with scene coordinates back-projected from the rendered depth (L2 distance in
metres per cell); gradients flow into the shared encoder. The result is saved in the official key
format, so it is a drop-in for ``ace_encoder_pretrained.pt``.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from marepo.ace.buffer import AugmentConfig, AugmentedView, augment_view, cell_mask
from marepo.ace.encoder import Encoder, EncoderConfig
from marepo.ace.head import Head, HeadConfig
from marepo.config import require_at_least
from marepo.ace.mapping import camera_centre_mean
from marepo.checkpoints import load_ace_encoder, save_ace_encoder
from marepo.datasets import list_scenes, read_scene
from marepo.datasets.synth.config import SynthConfig
from marepo.datasets.synth.writer import generate_dataset
from marepo.device import Precision, autocast, uses_grad_scaler
from marepo.geometry import scene_coordinates_from_depth
from marepo.image import PreprocessConfig, load_frame_depth, load_frame_gray, orient_scene
from marepo.logs import Progress

log = logging.getLogger(__name__)

ONE_CYCLE_DIV = 25.0  # initial LR = lr / 25 (OneCycleLR's default div_factor)
CALIBRATION_STEPS = 12  # steps that time the rate for ``time_budget_s``


def _pretrain_world() -> SynthConfig:
    # ACE pretrained on 100 scenes; seed 1000 keeps these scenes apart from the benchmark worlds (seed 0).
    return SynthConfig(scenes=100, frames_per_scan=100, seed=1000)


@dataclass
class PretrainConfig:
    """Encoder pretraining. Sizes are the project's choice (the reference's own run is not public)."""

    synth: SynthConfig = field(default_factory=_pretrain_world)
    dataset: str = "./data/pretrain"   # where the pretraining scenes are rendered (skipped if complete)
    synth_workers: int = 1
    short_side: int = 480
    # How frames are read (marepo.image.PreprocessConfig.orientation); weights/ace_encoder_synth.pt was
    # trained on the synthetic portrait frames as stored (the demo preset's pretrain section: native).
    orientation: Literal["landscape", "native"] = "landscape"
    head: HeadConfig = field(default_factory=HeadConfig)
    steps: int = 100_000
    # > 0: train for about this many seconds instead (``steps`` is then an upper bound): the step rate
    # is measured on the first CALIBRATION_STEPS steps (always run) and the one-cycle schedule is
    # sized to fit the rest of the budget.
    time_budget_s: float = 0.0
    images_per_step: int = 8
    lr: float = 5e-4
    weight_decay: float = 0.01
    precision: Precision = "auto"  # auto: fp16 AMP on CUDA, fp32 on CPU; bf16 on either (marepo.device)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    seed: int = 0
    out: str = "weights/ace_encoder_synth.pt"
    # Encoder weights to continue from (official key format); empty = a fresh encoder. The scene heads
    # always start fresh: they are cheap to relearn on good features.
    init: str = ""

    def validate(self) -> None:
        require_at_least(self, 1, "steps", "images_per_step")
        if self.time_budget_s < 0:
            raise ValueError(f"time_budget_s: expected >= 0 (0 = run `steps`), got {self.time_budget_s}")
        if self.short_side < 8:
            raise ValueError(f"short_side: expected >= 8, got {self.short_side}")


def cell_targets(view: AugmentedView, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """World points ``[h*w, 3]`` of the cell centres from the view's depth, and the valid mask ``[h*w]``."""
    X_3hw, valid_hw = scene_coordinates_from_depth(view.depth_hw, view.K_33, view.pose_c2w_44, view.K_33,
                                                   view.pose_c2w_44, (h, w))
    valid = valid_hw.reshape(-1) & cell_mask(view.mask_hw, h, w).flatten().numpy()
    return torch.from_numpy(X_3hw.reshape(3, -1).T.astype(np.float32)), torch.from_numpy(valid)


def pretrain_encoder(scenes, cfg: PretrainConfig, device: torch.device) -> tuple[Encoder, dict]:
    """Train a fresh encoder jointly with one head per scene (scenes: dataset Scenes with depth, read in
    ``cfg.orientation`` as every stage reads them, :func:`marepo.image.orient_scene`)."""
    preprocess_cfg = PreprocessConfig(short_side=cfg.short_side, orientation=cfg.orientation)
    scenes = [orient_scene(s, preprocess_cfg) for s in scenes]
    frames = [[f for scan in s.scans for f in scan.frames if f.depth_path is not None] for s in scenes]
    if not scenes or not all(frames):
        raise ValueError("pretrain_encoder: every scene needs frames with depth (synthetic world)")
    rng = np.random.default_rng(cfg.seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        encoder = load_ace_encoder(cfg.init) if cfg.init else Encoder()
        heads = torch.nn.ModuleList(
            Head(cfg.head, mean_3=torch.as_tensor(camera_centre_mean(s.scans[0].frames), dtype=torch.float32))
            for s in scenes)
    encoder.to(device).train()
    heads.to(device).train()
    params = list(encoder.parameters()) + list(heads.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr / ONE_CYCLE_DIV, weight_decay=cfg.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=uses_grad_scaler(device, cfg.precision))
    losses: list[float] = []

    def train_step() -> None:
        total = torch.zeros((), device=device)
        for _ in range(cfg.images_per_step):
            s = int(rng.integers(len(scenes)))
            frame = frames[s][int(rng.integers(len(frames[s])))]
            view = augment_view(load_frame_gray(frame), frame.K_33, frame.pose_c2w_44, preprocess_cfg,
                                cfg.augment, rng, depth_hw=load_frame_depth(frame))
            with autocast(device, cfg.precision):
                f_1chw = encoder(view.image_1hw[None].to(device))
                _, C, h, w = f_1chw.shape
                sc_n3 = heads[s].forward_flat(f_1chw[0].reshape(C, -1).T)
            target_n3, valid_n = cell_targets(view, h, w)
            if bool(valid_n.any()):
                diff = sc_n3.float()[valid_n.to(device)] - target_n3.to(device)[valid_n.to(device)]
                total = total + diff.norm(dim=1).mean()
        loss = total / cfg.images_per_step
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        losses.append(float(loss.detach()))

    t0 = time.perf_counter()
    total_steps, calibration = cfg.steps, 0
    if cfg.time_budget_s > 0:
        # The first steps run at the schedule's initial LR and time the step rate (the very first,
        # with its one-off setup costs, is left out of the rate).
        calibration = min(CALIBRATION_STEPS, cfg.steps - 1)
        if calibration:
            train_step()
        timed = max(calibration - 1, 0)
        t_rate = time.perf_counter()
        for _ in range(timed):
            train_step()
        rate = timed / max(time.perf_counter() - t_rate, 1e-9)
        left_s = cfg.time_budget_s - (time.perf_counter() - t0)
        total_steps = int(np.clip(calibration + left_s * rate, calibration + 1, cfg.steps))
        log.info("pretrain: %.2f steps/s, %d steps fit the %.0f s budget", rate, total_steps, cfg.time_budget_s)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=total_steps, cycle_momentum=False,
                                                div_factor=ONE_CYCLE_DIV)
    with warnings.catch_warnings():  # the calibration steps were the schedule's first: fast-forward it
        warnings.filterwarnings("ignore", message="Detected call of `lr_scheduler.step\\(\\)`")
        for _ in range(calibration):
            sched.step()
    with Progress("pretrain", total_steps, log, initial=calibration) as bar:
        for _ in range(calibration, total_steps):
            train_step()
            if sched.last_epoch < total_steps - 1:
                sched.step()
            bar.update()
    seconds = time.perf_counter() - t0
    tail = losses[-max(1, len(losses) // 10):]
    stats = {"steps": total_steps, "scenes": len(scenes), "seconds": seconds, "first_loss_m": losses[0],
             "final_loss_m": float(np.mean(tail))}
    return encoder.eval(), stats


def run(cfg: PretrainConfig, out: str | Path | None = None, device: torch.device | str = "cpu") -> Path:
    """Render the pretraining scenes (idempotent), pretrain, save the encoder; returns the weights path."""
    root = Path(cfg.dataset)
    generate_dataset(cfg.synth, "mapfree", root, workers=cfg.synth_workers)
    scenes = [read_scene(root / sid, "mapfree") for sid in list_scenes(root, "mapfree")[:cfg.synth.scenes]]
    encoder, stats = pretrain_encoder(scenes, cfg, torch.device(device))
    path = Path(out) if out is not None else EncoderConfig(path=cfg.out).resolved_path()
    save_ace_encoder(encoder, path)
    log.info("pretrain: saved %s (%s)", path, stats)
    return path
