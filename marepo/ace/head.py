"""ACE's scene-specific head (docs/reference.md, 1.2): an MLP of 1x1 convs with homogeneous output and map mean.

Key names, buffer names and their order are the official ACE code's, so released head files load
unchanged. The weights are stored as 1x1 convs but applied as matrix products on flat features
(``forward_flat``): mathematically the same map as the reference's fake ``(b/512, C, 16, 32)`` image
through 1x1 convs (``forward_conv``, kept: on some machines it is the faster of the two, see
``marepo.ace.formulation``); the flat form also frees the batch size from being a multiple of 512.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from marepo.ace.encoder import FEATURE_DIM

# Homogeneous output: the depth scale is kept within [min_scale, max_scale] = [0.01, 4] (ACE's head; the
# marepo regressor's translation uses the same decoding).
HOMOGENEOUS_MAX_SCALE = 4.0
HOMOGENEOUS_MIN_SCALE = 0.01
FAKE_IMAGE_HW = (16, 32)  # forward_conv's fake image of 512 buffer entries
FAKE_IMAGE_CELLS = FAKE_IMAGE_HW[0] * FAKE_IMAGE_HW[1]


def decode_homogeneous(x_n4: torch.Tensor, h_beta: torch.Tensor, max_inv_scale: torch.Tensor,
                       min_inv_scale: torch.Tensor) -> torch.Tensor:
    """``[N, 4]`` -> ``[N, 3]``: ``x[:3] / min(softplus(x[3]; beta) + 1/max_scale, 1/min_scale)``, from the
    one-element scale buffers (any shape) of an ACE head or a marepo regressor."""
    h = F.softplus(x_n4[:, 3:4], beta=float(h_beta))
    h = h + max_inv_scale.reshape(1, 1)
    h = torch.clamp(h, max=float(min_inv_scale))
    return x_n4[:, :3] / h


@dataclass
class HeadConfig:
    """Head size. Reference: width 512, one residual block, homogeneous output."""

    width: int = 512
    num_blocks: int = 1
    homogeneous: bool = True

    def validate(self) -> None:
        if self.width < 4:
            raise ValueError(f"width: expected >= 4, got {self.width}")
        if self.num_blocks < 0:
            raise ValueError(f"num_blocks: expected >= 0, got {self.num_blocks}")


class Head(nn.Module):
    """features ``[B, in_channels, h, w]`` -> scene coordinates ``[B, 3, h, w]`` in the world frame."""

    def __init__(self, cfg: HeadConfig | None = None, in_channels: int = FEATURE_DIM,
                 mean_3: torch.Tensor | None = None) -> None:
        super().__init__()
        cfg = cfg or HeadConfig()
        self.cfg = cfg
        self.in_channels = in_channels
        max_scale, min_scale = HOMOGENEOUS_MAX_SCALE, HOMOGENEOUS_MIN_SCALE
        # Buffers first, in the reference order: state_dict lists a module's own buffers before children.
        # As in the reference, the scale buffers exist only for homogeneous output; `mean` always does.
        if cfg.homogeneous:
            self.register_buffer("max_scale", torch.tensor([max_scale]))
            self.register_buffer("min_scale", torch.tensor([min_scale]))
            self.register_buffer("max_inv_scale", 1.0 / self.max_scale)
            self.register_buffer("h_beta", math.log(2.0) / (1.0 - self.max_inv_scale))
            self.register_buffer("min_inv_scale", 1.0 / self.min_scale)
        mean = torch.zeros(3) if mean_3 is None else torch.as_tensor(mean_3, dtype=torch.float32)
        self.register_buffer("mean", mean.reshape(1, 3, 1, 1).clone())
        w = cfg.width
        self.res3_conv1 = nn.Conv2d(in_channels, w, 1, 1, 0)
        self.res3_conv2 = nn.Conv2d(w, w, 1, 1, 0)
        self.res3_conv3 = nn.Conv2d(w, w, 1, 1, 0)
        if in_channels != w:
            self.head_skip = nn.Conv2d(in_channels, w, 1, 1, 0)
        for k in range(cfg.num_blocks):
            for c in range(3):
                self.add_module(f"{k}c{c}", nn.Conv2d(w, w, 1, 1, 0))
        self.fc1 = nn.Conv2d(w, w, 1, 1, 0)
        self.fc2 = nn.Conv2d(w, w, 1, 1, 0)
        self.fc3 = nn.Conv2d(w, 4 if cfg.homogeneous else 3, 1, 1, 0)

    @staticmethod
    def _linear(conv: nn.Conv2d, x_nC: torch.Tensor) -> torch.Tensor:
        return F.linear(x_nC, conv.weight.flatten(1), conv.bias)

    @staticmethod
    def _conv(conv: nn.Conv2d, x_bchw: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x_bchw, conv.weight, conv.bias)

    def _layers(self, x, layer) -> torch.Tensor:
        """The MLP up to ``fc3``'s raw output, each 1x1 conv applied by ``layer(conv, x)``."""
        res = F.relu(layer(self.res3_conv1, x))
        res = F.relu(layer(self.res3_conv2, res))
        res = F.relu(layer(self.res3_conv3, res))
        res = (layer(self.head_skip, x) if hasattr(self, "head_skip") else x) + res
        for k in range(self.cfg.num_blocks):
            y = F.relu(layer(getattr(self, f"{k}c0"), res))
            y = F.relu(layer(getattr(self, f"{k}c1"), y))
            y = F.relu(layer(getattr(self, f"{k}c2"), y))
            res = res + y
        out = F.relu(layer(self.fc1, res))
        out = F.relu(layer(self.fc2, out))
        return layer(self.fc3, out)

    def _decode(self, out_nk: torch.Tensor) -> torch.Tensor:
        if self.cfg.homogeneous:
            out_nk = decode_homogeneous(out_nk, self.h_beta, self.max_inv_scale, self.min_inv_scale)
        return out_nk + self.mean.reshape(1, 3)

    def forward_flat(self, features_nC: torch.Tensor) -> torch.Tensor:
        """Scene coordinates ``[N, 3]`` (world frame, mean added) of flat features ``[N, in_channels]``."""
        return self._decode(self._layers(features_nC, self._linear))

    def forward_conv(self, features_nC: torch.Tensor) -> torch.Tensor:
        """The same map as :meth:`forward_flat`, computed the ACE paper's code's way: the flat features
        as a fake ``[N/512, C, 16, 32]`` image through 1x1 convs (``N`` a multiple of 512). Which of the
        two is faster depends on the machine (``marepo.ace.formulation``)."""
        N, C = features_nC.shape
        if N % FAKE_IMAGE_CELLS:
            raise ValueError(f"forward_conv: expected a multiple of {FAKE_IMAGE_CELLS} features, got {N}")
        x_bchw = features_nC.reshape(N // FAKE_IMAGE_CELLS, *FAKE_IMAGE_HW, C).permute(0, 3, 1, 2)
        out_bkhw = self._layers(x_bchw, self._conv)
        return self._decode(out_bkhw.permute(0, 2, 3, 1).reshape(N, -1))

    def forward(self, features_bchw: torch.Tensor) -> torch.Tensor:
        if features_bchw.dim() != 4 or features_bchw.shape[1] != self.in_channels:
            raise ValueError(f"Head: expected features [B, {self.in_channels}, h, w], got {tuple(features_bchw.shape)}")
        B, C, h, w = features_bchw.shape
        flat_nC = features_bchw.permute(0, 2, 3, 1).reshape(-1, C)
        sc_n3 = self.forward_flat(flat_nC)
        return sc_n3.reshape(B, h, w, 3).permute(0, 3, 1, 2)

    def set_mean(self, mean_3) -> None:
        self.mean.copy_(torch.as_tensor(mean_3, dtype=self.mean.dtype).reshape(1, 3, 1, 1))
