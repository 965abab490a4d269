"""The shared pose head's building blocks and the decoding of its 10-D output into a c2w pose
(docs/reference.md, 2.2). The layers themselves are attributes of :class:`~marepo.regressor.model.MarepoRegressor`
(``res_conv``, ``more_mlps``, ``fc_t``, ``fc_rot``) so that the released state-dict keys load as they are.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from marepo.ace.head import HOMOGENEOUS_MAX_SCALE, HOMOGENEOUS_MIN_SCALE


def homogeneous_buffers() -> dict[str, torch.Tensor]:
    """The five scale buffers of the homogeneous translation (decoded by
    :func:`marepo.ace.head.decode_homogeneous`), shape (1, 1) as in the released file (a tuple quirk of
    the official code)."""
    max_inv_scale = 1.0 / HOMOGENEOUS_MAX_SCALE
    return {
        "max_scale": torch.tensor([[HOMOGENEOUS_MAX_SCALE]]),
        "min_scale": torch.tensor([[HOMOGENEOUS_MIN_SCALE]]),
        "max_inv_scale": torch.tensor([[max_inv_scale]]),
        "h_beta": torch.tensor([[math.log(2) / (1.0 - max_inv_scale)]]),
        "min_inv_scale": torch.tensor([[1.0 / HOMOGENEOUS_MIN_SCALE]]),
    }


class ResConvBlock(nn.Module):
    """Three 1x1 conv + ReLU, plus the identity (no ReLU after the add)."""

    def __init__(self, d_model: int):
        super().__init__()
        self.res_conv1 = nn.Conv2d(d_model, d_model, 1)
        self.res_conv2 = nn.Conv2d(d_model, d_model, 1)
        self.res_conv3 = nn.Conv2d(d_model, d_model, 1)

    def forward(self, x_bchw: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.res_conv1(x_bchw))
        y = F.relu(self.res_conv2(y))
        y = F.relu(self.res_conv3(y))
        return x_bchw + y


def pose_mlp(d_model: int) -> nn.Sequential:
    """``more_mlps``: two Linear + ReLU after the global average pool."""
    return nn.Sequential(nn.Linear(d_model, d_model), nn.ReLU(), nn.Linear(d_model, d_model), nn.ReLU())


def rotation_output_dim(rotation: str) -> int:
    if rotation == "6d":
        return 6
    if rotation == "9d":
        return 9
    raise ValueError(f"rotation: expected '6d' or '9d', got {rotation!r}")


def rotation_6d_to_matrix_rows(d6_b6: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt of the two 3-vectors ``a1, a2``; ``b1, b2, b3 = b1 x b2`` are the **rows** of R.

    This is pytorch3d's ``rotation_6d_to_matrix`` convention, which the released weights use; stacking
    them as columns instead gives the transpose (a different model).
    """
    if d6_b6.shape[-1] != 6:
        raise ValueError(f"d6_b6: expected last dimension 6, got {tuple(d6_b6.shape)}")
    a1, a2 = d6_b6[..., :3], d6_b6[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-2)


def rotation_9d_to_matrix_svd(d9_b9: torch.Tensor) -> torch.Tensor:
    """Closest rotation (SVD, det +1) to the 3x3 matrix read row-major from the 9 values."""
    if d9_b9.shape[-1] != 9:
        raise ValueError(f"d9_b9: expected last dimension 9, got {tuple(d9_b9.shape)}")
    M = d9_b9.reshape(d9_b9.shape[:-1] + (3, 3))
    U, _, Vh = torch.linalg.svd(M)
    det = torch.det(U @ Vh)
    D = torch.ones_like(M[..., 0])
    D = torch.cat([D[..., :2], det.unsqueeze(-1)], dim=-1)
    return U @ torch.diag_embed(D) @ Vh


def pose_from_rt(R_b33: torch.Tensor, t_b3: torch.Tensor) -> torch.Tensor:
    """Homogeneous ``[B, 4, 4]`` from ``R`` and ``t``."""
    pose = torch.zeros(R_b33.shape[0], 4, 4, dtype=R_b33.dtype, device=R_b33.device)
    pose[:, :3, :3] = R_b33
    pose[:, :3, 3] = t_b3
    pose[:, 3, 3] = 1.0
    return pose
