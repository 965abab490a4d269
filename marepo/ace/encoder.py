"""ACE's scene-agnostic feature encoder (docs/reference.md, 1.1), with the official layer names.

Grayscale ``[B, 1, H, W]`` normalised ``(I/255 - 0.4) / 0.25`` -> 512-d features
``[B, 512, ceil(H/8), ceil(W/8)]``; feature cell ``(i, j)`` belongs to pixel ``(8j+4, 8i+4)``.
Layer names equal the official ``ace_encoder_pretrained.pt`` keys, so that file loads unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from marepo.weights_path import resolve_weights_path, weights_location

FEATURE_DIM = 512
OUTPUT_SUBSAMPLE = 8


@dataclass
class EncoderConfig:
    """Which encoder weights to use (official key format).

    The default is the project's own encoder, pretrained on the synthetic world
    (``marepo pretrain-encoder``): ``weights/ace_encoder_indoor.pt``, the courtyard-pretrained
    ``weights/ace_encoder_synth.pt`` continued on indoor rooms (docs/benchmarks/ace.md). Point
    ``path`` at the official ``ace_encoder_pretrained.pt`` to use the released one, or at an
    ``s3://bucket/key`` object (``marepo datasets upload``). A relative path is resolved against the
    repository root, or, for an installed wheel, against the data folder it installs
    (``<prefix>/share/marepo-scale``).
    """

    path: str = "weights/ace_encoder_indoor.pt"

    def location(self) -> str:
        """Where the weights are: an ``s3://`` URI as given (fetched by the pipeline's storage layer),
        otherwise :meth:`resolved_path`."""
        return weights_location(self.path)

    def resolved_path(self) -> Path:
        return resolve_weights_path(self.path)

    def validate(self) -> None:
        if not self.path:
            raise ValueError("path: expected the path of an encoder weights file, got ''")


class Encoder(nn.Module):
    """The layer table of docs/reference.md, 1.1; ReLU after every conv except the final skip-sum."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(1, 32, 3, 1, 1)
        self.conv2 = nn.Conv2d(32, 64, 3, 2, 1)
        self.conv3 = nn.Conv2d(64, 128, 3, 2, 1)
        self.conv4 = nn.Conv2d(128, 256, 3, 2, 1)
        self.res1_conv1 = nn.Conv2d(256, 256, 3, 1, 1)
        self.res1_conv2 = nn.Conv2d(256, 256, 1, 1, 0)
        self.res1_conv3 = nn.Conv2d(256, 256, 3, 1, 1)
        self.res2_conv1 = nn.Conv2d(256, 512, 3, 1, 1)
        self.res2_conv2 = nn.Conv2d(512, 512, 1, 1, 0)
        self.res2_conv3 = nn.Conv2d(512, 512, 3, 1, 1)
        self.res2_skip = nn.Conv2d(256, 512, 1, 1, 0)

    def forward(self, image_b1hw: torch.Tensor) -> torch.Tensor:
        if image_b1hw.dim() != 4 or image_b1hw.shape[1] != 1:
            raise ValueError(f"Encoder: expected a grayscale batch [B, 1, H, W], got {tuple(image_b1hw.shape)}")
        x = F.relu(self.conv1(image_b1hw))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        res = F.relu(self.conv4(x))
        x = F.relu(self.res1_conv1(res))
        x = F.relu(self.res1_conv2(x))
        x = F.relu(self.res1_conv3(x))
        res = res + x
        x = F.relu(self.res2_conv1(res))
        x = F.relu(self.res2_conv2(x))
        x = F.relu(self.res2_conv3(x))
        return self.res2_skip(res) + x
