"""Encoder pretraining the way ACE describes it: one shared encoder, one head per scene, trained jointly.

The released ACE encoder is non-commercial and not downloadable here, so the project trains its own
on synthetic scenes (scenes disjoint from every benchmark world: a different ``synth.seed``). Each
step draws ``images_per_step`` frames from random scenes, augments them as ACE's mapping does, and
supervises every head with scene coordinates back-projected from the rendered depth (L2 distance in
metres per cell); gradients flow into the shared encoder. The result is saved in the official key
format, so it is a drop-in for ``ace_encoder_pretrained.pt``.
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from marepo.ace.buffer import AugmentConfig, AugmentedView, augment_view, cell_mask
from marepo.ace.encoder import Encoder, EncoderConfig
from marepo.ace.head import Head, HeadConfig
from marepo.config import require_at_least
from marepo.ace.mapping import camera_centre_mean
from marepo.checkpoints import load_ace_encoder, save_ace_encoder, save_atomic
from marepo.datasets import list_scenes, read_scene
from marepo.datasets.synth.config import SynthConfig
from marepo.datasets.synth.writer import generate_dataset
from marepo.device import Precision, autocast, uses_grad_scaler
from marepo.geometry import scene_coordinates_from_depth
from marepo.image import Orientation, PreprocessConfig, load_frame_depth, load_frame_gray, orient_scene
from marepo.logs import Progress

log = logging.getLogger(__name__)

ONE_CYCLE_DIV = 25.0  # initial LR = lr / 25 (OneCycleLR's default div_factor)
CALIBRATION_STEPS = 12  # steps that time the rate for ``time_budget_s``
# Settings that do not change what a pretraining run computes (where it writes, how often it saves, how many
# processes render its scenes, where they are): a checkpoint made with other values is continued.
_NOT_IN_FINGERPRINT = ("out", "checkpoint", "checkpoint_every_s", "synth_workers", "dataset")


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
    orientation: Orientation = "landscape_ccw"
    head: HeadConfig = field(default_factory=HeadConfig)
    steps: int = 100_000
    # > 0: train for about this many seconds instead (``steps`` is then an upper bound): the step rate
    # is measured on the first CALIBRATION_STEPS steps (always run) and the one-cycle schedule is
    # sized to fit the rest of the budget.
    time_budget_s: float = 0.0
    images_per_step: int = 8
    lr: float = 5e-4
    weight_decay: float = 0.01
    precision: Precision = "auto"  # auto: fp16 AMP on CUDA; bf16 on a CPU with native bf16, else fp32 (marepo.device)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    seed: int = 0
    out: str = "weights/ace_encoder_synth.pt"
    # Encoder weights to continue from (official key format); empty = a fresh encoder. The scene heads
    # always start fresh: they are cheap to relearn on good features.
    init: str = ""
    # A resumable run: the whole training state is written to this file every ``checkpoint_every_s``
    # seconds and at the end, and a run started with an existing file continues from it (same settings
    # required). Empty = no checkpoints.
    checkpoint: str = ""
    checkpoint_every_s: float = 600.0

    def validate(self) -> None:
        require_at_least(self, 1, "steps", "images_per_step")
        if self.time_budget_s < 0:
            raise ValueError(f"time_budget_s: expected >= 0 (0 = run `steps`), got {self.time_budget_s}")
        if self.checkpoint_every_s <= 0:
            raise ValueError(f"checkpoint_every_s: expected > 0, got {self.checkpoint_every_s}")
        if self.short_side < 8:
            raise ValueError(f"short_side: expected >= 8, got {self.short_side}")


def cell_targets(view: AugmentedView, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """World points ``[h*w, 3]`` of the cell centres from the view's depth, and the valid mask ``[h*w]``."""
    X_3hw, valid_hw = scene_coordinates_from_depth(view.depth_hw, view.K_33, view.pose_c2w_44, view.K_33,
                                                   view.pose_c2w_44, (h, w))
    valid = valid_hw.reshape(-1) & cell_mask(view.mask_hw, h, w).flatten().numpy()
    return torch.from_numpy(X_3hw.reshape(3, -1).T.astype(np.float32)), torch.from_numpy(valid)


class _PretrainState:
    """The whole state of one pretraining run (encoder, scene heads, AdamW, loss scaler, data RNG, losses)
    and its training step; ``state_dict``/``load_state_dict`` make the run resumable."""

    def __init__(self, scenes, cfg: PretrainConfig, device: torch.device):
        self.cfg, self.device = cfg, device
        self.preprocess_cfg = PreprocessConfig(short_side=cfg.short_side, orientation=cfg.orientation)
        self.scenes = [orient_scene(s, self.preprocess_cfg) for s in scenes]
        self.frames = [[f for scan in s.scans for f in scan.frames if f.depth_path is not None] for s in self.scenes]
        if not self.scenes or not all(self.frames):
            raise ValueError("pretrain_encoder: every scene needs frames with depth (synthetic world)")
        self.rng = np.random.default_rng(cfg.seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.encoder = load_ace_encoder(cfg.init) if cfg.init else Encoder()
            self.heads = torch.nn.ModuleList(
                Head(cfg.head, mean_3=torch.as_tensor(camera_centre_mean(s.scans[0].frames), dtype=torch.float32))
                for s in self.scenes)
        self.encoder.to(device).train()
        self.heads.to(device).train()
        params = list(self.encoder.parameters()) + list(self.heads.parameters())
        self.opt = torch.optim.AdamW(params, lr=cfg.lr / ONE_CYCLE_DIV, weight_decay=cfg.weight_decay)
        self.scaler = torch.amp.GradScaler("cuda", enabled=uses_grad_scaler(device, cfg.precision))
        self.losses: list[float] = []

    def step(self) -> None:
        """One optimiser step on ``images_per_step`` augmented frames of random scenes."""
        cfg, device = self.cfg, self.device
        total = torch.zeros((), device=device)
        for _ in range(cfg.images_per_step):
            s = int(self.rng.integers(len(self.scenes)))
            frame = self.frames[s][int(self.rng.integers(len(self.frames[s])))]
            view = augment_view(load_frame_gray(frame), frame.K_33, frame.pose_c2w_44, self.preprocess_cfg,
                                cfg.augment, self.rng, depth_hw=load_frame_depth(frame))
            with autocast(device, cfg.precision):
                f_1chw = self.encoder(view.image_1hw[None].to(device))
                _, C, h, w = f_1chw.shape
                sc_n3 = self.heads[s].forward_flat(f_1chw[0].reshape(C, -1).T)
            target_n3, valid_n = cell_targets(view, h, w)
            if bool(valid_n.any()):
                diff = sc_n3.float()[valid_n.to(device)] - target_n3.to(device)[valid_n.to(device)]
                total = total + diff.norm(dim=1).mean()
        loss = total / cfg.images_per_step
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.opt)
        self.scaler.update()
        self.losses.append(float(loss.detach()))

    def state_dict(self) -> dict:
        return {"encoder": self.encoder.state_dict(), "heads": self.heads.state_dict(),
                "opt": self.opt.state_dict(), "scaler": self.scaler.state_dict(),
                "rng": self.rng.bit_generator.state, "losses": torch.tensor(self.losses, dtype=torch.float64)}

    def load_state_dict(self, state: dict) -> None:
        self.encoder.load_state_dict(state["encoder"])
        self.heads.load_state_dict(state["heads"])
        self.opt.load_state_dict(state["opt"])
        self.scaler.load_state_dict(state["scaler"])
        self.rng.bit_generator.state = state["rng"]
        self.losses = state["losses"].tolist()


def _fingerprint(cfg: PretrainConfig, scenes) -> dict:
    """What a checkpoint must have been made with to be continued: the settings that shape the run (not
    where it writes, how often it saves or how many processes render) and the scenes' names."""
    settings = {k: v for k, v in asdict(cfg).items() if k not in _NOT_IN_FINGERPRINT}
    return {"settings": json.dumps(settings, sort_keys=True, default=str),
            "scenes": ",".join(s.scene_id for s in scenes)}


def _read_checkpoint(cfg: PretrainConfig, fingerprint: dict) -> dict | None:
    path = Path(cfg.checkpoint)
    if not path.exists():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt / non-torch files
        raise ValueError(f"{path}: cannot read as a pretraining checkpoint ({type(exc).__name__}: {exc}); "
                         "move it away to start afresh") from None
    if state.get("fingerprint") != fingerprint:
        theirs = json.loads(state.get("fingerprint", {}).get("settings", "{}"))
        ours = json.loads(fingerprint["settings"])
        changed = sorted(k for k in ours.keys() | theirs.keys() if ours.get(k) != theirs.get(k)) or ["scenes"]
        raise ValueError(f"{path}: checkpoint of a pretraining run with other settings ({', '.join(changed)}); "
                         "pass the run's own settings, or another pretrain.checkpoint to start afresh")
    return state


def _calibrated_steps(state: _PretrainState, cfg: PretrainConfig, clock: Callable[[], float], t0: float
                      ) -> tuple[int, dict]:
    """``(total_steps, stats)``: ``cfg.steps``, or with a time budget the step count that fits it, from the
    rate of the first CALIBRATION_STEPS steps (run here; the very first, with its one-off setup costs, is
    left out of the rate); stats: the calibration steps run, the rate and the budget left after them."""
    if cfg.time_budget_s <= 0:
        return cfg.steps, {"calibration_steps": 0, "steps_per_s": 0.0, "budget_left_s": 0.0}
    calibration = min(CALIBRATION_STEPS, cfg.steps - 1)
    if calibration:
        state.step()
    timed = max(calibration - 1, 0)
    t_rate = clock()
    for _ in range(timed):
        state.step()
    rate = timed / max(clock() - t_rate, 1e-9)
    left_s = cfg.time_budget_s - (clock() - t0)
    total_steps = budget_steps(calibration, rate, left_s, cfg.steps)
    log.info("pretrain: %.2f steps/s, %d steps fit the %.0f s budget", rate, total_steps, cfg.time_budget_s)
    return total_steps, {"calibration_steps": calibration, "steps_per_s": rate, "budget_left_s": left_s}


def budget_steps(calibration: int, rate_steps_per_s: float, left_s: float, max_steps: int) -> int:
    """Steps of a time-budgeted run: the calibration steps already run plus what fits the budget left at
    the measured rate, at least one more and at most ``max_steps`` (``PretrainConfig.steps``)."""
    return int(np.clip(calibration + left_s * rate_steps_per_s, calibration + 1, max_steps))


def pretrain_encoder(scenes, cfg: PretrainConfig, device: torch.device,
                     clock: Callable[[], float] = time.perf_counter) -> tuple[Encoder, dict]:
    """Train a fresh encoder jointly with one head per scene (scenes: dataset Scenes with depth, read in
    ``cfg.orientation`` as every stage reads them, :func:`marepo.image.orient_scene`). With
    ``cfg.checkpoint`` the run saves its state every ``cfg.checkpoint_every_s`` and at the end, and continues
    from that file when it exists: an interrupted run, restarted, ends as the uninterrupted one would.
    ``clock`` times the step rate of ``cfg.time_budget_s`` (tests inject one to check the arithmetic)."""
    t0 = clock()
    state = _PretrainState(scenes, cfg, device)
    fingerprint = _fingerprint(cfg, scenes)
    saved = _read_checkpoint(cfg, fingerprint) if cfg.checkpoint else None
    total_steps, budget = (saved["total_steps"], {}) if saved else _calibrated_steps(state, cfg, clock, t0)
    done = budget.get("calibration_steps", 0)
    sched = torch.optim.lr_scheduler.OneCycleLR(state.opt, max_lr=cfg.lr, total_steps=total_steps,
                                                cycle_momentum=False, div_factor=ONE_CYCLE_DIV)
    if saved:  # after the schedule's construction, which resets the optimiser's LR
        state.load_state_dict(saved)
        sched.load_state_dict(saved["sched"])
        done = len(state.losses)
        log.info("pretrain: continuing %s at step %d of %d", cfg.checkpoint, done, total_steps)
    else:
        with warnings.catch_warnings():  # the calibration steps were the schedule's first: fast-forward it
            warnings.filterwarnings("ignore", message="Detected call of `lr_scheduler.step\\(\\)`")
            for _ in range(done):
                sched.step()

    def save() -> None:
        save_atomic({**state.state_dict(), "sched": sched.state_dict(), "total_steps": total_steps,
                     "fingerprint": fingerprint}, cfg.checkpoint)

    last_save = time.monotonic()
    with Progress("pretrain", total_steps, log, initial=done) as bar:
        for _ in range(done, total_steps):
            state.step()
            if sched.last_epoch < total_steps - 1:
                sched.step()
            bar.update()
            if cfg.checkpoint and time.monotonic() - last_save >= cfg.checkpoint_every_s:
                save()
                last_save = time.monotonic()
    if cfg.checkpoint:
        save()
    tail = state.losses[-max(1, len(state.losses) // 10):]
    stats = {"steps": total_steps, "scenes": len(scenes), "seconds": clock() - t0,
             "first_loss_m": state.losses[0], "final_loss_m": float(np.mean(tail)), **budget}
    return state.encoder.eval(), stats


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
