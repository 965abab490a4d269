"""Pose losses (docs/reference.md, 2.3): per output, L1 on the translation plus the geodesic rotation angle (the
reference code, default) or L1 on the rotation matrix (the paper's formula); summed over the
coarse-to-fine outputs."""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

ACOS_CLIP = 0.99999  # keeps acos' gradient finite at 0 and 180 degrees


def geodesic_angle_rad(R_pred_b33: torch.Tensor, R_gt_b33: torch.Tensor) -> torch.Tensor:
    """``acos(clip((tr(R_pred^T R_gt) - 1) / 2, +-0.99999))`` per sample, radians ``[B]``."""
    trace = (R_pred_b33 * R_gt_b33).sum(dim=(-2, -1))  # tr(A^T B) without the matrix product
    return torch.acos(torch.clamp((trace - 1) / 2, -ACOS_CLIP, ACOS_CLIP))


def pose_loss(pose_pred_c2w_b44: torch.Tensor, pose_gt_c2w_b44: torch.Tensor,
              kind: Literal["reference", "paper"] = "reference") -> tuple[torch.Tensor, torch.Tensor]:
    """``(translation term, rotation term)`` of one prediction, both scalars.

    ``reference``: mean |t - t_gt| over components and batch (metres) + mean geodesic angle (radians).
    ``paper``: mean |t - t_gt| + mean |R - R_gt| over the matrix entries.
    """
    if pose_pred_c2w_b44.shape != pose_gt_c2w_b44.shape or pose_pred_c2w_b44.shape[-2:] != (4, 4):
        raise ValueError(f"poses: expected two [B, 4, 4] tensors, got {tuple(pose_pred_c2w_b44.shape)} "
                         f"and {tuple(pose_gt_c2w_b44.shape)}")
    t_term = F.l1_loss(pose_pred_c2w_b44[:, :3, 3], pose_gt_c2w_b44[:, :3, 3])
    R_pred, R_gt = pose_pred_c2w_b44[:, :3, :3], pose_gt_c2w_b44[:, :3, :3]
    if kind == "reference":
        r_term = geodesic_angle_rad(R_pred, R_gt).mean()
    elif kind == "paper":
        r_term = F.l1_loss(R_pred, R_gt)
    else:
        raise ValueError(f"loss kind: expected 'reference' or 'paper', got {kind!r}")
    return t_term, r_term


def coarse_to_fine_loss(poses_pred_c2w: list[torch.Tensor], pose_gt_c2w_b44: torch.Tensor,
                        kind: Literal["reference", "paper"] = "reference") -> dict[str, torch.Tensor]:
    """Unweighted sum of :func:`pose_loss` over the outputs; returns ``loss`` plus ``t_<i>``/``r_<i>``
    per output (``i = 0`` coarsest)."""
    terms: dict[str, torch.Tensor] = {}
    total = pose_gt_c2w_b44.new_zeros(())
    for i, pose in enumerate(poses_pred_c2w):
        t_term, r_term = pose_loss(pose, pose_gt_c2w_b44, kind)
        terms[f"t_{i}"], terms[f"r_{i}"] = t_term, r_term
        total = total + t_term + r_term
    terms["loss"] = total
    return terms
