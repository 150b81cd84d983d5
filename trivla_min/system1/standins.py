"""Stand-ins for the frozen System 2 and 3, with their call signatures (tests and latency budgets only).

They carry no information about the task or the future: a policy trained on them learns from
its own encoders only. The interfaces they mimic are listed in trivla_min.system1.policy.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from trivla_min.core.images import to_unit_range


class RandomVideoFeatures(nn.Module):
    """Stand-in for System 3 with its call signature: fixed random features of the image.

    F_p = reshape(conv1x1(avgpool(s_0))) (B, T, C, H_p, W_p); a deterministic function of the
    image (so tests of determinism hold), with no knowledge of the future. Tests and latency
    budgets only: it carries no predictive information.
    """

    def __init__(self, frames: int, channels: int, size: int, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.frames, self.channels, self.size = frames, channels, size
        self.weight = nn.Parameter(torch.randn(frames * channels, 3, 1, 1, generator=g), requires_grad=False)

    @torch.no_grad()
    def features(self, image: torch.Tensor, instructions: list[str]) -> torch.Tensor:
        x = F.adaptive_avg_pool2d(to_unit_range(image), self.size)  # (B, 3, H_p, W_p)
        f = F.conv2d(x, self.weight)  # (B, T C, H_p, W_p)
        return f.view(image.shape[0], self.frames, self.channels, self.size, self.size)


class RandomVLM(nn.Module):
    """Stand-in for System 2 with its call signature: (Q_vl (B, N, D_vl), mask) from pooled pixels."""

    def __init__(self, tokens: int, width: int, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.tokens, self.width = tokens, width
        self.weight = nn.Parameter(torch.randn(2 * 3 * 16, tokens * width, generator=g) * 0.1, requires_grad=False)

    @torch.no_grad()
    def forward(self, static: torch.Tensor, wrist: torch.Tensor, instructions: list[str]) -> torch.Tensor:
        x = torch.cat([F.adaptive_avg_pool2d(to_unit_range(v), 4).flatten(1) for v in (static, wrist)], 1)
        q_vl = (x @ self.weight).view(static.shape[0], self.tokens, self.width)
        return q_vl, torch.ones(q_vl.shape[:2], dtype=torch.bool, device=q_vl.device)
