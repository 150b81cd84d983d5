"""System 1's Video Former (VPP): compress System 3's predictive features F_p into tokens Q_p.

Given F_p^static, F_p^wrist (B, T, C, H_p, W_p) each, and learnable queries Q (T, L, D)::

    X_i = [W F_p^static[i] + E_static ; W F_p^wrist[i] + E_wrist]   (B, 2 H_p W_p, D) tokens of frame i
    for each layer:
        Q[i] = Q[i] + Attn_spatial(Q[i], keys/values = [X_i ; Q[i]])     per frame i, as VPP does
        Q[:, l] = Q[:, l] + Attn_temporal(Q[:, l] + P_time)           per query index l, over T frames
        Q = Q + FF(Q)
    Q_p = W_out LN(Q) flattened                                      (B, T * L, D_out)

W_out projects to the policy's conditioning width D_out when it differs from the Video
Former's own D (the paper preset: VPP's width 384 feeding GR00T's 1536); otherwise it is the
identity.

All sublayers are pre-LayerNorm residual blocks. The spatial attention of each frame's queries
sees only that frame's tokens of both views (plus the queries themselves); mixing across time
happens in the temporal attention. VPP: width 384, 6 layers, 16 frames x 14 queries.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from trivla_min.core.attention import Attention
from trivla_min.core.config import Presets, check_positive


@dataclass
class VideoFormerConfig(Presets):
    """Sizes of the Video Former (VPP's in the paper preset)."""

    feature_channels: int = 64  # C of F_p (sum of the collected up-block widths of System 3)
    feature_size: int = 8  # H_p = W_p of F_p
    frames: int = 4  # T: predicted frames whose features are used
    queries: int = 4  # L: queries per frame
    width: int = 128  # D
    heads: int = 4
    layers: int = 2  # 2-core CPU, one thread: 4 layers x 8 frames x 4 queries = 7.8 ms; 2 x 4 for ~3 ms
    views: int = 2  # static + wrist
    ff_mult: int = 4
    out_dim: int | None = None  # width of Q_p: the policy's D (None: the Video Former's own width)

    PRESETS: ClassVar[dict] = {
        "tiny": dict(feature_channels=8, feature_size=4, frames=2, queries=2, width=32, heads=2, layers=1),
        "cpu": dict(),
        "paper": dict(feature_channels=2560, feature_size=16, frames=16, queries=14, width=384, heads=8, layers=6),
    }

    def __post_init__(self):
        if self.out_dim is None:
            self.out_dim = self.width
        names = ("feature_channels", "feature_size", "frames", "queries", "width", "heads", "layers", "views")
        check_positive(self, *names, "ff_mult", "out_dim")
        if self.width % self.heads:
            raise ValueError(f"VideoFormerConfig.width {self.width} is not divisible by heads {self.heads}")


class VideoFormerLayer(nn.Module):
    def __init__(self, cfg: VideoFormerConfig):
        super().__init__()
        d = cfg.width
        self.norm_q = nn.LayerNorm(d)
        self.norm_x = nn.LayerNorm(d)
        self.spatial = Attention(d, cfg.heads)
        self.norm_t = nn.LayerNorm(d)
        self.temporal = Attention(d, cfg.heads)
        self.norm_f = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, cfg.ff_mult * d), nn.GELU(), nn.Linear(cfg.ff_mult * d, d))

    def forward(self, q: torch.Tensor, x: torch.Tensor, time_pos: torch.Tensor) -> torch.Tensor:
        """q (B, T, L, D) queries, x (B, T, N, D) frame tokens of both views, time_pos (1, T, 1, D)."""
        b, t, nq, d = q.shape
        qs = self.norm_q(q).reshape(b * t, nq, d)
        ctx = torch.cat([self.norm_x(x).reshape(b * t, -1, d), qs], dim=1)  # keys/values = [X_i ; Q[i]]
        q = q + self.spatial(qs, ctx).view(b, t, nq, d)
        qt = (self.norm_t(q) + time_pos).transpose(1, 2).reshape(b * nq, t, d)  # per query index, over T
        q = q + self.temporal(qt, qt).view(b, nq, t, d).transpose(1, 2)
        return q + self.ff(self.norm_f(q))


class VideoFormer(nn.Module):
    """(F_p^static, F_p^wrist) each (B, T, C, H_p, W_p) -> Q_p (B, T * L, D_out)."""

    def __init__(self, cfg: VideoFormerConfig):
        super().__init__()
        self.cfg = cfg
        d, n = cfg.width, cfg.feature_size * cfg.feature_size
        self.proj = nn.Linear(cfg.feature_channels, d)
        self.space_pos = nn.Parameter(torch.randn(1, 1, cfg.views * n, d) * 0.02)  # view + position
        self.time_pos = nn.Parameter(torch.randn(1, cfg.frames, 1, d) * 0.02)
        self.queries = nn.Parameter(torch.randn(1, cfg.frames, cfg.queries, d) * 0.02)  # Q[T, L, D]
        self.layers = nn.ModuleList([VideoFormerLayer(cfg) for _ in range(cfg.layers)])
        self.norm = nn.LayerNorm(d)
        self.out = nn.Identity() if cfg.out_dim == d else nn.Linear(d, cfg.out_dim)

    def _check(self, f: torch.Tensor, name: str) -> None:
        c = self.cfg
        want = (c.frames, c.feature_channels, c.feature_size, c.feature_size)
        if f.dim() != 5 or tuple(f.shape[1:]) != want:
            raise ValueError(f"F_p^{name} must be (B, {', '.join(map(str, want))}), got {tuple(f.shape)}")

    def forward(self, *views: torch.Tensor) -> torch.Tensor:
        if len(views) != self.cfg.views:
            raise ValueError(f"expected {self.cfg.views} views of F_p, got {len(views)}")
        tokens = []
        for i, f in enumerate(views):
            self._check(f, ("static", "wrist", "view2", "view3")[min(i, 3)])
            b, t = f.shape[:2]
            tokens.append(f.flatten(3).transpose(2, 3))  # (B, T, H_p W_p, C)
        x = self.proj(torch.cat(tokens, dim=2).float()) + self.space_pos  # (B, T, V H_p W_p, D)
        q = self.queries.expand(b, -1, -1, -1)  # (B, T, L, D)
        for layer in self.layers:
            q = layer(q, x, self.time_pos)
        return self.out(self.norm(q)).reshape(b, -1, self.cfg.out_dim)  # (B, T * L, D_out)
