"""Image preprocessing as ACE does it: grayscale, shorter side to 480 px, ``(x/255 - 0.4) / 0.25``.

Differences from the reference, on purpose:

* Intrinsics are scaled by ``new_short / old_short`` (the reference uses the height, which is only
  right for landscape images); portrait Map-free frames 540x720 become 480x640 with ``f * 480/540``.
  One factor for both axes keeps ``fx == fy`` (DSAC*'s RANSAC requires it); the longer side is
  truncated to an integer as torchvision does, so the long-axis scale differs from it by < 1/long.
* Resizing uses OpenCV: ``INTER_AREA`` when shrinking (antialiased, like PIL's bilinear with
  antialias) and ``INTER_LINEAR`` when enlarging (scale augmentation up to 1.5x).
* Grayscale is ITU-R 601 luma (``0.299 R + 0.587 G + 0.114 B``) computed once on load, before the
  resize (the reference converts after resizing; the two differ by rounding only).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

# Normalisation of the ACE encoder ("statistics of 7-Scenes").
ACE_MEAN = 0.4
ACE_STD = 0.25


@dataclass
class PreprocessConfig:
    """How frames are turned into encoder input."""

    short_side: int = 480  # shorter image side fed to the encoder (pixels)

    def validate(self) -> None:
        if self.short_side < 8:
            raise ValueError(f"short_side: expected at least 8 pixels, got {self.short_side}")


def load_gray(path: Path | str) -> np.ndarray:
    """uint8 ``(H, W)`` ITU-R 601 luma of an image file; raises DatasetError naming the file."""
    import cv2

    from marepo.datasets.scene import DatasetError, Problem

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError([Problem(str(path), None, "unreadable or corrupt image")])
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)


def resized_size(width: int, height: int, short_side: int) -> tuple[int, int]:
    """``(width, height)`` after scaling the shorter side to ``short_side`` (longer side truncated)."""
    if width <= height:
        return short_side, int(short_side * height / width)
    return int(short_side * width / height), short_side


def preprocess(gray_hw: np.ndarray, K_33: np.ndarray, cfg: PreprocessConfig,
               short_side: int | None = None) -> tuple[torch.Tensor, np.ndarray]:
    """Encoder input ``image_1hw`` (float32, normalised) and the intrinsics ``K_33`` of the resized image.

    ``short_side`` overrides ``cfg.short_side`` for one call (ACE's scale augmentation).
    """
    import cv2

    gray_hw = np.asarray(gray_hw)
    if gray_hw.ndim != 2 or gray_hw.dtype != np.uint8:
        raise ValueError(f"gray_hw: expected a uint8 (H, W) image, got {gray_hw.dtype} {gray_hw.shape}")
    K_33 = np.asarray(K_33, dtype=np.float64)
    if K_33.shape != (3, 3):
        raise ValueError(f"K_33: expected shape (3, 3), got {K_33.shape}")
    target = cfg.short_side if short_side is None else int(short_side)
    if target < 8:
        raise ValueError(f"short_side: expected at least 8 pixels, got {target}")
    height, width = gray_hw.shape
    new_w, new_h = resized_size(width, height, target)
    if (new_w, new_h) != (width, height):
        shrink = new_w * new_h < width * height
        gray_hw = cv2.resize(gray_hw, (new_w, new_h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    scale = target / min(width, height)
    K_scaled = K_33.copy()
    K_scaled[:2, :] *= scale
    image = torch.from_numpy(gray_hw.astype(np.float32) / 255.0)
    image_1hw = ((image - ACE_MEAN) / ACE_STD).unsqueeze(0)
    return image_1hw, K_scaled
