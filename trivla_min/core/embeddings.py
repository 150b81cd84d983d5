"""The sinusoidal timestep embedding shared by the action head (flow time tau) and the video
model (noise time t): the transformer's positional code evaluated at ``scale * t``."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def timestep_embedding(t: torch.Tensor, dim: int, scale: float = 1000.0) -> torch.Tensor:
    """(B,) times in [0, 1] -> (B, dim): [cos(scale t w_i), sin(scale t w_i)], w_i = 10000^(-i / half)
    (an odd ``dim`` gets one zero column)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = scale * t.float()[:, None] * freqs[None]  # (B, half)
    return F.pad(torch.cat([torch.cos(args), torch.sin(args)], dim=-1), (0, dim % 2))
