"""Scheme3 augmented variants of a query frame (docs/reference.md, 2.3), deterministic per (seed, scene, direction,
frame, variant).

One variant: scale ``s ~ U[scale_min, scale_max]`` (shorter side ``int(short_side * s)``, intrinsics
scaled), in-plane rotation ``a ~ U[-rot, rot]`` of the normalised image (reflect border) and of an
all-ones mask (zero border) with ``pose_c2w <- pose_c2w @ Rz(a)``, then a random crop (larger side)
or zero-pad at a random offset (smaller side) to the crop size with the principal point shifted;
the mask is NEAREST-downsampled to the map grid. Rotation and mask downsampling are the mapping
augmentation's own functions (:mod:`marepo.ace.buffer`), so generated variants follow exactly the
conventions the heads were trained with: rotation about the principal point, K unchanged by it.

Variant ``-1`` is the un-augmented original: the preprocessed image, all-ones mask, its K and pose.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import cv2
import numpy as np

from marepo.ace.buffer import cell_mask, rotate_about_principal_point
from marepo.geometry import ACE_SUBSAMPLE, make_pose, rotation_z_33
from marepo.image import ACE_MEAN, ACE_STD, PreprocessConfig, preprocess


@dataclass(frozen=True)
class VariantSpec:
    """Ranges of the augmentation and the crop size ``(height, width)`` for landscape frames
    (portrait frames get it transposed, so every variant keeps the frame's orientation)."""

    scale_min: float
    scale_max: float
    rotation_deg: float
    crop_hw: tuple[int, int]


@dataclass
class Variant:
    image_hw: np.ndarray      # float32, normalised (x/255 - 0.4) / 0.25, padding 0
    mask_hw: np.ndarray       # bool, map grid (ceil(H/8), ceil(W/8))
    K_33: np.ndarray          # float64 intrinsics of image_hw
    pose_c2w_44: np.ndarray   # float64 camera-to-world of image_hw


def variant_rng(seed: int, scene: str, direction: str, frame: str, variant: int) -> np.random.Generator:
    """The generator of one variant: independent of run history, worker and batch composition."""
    key = hashlib.sha256(f"{seed}/{scene}/{direction}/{frame}/{variant}".encode()).digest()
    return np.random.default_rng(int.from_bytes(key[:8], "little"))


def map_size(height: int, width: int) -> tuple[int, int]:
    return -(-height // ACE_SUBSAMPLE), -(-width // ACE_SUBSAMPLE)


def original(gray_hw: np.ndarray, K_33: np.ndarray, pose_c2w_44: np.ndarray,
             preprocess_cfg: PreprocessConfig) -> Variant:
    """Variant -1: the preprocessed frame, all-ones mask, calibration intrinsics."""
    image_1hw, K = preprocess(gray_hw, K_33, preprocess_cfg)
    image = image_1hw[0].numpy()
    return Variant(image, np.ones(map_size(*image.shape), bool), K, np.asarray(pose_c2w_44, np.float64))


def _crop_or_pad(size: int, target: int, rng: np.random.Generator) -> tuple[slice, slice, int]:
    """Source and destination slices along one axis and the principal-point shift."""
    if size >= target:
        start = int(rng.integers(0, size - target + 1))
        return slice(start, start + target), slice(0, target), -start
    start = int(rng.integers(0, target - size + 1))
    return slice(0, size), slice(start, start + size), start


def augmented(gray_hw: np.ndarray, K_33: np.ndarray, pose_c2w_44: np.ndarray, spec: VariantSpec,
              preprocess_cfg: PreprocessConfig, rng: np.random.Generator) -> Variant:
    """One Scheme3 variant of a frame (see the module docstring for the steps and conventions)."""
    scale = float(rng.uniform(spec.scale_min, spec.scale_max))
    angle = np.deg2rad(float(rng.uniform(-spec.rotation_deg, spec.rotation_deg)))
    image_1hw, K = preprocess(gray_hw, K_33, preprocess_cfg, short_side=int(preprocess_cfg.short_side * scale))
    image = image_1hw[0].numpy()
    image = rotate_about_principal_point(image, K, angle, cv2.BORDER_REFLECT)
    mask = rotate_about_principal_point(np.ones(image.shape, np.float32), K, angle, cv2.BORDER_CONSTANT) > 0
    h, w = image.shape
    crop_h, crop_w = spec.crop_hw if w >= h else spec.crop_hw[::-1]
    src_y, dst_y, shift_y = _crop_or_pad(h, crop_h, rng)
    src_x, dst_x, shift_x = _crop_or_pad(w, crop_w, rng)
    canvas = np.zeros((crop_h, crop_w), np.float32)  # 0 in the normalised domain, as the reference
    canvas_mask = np.zeros((crop_h, crop_w), bool)
    canvas[dst_y, dst_x] = image[src_y, src_x]
    canvas_mask[dst_y, dst_x] = mask[src_y, src_x]
    K = K.copy()
    K[0, 2] += shift_x
    K[1, 2] += shift_y
    pose = np.asarray(pose_c2w_44, np.float64) @ make_pose(rotation_z_33(angle), np.zeros(3))
    return Variant(canvas, cell_mask(canvas_mask, *map_size(crop_h, crop_w)).numpy(), K, pose)


def to_uint8(image_hw: np.ndarray) -> np.ndarray:
    """Normalised image back to 8-bit grey (for the optional stored images)."""
    return np.clip(np.round((image_hw * ACE_STD + ACE_MEAN) * 255.0), 0, 255).astype(np.uint8)
