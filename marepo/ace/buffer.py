"""ACE's training buffer (docs/reference.md, 1.3): encoder features of augmented mapping frames.

Each visit of a frame draws a scale ``s ~ U[2/3, 3/2]`` (short side ``int(short_side * s)``),
brightness/contrast jitter (factors ``U[0.9, 1.1]``, random order, as torchvision's ColorJitter), and
an in-plane rotation ``a ~ U[-15, 15]`` degrees of the normalised image (reflect border; the all-ones
mask with a zero border) about the principal point, with the pose updated to ``pose_c2w @ Rz(a)``.
``samples_per_image`` cells are drawn with replacement from the valid cells; passes over the frames
(each in a new random order) repeat until the buffer is full.

Deliberate difference: the reference stores K, K^-1 and the augmented pose with every entry; here
each entry stores the index of its augmented view, and the per-view tables are gathered per batch
(same numbers, ~90 bytes less per entry).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from marepo.ace.encoder import OUTPUT_SUBSAMPLE, Encoder
from marepo.config import require_at_least
from marepo.device import Precision, autocast, autocast_dtype
from marepo.geometry import invert_pose, rotation_z_33
from marepo.image import ACE_MEAN, ACE_STD, PreprocessConfig, load_frame_gray, preprocess
from marepo.logs import Progress

log = logging.getLogger(__name__)


@dataclass
class AugmentConfig:
    """Mapping-time augmentation; reference values."""

    enabled: bool = True
    scale_min: float = 2.0 / 3.0
    scale_max: float = 1.5
    rotation_deg: float = 15.0
    brightness: float = 0.1
    contrast: float = 0.1

    def validate(self) -> None:
        if not 0 < self.scale_min <= self.scale_max:
            raise ValueError(f"scale_min/scale_max: expected 0 < min <= max, got {self.scale_min}, {self.scale_max}")
        require_at_least(self, 0, "rotation_deg", "brightness", "contrast")


@dataclass
class TrainingBuffer:
    """Flat training entries on one device; ``view_n`` indexes the per-view tables."""

    features_nC: torch.Tensor   # float32 (fp16 under CUDA mixed precision)
    uv_n2: torch.Tensor         # float32 target pixel of each cell, (8j+4, 8i+4) in the augmented image
    view_n: torch.Tensor        # int64 index into the view tables
    w2c_v34: torch.Tensor       # float32 world-to-camera of the augmented view
    K_v33: torch.Tensor         # float32 intrinsics of the augmented view
    K_inv_v33: torch.Tensor

    def __len__(self) -> int:
        return int(self.features_nC.shape[0])


@dataclass
class AugmentedView:
    image_1hw: torch.Tensor     # normalised encoder input
    mask_hw: np.ndarray         # bool, pixels that come from the original image
    K_33: np.ndarray
    pose_c2w_44: np.ndarray
    depth_hw: np.ndarray | None = None  # z-depth warped like the image (0 = none); rotation keeps z


def color_jitter(image01_hw: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Brightness and contrast factors ``U[1-x, 1+x]`` applied in random order, clamped to [0, 1]."""
    b = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    c = rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    out = image01_hw
    for op in rng.permutation(2):
        if op == 0:
            out = np.clip(out * b, 0.0, 1.0)
        else:
            out = np.clip((out - out.mean()) * c + out.mean(), 0.0, 1.0)
    return out


def rotate_about_principal_point(image_hw: np.ndarray, K_33: np.ndarray, angle_rad: float,
                                 border: int, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """The image a camera rotated by ``Rz(angle)`` about its optical axis sees (``fx == fy`` assumed).

    New pixel ``p'`` shows old pixel ``c + R2(angle) (p' - c)`` with ``c`` the principal point; pixel
    centres are at ``k + 0.5`` in K's coordinates and at ``k`` in OpenCV's index coordinates.
    """
    ca, sa = math.cos(angle_rad), math.sin(angle_rad)
    cx, cy = K_33[0, 2] - 0.5, K_33[1, 2] - 0.5
    M = np.array([[ca, -sa, cx - ca * cx + sa * cy], [sa, ca, cy - sa * cx - ca * cy]])
    h, w = image_hw.shape
    return cv2.warpAffine(image_hw, M, (w, h), flags=interpolation | cv2.WARP_INVERSE_MAP,
                          borderMode=border, borderValue=0)


def augment_view(gray_hw: np.ndarray, K_33: np.ndarray, pose_c2w_44: np.ndarray, preprocess_cfg: PreprocessConfig,
                 cfg: AugmentConfig, rng: np.random.Generator, depth_hw: np.ndarray | None = None) -> AugmentedView:
    """One augmented (or, with ``cfg.enabled`` False, plain) encoder input of a frame.

    ``depth_hw`` (optional, same size as the image) is carried through the same resize and rotation
    with nearest-neighbour sampling; encoder pretraining uses it for scene-coordinate targets.
    """
    short = preprocess_cfg.short_side
    if cfg.enabled:
        short = int(short * rng.uniform(cfg.scale_min, cfg.scale_max))
    image_1hw, K = preprocess(gray_hw, K_33, preprocess_cfg, short_side=short)
    h, w = image_1hw.shape[1:]
    depth = None if depth_hw is None else cv2.resize(depth_hw, (w, h), interpolation=cv2.INTER_NEAREST)
    pose = np.asarray(pose_c2w_44, np.float64).copy()
    if not cfg.enabled:
        return AugmentedView(image_1hw, np.ones((h, w), bool), K, pose, depth)
    image01 = color_jitter(image_1hw[0].numpy() * ACE_STD + ACE_MEAN, cfg, rng)
    normalised = ((image01 - ACE_MEAN) / ACE_STD).astype(np.float32)
    angle = math.radians(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg))
    rotated = rotate_about_principal_point(normalised, K, angle, cv2.BORDER_REFLECT)
    mask = rotate_about_principal_point(np.ones_like(normalised), K, angle, cv2.BORDER_CONSTANT) > 0
    if depth is not None:
        depth = rotate_about_principal_point(depth, K, angle, cv2.BORDER_CONSTANT, cv2.INTER_NEAREST)
    pose[:3, :3] = pose[:3, :3] @ rotation_z_33(angle)
    return AugmentedView(torch.from_numpy(rotated)[None], mask, K, pose, depth)


def cell_mask(mask_hw: np.ndarray, h: int, w: int) -> torch.Tensor:
    """Mask at feature resolution by NEAREST downsampling, as the reference does."""
    m = torch.from_numpy(mask_hw.astype(np.float32))[None, None]
    return F.interpolate(m, size=(h, w), mode="nearest")[0, 0] > 0


def fill_buffer(frames, encoder: Encoder, preprocess_cfg: PreprocessConfig, aug_cfg: AugmentConfig,
                size: int, samples_per_image: int, rng: np.random.Generator, gen: torch.Generator,
                device: torch.device, precision: Precision) -> tuple[TrainingBuffer, dict]:
    """Fill a buffer of ``size`` entries from ``frames`` (dataset Frames: image_path, K_33, pose_c2w_44)."""
    if not frames:
        raise ValueError("fill_buffer: no mapping frames")
    # Reduced precision stores the features in the autocast dtype (half the memory, as ACE on a GPU).
    feature_dtype = autocast_dtype(device, precision) or torch.float32
    encoder = encoder.to(device).eval()
    gray_cache: dict[int, np.ndarray] = {}  # decoded once: small presets revisit each frame many times
    feats, uvs, views = [], [], []
    w2c, Ks, K_invs = [], [], []
    filled = passes = 0
    t0 = time.perf_counter()
    with Progress("buffer", size, log) as bar:
        while filled < size:
            passes += 1
            for k in rng.permutation(len(frames)):
                if filled >= size:
                    break
                frame = frames[int(k)]
                if int(k) not in gray_cache:
                    gray_cache[int(k)] = load_frame_gray(frame)
                view = augment_view(gray_cache[int(k)], frame.K_33, frame.pose_c2w_44, preprocess_cfg, aug_cfg, rng)
                with torch.no_grad(), autocast(device, precision):
                    f_1chw = encoder(view.image_1hw[None].to(device))
                _, C, h, w = f_1chw.shape
                valid = cell_mask(view.mask_hw, h, w).flatten()
                if not bool(valid.any()):
                    continue
                take = min(samples_per_image, size - filled)
                idx = torch.multinomial(valid.float(), take, replacement=True, generator=gen)
                f_nC = f_1chw[0].reshape(C, -1).T[idx.to(device)]
                feats.append(f_nC.to(feature_dtype))
                i, j = idx // w, idx % w
                uvs.append(torch.stack([j * OUTPUT_SUBSAMPLE + OUTPUT_SUBSAMPLE / 2,
                                        i * OUTPUT_SUBSAMPLE + OUTPUT_SUBSAMPLE / 2], dim=1).float())
                views.append(torch.full((take,), len(w2c), dtype=torch.int64))
                w2c.append(invert_pose(view.pose_c2w_44)[:3])
                Ks.append(view.K_33)
                K_invs.append(np.linalg.inv(view.K_33))
                filled += take
                bar.update(take)
    seconds = time.perf_counter() - t0

    def table(arrays):
        return torch.from_numpy(np.stack(arrays).astype(np.float32)).to(device)

    buffer = TrainingBuffer(torch.cat(feats), torch.cat(uvs).to(device), torch.cat(views).to(device),
                            table(w2c), table(Ks), table(K_invs))
    stats = {"entries": filled, "images": len(w2c), "passes": passes, "fill_s": seconds,
             "images_per_s": len(w2c) / seconds, "entries_per_s": filled / seconds}
    return buffer, stats
