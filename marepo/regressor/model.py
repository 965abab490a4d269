"""The marepo map-relative pose regressor (``Transformer_Head`` of the official marepo code; docs/reference.md, 2.2).

Input: scene coordinates in the map's world frame ``[B, 3, H, W]`` and the intrinsics of the image they
came from; output: the camera-to-world pose in the same frame. The regressor works on coordinates
relative to the map mean (``transformer_pose_mean``, the ACE head's ``mean``): it subtracts it from the
input and adds it to the predicted translation. Training data are already mean-subtracted and train
with a zero mean.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from marepo.ace.head import decode_homogeneous
from marepo.device import Precision, autocast
from marepo.regressor.embeddings import NERF_BANDS, SceneCoordEmbedding, ray_embedding_map
from marepo.regressor.optim import RegressorOptimConfig
from marepo.regressor.pose_head import (ResConvBlock, homogeneous_buffers, pose_from_rt, pose_mlp,
                                        rotation_6d_to_matrix_rows, rotation_9d_to_matrix_svd,
                                        rotation_output_dim)
from marepo.regressor.transformer import ReAttentionTransformer

# CPU inference runs a batch in chunks of about this many activations (frames x tokens x d_model): past
# it the per-frame time grows (cache), e.g. the paper model on 60x80 maps costs 1.31 s/frame at B=8 and
# 0.65 s one frame at a time, while the demo model on 23x30 maps is fastest at B=32
# (docs/benchmarks/regressor.md). Training (autograd on) and GPUs always take the whole batch.
CPU_CHUNK_ACTIVATIONS = 1_500_000


@dataclass
class RegressorConfig:
    """Architecture of the regressor (the paper model by default: 256 wide, 12 layers, 8 heads) and the
    training hyper-parameters used with it (``optim``)."""

    d_model: int = 256
    nhead: int = 8
    nlayers: int = 12
    # Layers come in this many equal groups; each group's input is added to its output ("re-attention")
    # and each group's output is decoded for the coarse-to-fine losses.
    groups: int = 3
    nerf_bands: int = NERF_BANDS
    num_resconv_blocks: int = 1
    rotation: Literal["6d", "9d"] = "6d"
    # Autocast for embedding, transformer and pose MLP (marepo.device): fp32 exact; bf16 on CPU or CUDA;
    # fp16 on CUDA only. Training keeps fp32 master weights (and a GradScaler for fp16).
    precision: Precision = "fp32"
    # Where training starts (read by the train stage, not by the model): '' = a fresh initialisation
    # seeded by train.seed; else the weights of a checkpoint, a released marepo.pt or this project's
    # regressor.pt (a path, relative ones against the repository root, an s3:// object or a
    # models:/<name>/<version> or models:/<name>@<alias> of the run's MLflow registry). Weights only: a
    # new optimiser and schedule; the file's architecture must equal this section's (docs/architecture.md).
    init: str = ""
    optim: RegressorOptimConfig = field(default_factory=RegressorOptimConfig)

    def validate(self) -> None:
        if self.d_model % 4 or self.d_model <= 0:
            raise ValueError(f"d_model: expected a positive multiple of 4, got {self.d_model}")
        if self.nhead <= 0 or self.d_model % self.nhead:
            raise ValueError(f"nhead: expected a divisor of d_model={self.d_model}, got {self.nhead}")
        if self.groups <= 0 or self.nlayers <= 0 or self.nlayers % self.groups:
            raise ValueError(f"nlayers: expected a positive multiple of groups={self.groups}, got {self.nlayers}")
        if self.nerf_bands <= 0:
            raise ValueError(f"nerf_bands: expected >= 1, got {self.nerf_bands}")
        if self.num_resconv_blocks <= 0:
            raise ValueError(f"num_resconv_blocks: expected >= 1, got {self.num_resconv_blocks}")


class MarepoRegressor(nn.Module):
    """Scene coordinates + intrinsics -> camera-to-world pose. State-dict keys and buffer shapes are
    those of the released ``aceformer_head`` (142 tensors for the paper model)."""

    def __init__(self, cfg: RegressorConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or RegressorConfig()
        cfg.validate()
        for name, value in homogeneous_buffers().items():
            self.register_buffer(name, value)
        self.register_buffer("transformer_pose_mean", torch.zeros(1, 3, 1, 1))
        self.pos_encoding = SceneCoordEmbedding(cfg.d_model, cfg.nerf_bands)
        self.transformer = ReAttentionTransformer(cfg.d_model, cfg.nhead, cfg.nlayers, cfg.groups)
        self.res_conv = nn.Sequential(*(ResConvBlock(cfg.d_model) for _ in range(cfg.num_resconv_blocks)))
        self.fc_t = nn.Linear(cfg.d_model, 4)
        self.fc_rot = nn.Linear(cfg.d_model, rotation_output_dim(cfg.rotation))
        self.more_mlps = pose_mlp(cfg.d_model)

    def set_map_mean(self, mean_3: torch.Tensor) -> None:
        """Use the ACE head's ``mean`` (fp16-rounded as stored) as this regressor's map mean."""
        mean = torch.as_tensor(mean_3, dtype=torch.float32).reshape(1, 3, 1, 1)
        self.transformer_pose_mean.copy_(mean.to(self.transformer_pose_mean.device))

    def forward(self, sc_b3hw: torch.Tensor, K_b33: torch.Tensor, mask_b1hw: torch.Tensor | None = None,
                map_mean_b3: torch.Tensor | None = None,
                all_outputs: bool = False) -> torch.Tensor | list[torch.Tensor]:
        """Final camera-to-world pose ``[B, 4, 4]`` (world frame of ``sc_b3hw``), or with ``all_outputs``
        the poses decoded after each layer group, coarse to fine (the last is the final pose).

        ``mask_b1hw`` (bool) masks invalid cells in the attention; ``map_mean_b3`` overrides the stored
        map mean per sample (several scenes in one batch; zeros for mean-subtracted training data).
        """
        b, h, w = self._check_inputs(sc_b3hw, K_b33, mask_b1hw, map_mean_b3)
        chunk = self.inference_chunk(b, h, w, sc_b3hw.device)
        if chunk < b:
            def part(x, i):
                return None if x is None else x[i:i + chunk]
            parts = [self(sc_b3hw[i:i + chunk], K_b33[i:i + chunk], part(mask_b1hw, i), part(map_mean_b3, i),
                          all_outputs) for i in range(0, b, chunk)]
            return [torch.cat(group) for group in zip(*parts)] if all_outputs else torch.cat(parts)
        mean_b311 = self.transformer_pose_mean if map_mean_b3 is None else map_mean_b3.reshape(b, 3, 1, 1)
        mean_b311 = mean_b311.to(sc_b3hw.dtype)
        mask_bl = None if mask_b1hw is None else mask_b1hw.reshape(b, h * w)
        with autocast(sc_b3hw.device, self.cfg.precision):
            x = self.pos_encoding(sc_b3hw - mean_b311) + ray_embedding_map(K_b33, h, w, self.cfg.d_model)
            tokens_blc = x.flatten(2).transpose(1, 2)
            outputs = self.transformer(tokens_blc, mask_bl)
            if not all_outputs:
                outputs = outputs[-1:]
            logits = [self._pose_logits(t, h, w) for t in outputs]
        poses = [self._decode(t4.float(), rot.float(), mean_b311.reshape(-1, 3)) for t4, rot in logits]
        return poses if all_outputs else poses[0]

    def set_precision(self, precision: Precision) -> None:
        """Run the forward pass at ``precision`` from now on (e.g. an inference precision other than the
        one the model was trained in)."""
        self.cfg = dataclasses.replace(self.cfg, precision=precision)

    def inference_chunk(self, b: int, h: int, w: int, device: torch.device) -> int:
        """Frames per chunk of a forward pass of ``b`` frames of ``h x w`` maps (``CPU_CHUNK_ACTIVATIONS``)."""
        if device.type != "cpu" or torch.is_grad_enabled():
            return b
        return min(b, max(1, CPU_CHUNK_ACTIVATIONS // (h * w * self.cfg.d_model)))

    def forward_all(self, sc_b3hw: torch.Tensor, K_b33: torch.Tensor, mask_b1hw: torch.Tensor | None = None,
                    map_mean_b3: torch.Tensor | None = None) -> list[torch.Tensor]:
        """The coarse-to-fine camera-to-world poses ``[B, 4, 4]`` (see :meth:`forward`)."""
        return self(sc_b3hw, K_b33, mask_b1hw, map_mean_b3, all_outputs=True)

    def _pose_logits(self, tokens_blc: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        b, _, c = tokens_blc.shape
        x = self.res_conv(tokens_blc.reshape(b, h, w, c).permute(0, 3, 1, 2))
        x = self.more_mlps(x.mean(dim=(2, 3)))
        return self.fc_t(x), self.fc_rot(x)

    def _decode(self, t4_b4: torch.Tensor, rot_bk: torch.Tensor, mean_b3: torch.Tensor) -> torch.Tensor:
        t_b3 = decode_homogeneous(t4_b4, self.h_beta, self.max_inv_scale, self.min_inv_scale) + mean_b3
        R_b33 = rotation_6d_to_matrix_rows(rot_bk) if self.cfg.rotation == "6d" else rotation_9d_to_matrix_svd(rot_bk)
        return pose_from_rt(R_b33, t_b3)

    @staticmethod
    def _check_inputs(sc_b3hw, K_b33, mask_b1hw, map_mean_b3) -> tuple[int, int, int]:
        if sc_b3hw.dim() != 4 or sc_b3hw.shape[1] != 3:
            raise ValueError(f"sc_b3hw: expected shape [B, 3, H, W], got {tuple(sc_b3hw.shape)}")
        b, _, h, w = sc_b3hw.shape
        if K_b33.shape != (b, 3, 3):
            raise ValueError(f"K_b33: expected shape [{b}, 3, 3], got {tuple(K_b33.shape)}")
        if mask_b1hw is not None and mask_b1hw.shape != (b, 1, h, w):
            raise ValueError(f"mask_b1hw: expected shape [{b}, 1, {h}, {w}], got {tuple(mask_b1hw.shape)}")
        if map_mean_b3 is not None and map_mean_b3.shape != (b, 3):
            raise ValueError(f"map_mean_b3: expected shape [{b}, 3], got {tuple(map_mean_b3.shape)}")
        return b, h, w
