"""marepo's fused positional embedding: a NeRF-style 3-D embedding of the scene coordinates plus a
camera-aware 2-D embedding of the map cells' pixel rays (marepo paper, Section 3; docs/reference.md, 2.2).

Both are computed on the scene-coordinate grid itself. The reference builds a 480x640 table per frame
and crops/subsamples it; evaluating the same element-wise formula at the subsampled pixels gives the
same numbers without the table (checked bit for bit in ``benchmarks/regressor.py``).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from marepo.geometry import ACE_SUBSAMPLE

SC_CLIP_M = 50.0  # the 3-D embedding hard-clips coordinates to +-50 m and maps that range to +-pi
NERF_BANDS = 5  # frequencies 2^0 .. 2^4
RAY_SCALE = 400.0  # lambda: keeps the normalised ray coordinates at a useful magnitude
PE_GRID_OFFSET = 0.5  # marepo's 2-D grid is (8j + 0.5, 8i + 0.5), not the ACE cell centres (8j + 4)


def nerf_embedding(sc_b3hw: torch.Tensor, bands: int = NERF_BANDS) -> torch.Tensor:
    """``[B, 3 + 6*bands, H, W]``: ``[p, sin(2^0 p), cos(2^0 p), ..., sin(2^(m-1) p), cos(2^(m-1) p)]``
    of ``p = clip(sc, +-50) * pi / 50`` (each entry 3 channels, in that order).

    ``sc_b3hw`` is in metres relative to the map mean.
    """
    if sc_b3hw.dim() != 4 or sc_b3hw.shape[1] != 3:
        raise ValueError(f"sc_b3hw: expected shape [B, 3, H, W], got {tuple(sc_b3hw.shape)}")
    p = sc_b3hw.clamp(-SC_CLIP_M, SC_CLIP_M) * (math.pi / SC_CLIP_M)
    freqs = 2.0 ** torch.linspace(0.0, bands - 1, bands)
    parts = [p]
    for f in freqs.tolist():
        parts += [torch.sin(p * f), torch.cos(p * f)]
    return torch.cat(parts, dim=1)


class SceneCoordEmbedding(nn.Module):
    """NeRF embedding followed by the 1x1 conv to ``d_model`` channels (``pre_pe_dim_manipulator``)."""

    def __init__(self, d_model: int, bands: int = NERF_BANDS):
        super().__init__()
        self.bands = bands
        self.pre_pe_dim_manipulator = nn.Conv2d(3 + 6 * bands, d_model, kernel_size=1, bias=True)

    def forward(self, sc_b3hw: torch.Tensor) -> torch.Tensor:
        return self.pre_pe_dim_manipulator(nerf_embedding(sc_b3hw, self.bands))


def ray_frequencies(d_model: int, device: torch.device | None = None) -> torch.Tensor:
    """``omega_k = 10000^(-2k / (d_model/2))`` for ``k = 0 .. d_model/4 - 1`` (LoFTR's sine table)."""
    if d_model % 4:
        raise ValueError(f"d_model: expected a multiple of 4 for the 2-D embedding, got {d_model}")
    half = d_model // 2
    return torch.exp(torch.arange(0, half, 2, device=device).float() * (-math.log(10000.0) / half))


def ray_embedding_uv(u: torch.Tensor, v: torch.Tensor, K_b33: torch.Tensor, d_model: int) -> torch.Tensor:
    """Camera-aware 2-D embedding ``[B, d_model, *u.shape]`` of pixel coordinates ``u`` (along the width)
    and ``v`` (along the height), same shape, shared by the batch.

    ``X = 400 (u - cx) / fx``, ``Y = 400 (v - cy) / fy``; channel ``4k .. 4k+3`` =
    ``sin(w_k X), cos(w_k X), sin(w_k Y), cos(w_k Y)``.
    """
    if K_b33.dim() != 3 or K_b33.shape[1:] != (3, 3):
        raise ValueError(f"K_b33: expected shape [B, 3, 3], got {tuple(K_b33.shape)}")
    omega = ray_frequencies(d_model, u.device)
    view = (-1,) + (1,) * u.dim()
    fx, fy = K_b33[:, 0, 0].reshape(view), K_b33[:, 1, 1].reshape(view)
    cx, cy = K_b33[:, 0, 2].reshape(view), K_b33[:, 1, 2].reshape(view)
    X = RAY_SCALE * (u - cx) / fx  # [B, *grid]
    Y = RAY_SCALE * (v - cy) / fy
    wX = omega.reshape((1, -1) + (1,) * u.dim()) * X.unsqueeze(1)  # [B, d/4, *grid]
    wY = omega.reshape((1, -1) + (1,) * u.dim()) * Y.unsqueeze(1)
    pe = torch.stack([torch.sin(wX), torch.cos(wX), torch.sin(wY), torch.cos(wY)], dim=2)  # [B, d/4, 4, ...]
    return pe.flatten(1, 2)


def map_grid_uv(h: int, w: int, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates ``(u_hw, v_hw)`` of marepo's 2-D embedding grid: cell ``(i, j)`` ->
    ``(8 j + 0.5, 8 i + 0.5)``."""
    v, u = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32),
                          torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
    return u * ACE_SUBSAMPLE + PE_GRID_OFFSET, v * ACE_SUBSAMPLE + PE_GRID_OFFSET


def ray_embedding_map(K_b33: torch.Tensor, h: int, w: int, d_model: int) -> torch.Tensor:
    """Camera-aware 2-D embedding ``[B, d_model, h, w]`` of an ``h x w`` scene-coordinate map.

    The embedding is separable: the X channels depend on the column only, the Y channels on the row
    only. So the sines are evaluated on one row (``1 x w``) and one column (``h x 1``) of the grid and
    broadcast, the same numbers as :func:`ray_embedding_uv` on the full grid for ``h + w`` instead of
    ``h * w`` evaluations per channel (on a 60 x 80 map the full grid's sines cost about a tenth of
    the whole forward pass).
    """
    u_hw, v_hw = map_grid_uv(h, w, K_b33.device)
    row = ray_embedding_uv(u_hw[:1], v_hw[:1], K_b33.float(), d_model).unflatten(1, (-1, 4))  # [B, d/4, 4, 1, w]
    col = ray_embedding_uv(u_hw[:, :1], v_hw[:, :1], K_b33.float(), d_model).unflatten(1, (-1, 4))  # [B, d/4, 4, h, 1]
    pe = torch.cat([row[:, :, :2].expand(-1, -1, -1, h, -1), col[:, :, 2:].expand(-1, -1, -1, -1, w)], dim=2)
    return pe.flatten(1, 2)
