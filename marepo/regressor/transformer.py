"""The marepo transformer: LoFTR encoder layers (self-attention, linear attention) in groups with the
"re-attention" residual, emitting the tokens after each group for the coarse-to-fine losses
(docs/reference.md, 2.2)."""

from __future__ import annotations

import torch
from torch import nn

from marepo.regressor.attention import linear_attention


class EncoderLayer(nn.Module):
    """``x + LN2(W2 relu(W1 [x, LN1(W_merge attn(W_q x, W_k x, W_v x))]))``; all projections bias-free."""

    def __init__(self, d_model: int, nhead: int):
        super().__init__()
        if d_model % nhead:
            raise ValueError(f"d_model ({d_model}) must be divisible by nhead ({nhead})")
        self.nhead, self.dim = nhead, d_model // nhead
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * d_model, 2 * d_model, bias=False), nn.ReLU(True),
                                 nn.Linear(2 * d_model, d_model, bias=False))
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x_blc: torch.Tensor, mask_bl: torch.Tensor | None = None) -> torch.Tensor:
        b = x_blc.size(0)
        q = self.q_proj(x_blc).view(b, -1, self.nhead, self.dim)
        k = self.k_proj(x_blc).view(b, -1, self.nhead, self.dim)
        v = self.v_proj(x_blc).view(b, -1, self.nhead, self.dim)
        message = linear_attention(q, k, v, q_mask_bl=mask_bl, kv_mask_bs=mask_bl)
        message = self.norm1(self.merge(message.reshape(b, -1, self.nhead * self.dim)))
        message = self.norm2(self.mlp(torch.cat([x_blc, message], dim=2)))
        return x_blc + message


class ReAttentionTransformer(nn.Module):
    """``nlayers`` encoder layers in ``groups`` equal groups; each group's input is added to its output.

    Parameters are xavier-uniform initialised (every >= 2-D tensor), as the reference does for this
    module only.
    """

    def __init__(self, d_model: int, nhead: int, nlayers: int, groups: int):
        super().__init__()
        if groups < 1 or nlayers % groups:
            raise ValueError(f"nlayers ({nlayers}) must be a positive multiple of groups ({groups})")
        self.group_size = nlayers // groups
        self.layers = nn.ModuleList(EncoderLayer(d_model, nhead) for _ in range(nlayers))
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, x_blc: torch.Tensor, mask_bl: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Tokens after each group (coarse to fine); the last entry is the final output."""
        outputs = []
        skip = x_blc
        for i, layer in enumerate(self.layers):
            x_blc = layer(x_blc, mask_bl)
            if (i + 1) % self.group_size == 0:
                x_blc = skip + x_blc
                skip = x_blc
                outputs.append(x_blc)
        return outputs
