"""Online jitter of mean-subtracted training samples (docs/reference.md, 2.3): one rigid transform per frame,
applied to the scene coordinates and the c2w pose together, so camera-frame geometry is unchanged."""

from __future__ import annotations

import math

import torch


def euler_zyx_extrinsic_to_matrix(angles_b3_rad: torch.Tensor) -> torch.Tensor:
    """``R = R_x(g) R_y(b) R_z(a)`` for angles ``(a, b, g)``: scipy's ``from_euler('zyx', ...)``
    (lower case = extrinsic: rotate about z, then the fixed y, then the fixed x)."""
    a, b, g = angles_b3_rad.unbind(-1)
    one, zero = torch.ones_like(a), torch.zeros_like(a)

    def rot(rows):
        return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)

    Rz = rot([(a.cos(), -a.sin(), zero), (a.sin(), a.cos(), zero), (zero, zero, one)])
    Ry = rot([(b.cos(), zero, b.sin()), (zero, one, zero), (-b.sin(), zero, b.cos())])
    Rx = rot([(one, zero, zero), (zero, g.cos(), -g.sin()), (zero, g.sin(), g.cos())])
    return Rx @ Ry @ Rz


def random_rigid_transforms(batch: int, jitter_rot_deg: float, jitter_trans_m: float,
                            generator: torch.Generator, device: torch.device | str = "cpu") -> torch.Tensor:
    """``[B, 4, 4]`` transforms: Euler angles ``U[+-jitter_rot_deg]`` ('zyx' extrinsic), translation
    ``U[+-jitter_trans_m]^3``. Drawn on CPU from ``generator`` (reproducible on any device)."""
    angles = (torch.rand(batch, 3, generator=generator, dtype=torch.float64) * 2 - 1) * math.radians(jitter_rot_deg)
    trans = (torch.rand(batch, 3, generator=generator, dtype=torch.float64) * 2 - 1) * jitter_trans_m
    T = torch.zeros(batch, 4, 4, dtype=torch.float64)
    T[:, :3, :3] = euler_zyx_extrinsic_to_matrix(angles)
    T[:, :3, 3] = trans
    T[:, 3, 3] = 1.0
    return T.to(device=device, dtype=torch.float32)


def apply_rigid_transform(T_b44: torch.Tensor, sc_b3hw: torch.Tensor, pose_c2w_b44: torch.Tensor,
                          mask_b1hw: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame change ``T``: ``sc' = R sc + t`` (masked cells set to 0), ``pose_c2w' = T pose_c2w``."""
    b = sc_b3hw.shape[0]
    if T_b44.shape != (b, 4, 4) or pose_c2w_b44.shape != (b, 4, 4):
        raise ValueError(f"T_b44 / pose_c2w_b44: expected [{b}, 4, 4], got {tuple(T_b44.shape)} / "
                         f"{tuple(pose_c2w_b44.shape)}")
    R, t = T_b44[:, :3, :3], T_b44[:, :3, 3]
    sc = torch.einsum("bij,bjhw->bihw", R, sc_b3hw) + t[:, :, None, None]
    if mask_b1hw is not None:
        sc = sc * mask_b1hw.to(sc.dtype)
    return sc, T_b44 @ pose_c2w_b44


def jitter_batch(sc_b3hw: torch.Tensor, pose_c2w_b44: torch.Tensor, mask_b1hw: torch.Tensor | None,
                 jitter_rot_deg: float, jitter_trans_m: float,
                 generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw one transform per sample and apply it (see :func:`apply_rigid_transform`)."""
    T = random_rigid_transforms(sc_b3hw.shape[0], jitter_rot_deg, jitter_trans_m, generator, sc_b3hw.device)
    return apply_rigid_transform(T, sc_b3hw, pose_c2w_b44, mask_b1hw)
