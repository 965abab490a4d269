"""End-to-end marepo inference: image -> ACE encoder -> scene head -> regressor -> c2w pose (docs/reference.md, 2.1).

Encoder and head may run under fp16 autocast on CUDA (as the reference does); their scene coordinates
are cast to fp32 and the regressor always runs in fp32. The regressor is given the head's (stored,
fp16-rounded) mean as the map mean, so one regressor serves any map.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from marepo.ace.quality import reprojection_inliers
from marepo.ace.ransac import RansacConfig, relocalize
from marepo.device import Precision, autocast
from marepo.image import PreprocessConfig, load_gray, native_pose, orient_image, preprocess


@torch.no_grad()
def localize_batch(image_b1hw: torch.Tensor, K_b33: torch.Tensor, encoder: nn.Module, head: nn.Module,
                   regressor: nn.Module, precision: Precision = "fp32") -> torch.Tensor:
    """Camera-to-world poses ``[B, 4, 4]`` (map frame) of preprocessed images ``[B, 1, H, W]`` with the
    intrinsics ``K_b33`` of those (resized) images."""
    with autocast(image_b1hw.device, precision):
        sc_b3hw = head(encoder(image_b1hw)).float()
    return _regress(sc_b3hw, K_b33, head, regressor)


def _regress(sc_b3hw: torch.Tensor, K_b33: torch.Tensor, head: nn.Module, regressor: nn.Module) -> torch.Tensor:
    """The regressor given the head's mean as the map mean."""
    mean_b3 = head.mean.reshape(1, 3).float().expand(sc_b3hw.shape[0], 3)
    return regressor(sc_b3hw, K_b33.float(), None, mean_b3)


@dataclass
class Localized:
    """Poses of a list of images and a confidence per image (see :func:`estimate_poses`)."""

    poses_c2w_n44: np.ndarray  # float64, camera-to-world of each image *as stored* (turns undone)
    confidence_n: np.ndarray   # float64, inlier count (ACE) / consistent cells (marepo); 0 when failed


def localize_images(images: Sequence[str | Path | np.ndarray], K_33s: Sequence[np.ndarray], encoder: nn.Module,
                    head: nn.Module, regressor: nn.Module, preprocess_cfg: PreprocessConfig | None = None,
                    batch_size: int = 8, device: torch.device | str = "cpu",
                    precision: Precision = "fp32") -> np.ndarray:
    """Camera-to-world poses ``(N, 4, 4)`` float64 of images (paths or uint8 grayscale arrays) with their
    intrinsics as stored, by marepo. Images are batched by their preprocessed size; output order = input order."""
    return estimate_poses(images, K_33s, encoder, head, regressor, preprocess_cfg, batch_size=batch_size,
                          device=device, precision=precision).poses_c2w_n44


def estimate_poses(images: Sequence[str | Path | np.ndarray], K_33s: Sequence[np.ndarray], encoder: nn.Module,
                   head: nn.Module, regressor: nn.Module | None, preprocess_cfg: PreprocessConfig | None = None,
                   ransac_cfg: RansacConfig | None = None, batch_size: int = 8,
                   device: torch.device | str = "cpu", precision: Precision = "fp32") -> Localized:
    """Poses of images with their stored intrinsics, by marepo (``regressor`` given) or by ACE + RANSAC
    (``regressor=None``). Each image is read in ``preprocess_cfg.orientation`` (portrait turned to
    landscape by default, :func:`marepo.image.orient_image`) and its pose turned back to the stored camera.

    Confidence: ACE's final RANSAC inlier count; for marepo the number of scene-coordinate cells that
    reproject within ``ransac_cfg.threshold_px`` (10 px) of their pixel under the regressed pose, the
    same count for a pose that was not chosen by RANSAC.
    """
    if len(images) != len(K_33s):
        raise ValueError(f"images and K_33s: expected the same length, got {len(images)} and {len(K_33s)}")
    if batch_size <= 0:
        raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
    cfg = preprocess_cfg or PreprocessConfig()
    ransac_cfg = ransac_cfg or RansacConfig()
    device = torch.device(device)
    for module in (encoder, head) + ((regressor,) if regressor is not None else ()):
        module.to(device).eval()
    prepared, turns = [], []
    for image, K_33 in zip(images, K_33s):
        gray, K_turned, turn = orient_image(image if isinstance(image, np.ndarray) else load_gray(image), K_33, cfg)
        prepared.append(preprocess(gray, K_turned, cfg))
        turns.append(turn)
    by_shape: dict[tuple, list[int]] = {}
    for index, (image_1hw, _) in enumerate(prepared):
        by_shape.setdefault(tuple(image_1hw.shape), []).append(index)
    poses, confidence = np.zeros((len(images), 4, 4)), np.zeros(len(images))
    for indices in by_shape.values():
        for start in range(0, len(indices), batch_size):
            chunk = indices[start:start + batch_size]
            image_b1hw = torch.stack([prepared[i][0] for i in chunk]).to(device)
            K_n33 = np.stack([prepared[i][1] for i in chunk])
            for i, pose, score in zip(chunk, *_solve(image_b1hw, K_n33, encoder, head, regressor, ransac_cfg,
                                                     precision)):
                ok = bool(np.isfinite(pose).all())
                poses[i] = native_pose(pose, turns[i]) if ok else pose
                confidence[i] = score if ok else 0.0
    return Localized(poses, confidence)


@torch.no_grad()
def _solve(image_b1hw: torch.Tensor, K_n33: np.ndarray, encoder: nn.Module, head: nn.Module,
           regressor: nn.Module | None, ransac_cfg: RansacConfig, precision: Precision):
    """``(poses_c2w_n44, confidence_n)`` of one batch of preprocessed images."""
    device = image_b1hw.device
    with autocast(device, precision):
        sc_b3hw = head(encoder(image_b1hw)).float()
    sc_cpu = sc_b3hw.cpu()
    if regressor is None:
        solved = [relocalize(sc_cpu[i], K_n33[i], ransac_cfg) for i in range(len(K_n33))]
        return np.stack([p for p, _ in solved]), np.array([float(n) for _, n in solved])
    K_b33 = torch.as_tensor(K_n33, dtype=torch.float32, device=device)
    poses = _regress(sc_b3hw, K_b33, head, regressor).double().cpu().numpy()
    counts = [float(reprojection_inliers(sc_cpu[i], K_n33[i], poses[i], ransac_cfg.threshold_px,
                                         ransac_cfg.subsample)[0].sum())
              if np.isfinite(poses[i]).all() else 0.0 for i in range(len(poses))]
    return poses, np.array(counts)
