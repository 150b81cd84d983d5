"""Multi-head attention, the one block System 1's head, its Video Former and System 3 share::

    Attn(x, ctx) = W_o softmax(Q K^T / sqrt(d_h)) V,   Q = W_q x,  [K ; V] = W_kv ctx

x (B, N, D) attends to ctx (B, M, D_ctx) over ``heads`` heads of width d_h = D / heads; ctx = x
is self-attention. ``mask`` (B, M) bool, True = attend (padded instruction tokens are False).
System 2's LM is MiniLM's own BERT attention (Hugging Face ``transformers``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Attention(nn.Module):
    """:func:`Attn` above. ``kv`` may be precomputed (:meth:`project_kv`: the head's cross-attention
    keys and values, once per chunk for all K Euler steps). ``fused``: self-attention only, with
    W_q and W_kv as one matrix W_qkv (System 3's temporal attention, as its checkpoints hold it);
    ``bias``: of W_q and W_kv (W_o always has one)."""

    def __init__(self, width: int, heads: int, ctx_dim: int | None = None, bias: bool = True, fused: bool = False):
        super().__init__()
        self.heads = heads
        if fused:
            self.qkv = nn.Linear(width, 3 * width, bias=bias)
        else:
            self.q = nn.Linear(width, width, bias=bias)
            self.kv = nn.Linear(ctx_dim or width, 2 * width, bias=bias)
        self.out = nn.Linear(width, width)

    def _heads(self, y: torch.Tensor, parts: int) -> torch.Tensor:
        """(B, N, parts * D) -> (parts, B, heads, N, d_h)."""
        b, n, _ = y.shape
        return y.view(b, n, parts, self.heads, -1).permute(2, 0, 3, 1, 4)

    def project_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, M, D_ctx) -> K, V each (B, heads, M, d_h)."""
        k, v = self._heads(self.kv(ctx), 2)
        return k, v

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:  # fmt: skip
        """x (B, N, D), ctx (B, M, D_ctx) or None (= x), mask (B, M) bool or None -> (B, N, D)."""
        b, n, d = x.shape
        if hasattr(self, "qkv"):
            q, k, v = self._heads(self.qkv(x), 3)
        else:
            q = self.q(x).view(b, n, self.heads, -1).transpose(1, 2)  # (B, heads, N, d_h)
            k, v = kv if kv is not None else self.project_kv(x if ctx is None else ctx)
        attn_mask = None if mask is None else mask[:, None, None, :]  # (B, 1, 1, M)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return self.out(y.transpose(1, 2).reshape(b, n, d))
