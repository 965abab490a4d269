"""LoFTR-style linear attention (Katharopoulos et al.): ``phi(z) = elu(z) + 1`` (docs/reference.md, 2.2).

``out_l = phi(Q_l) . sum_s phi(K_s) V_s^T / (phi(Q_l) . sum_s phi(K_s) + eps)``, with ``V`` divided by
the token count S before the sums and the result multiplied by S again (keeps fp16 sums in range).
Masks zero the rows of ``phi(Q)`` (queries) and of ``phi(K)`` and ``V`` (keys/values).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

ATTENTION_EPS = 1e-6


def elu_feature_map(x: torch.Tensor) -> torch.Tensor:
    return F.elu(x).add_(1)


def _masked_features(q_blhd, k_bshd, v_bshd, q_mask_bl, kv_mask_bs):
    Q = elu_feature_map(q_blhd)
    K = elu_feature_map(k_bshd)
    if q_mask_bl is not None:
        Q = Q * q_mask_bl[:, :, None, None]
    if kv_mask_bs is not None:
        K = K * kv_mask_bs[:, :, None, None]
        v_bshd = v_bshd * kv_mask_bs[:, :, None, None]
    return Q, K, v_bshd


def linear_attention(q_blhd: torch.Tensor, k_bshd: torch.Tensor, v_bshd: torch.Tensor,
                     q_mask_bl: torch.Tensor | None = None, kv_mask_bs: torch.Tensor | None = None,
                     eps: float = ATTENTION_EPS) -> torch.Tensor:
    """Linear attention ``[B, L, H, D]`` of queries ``[B, L, H, D]`` over keys/values ``[B, S, H, D]``.

    Masks are ``[B, L]`` / ``[B, S]`` (bool or 0/1). The key sum ``sum_s phi(K_s)`` rides along as one
    more column of ``KV``, so ``Q . KV`` and the per-row normaliser ``Q . sum_s phi(K_s)`` come out of one
    batched product over the queries (the reference's single 3-operand einsum runs as a slow batched
    path at B > 1 on CPU; two products read ``Q`` twice). Equal to the reference up to float rounding.
    """
    Q, K, V = _masked_features(q_blhd, k_bshd, v_bshd, q_mask_bl, kv_mask_bs)
    s = V.size(1)
    KV = torch.einsum("nshd,nshv->nhdv", K, V / s)
    KVz = torch.cat([KV, K.sum(dim=1).unsqueeze(-1)], dim=-1)  # [N, H, D, V + 1]
    out = torch.einsum("nlhd,nhdv->nlhv", Q, KVz)
    Z = out[..., -1:].add(eps).reciprocal_()
    return out[..., :-1].mul(Z).mul_(s)


def linear_attention_reference(q_blhd: torch.Tensor, k_bshd: torch.Tensor, v_bshd: torch.Tensor,
                               q_mask_bl: torch.Tensor | None = None, kv_mask_bs: torch.Tensor | None = None,
                               eps: float = ATTENTION_EPS) -> torch.Tensor:
    """The reference's formulation (one 3-operand einsum); kept as the oracle for
    :func:`linear_attention` in tests and the benchmark."""
    Q, K, V = _masked_features(q_blhd, k_bshd, v_bshd, q_mask_bl, kv_mask_bs)
    s = V.size(1)
    V = V / s
    KV = torch.einsum("nshd,nshv->nhdv", K, V)
    Z = 1 / (torch.einsum("nlhd,nhd->nlh", Q, K.sum(dim=1)) + eps)
    return torch.einsum("nlhd,nhdv,nlh->nlhv", Q, KV, Z) * s
