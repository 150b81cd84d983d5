"""The repository's image convention and its one augmentation.

Images travel as uint8 (B, 3, H, W) in [0, 255] (how the simulator renders them and how the
datasets store them) and enter every network as float in [-1, 1]:

    x = s / 127.5 - 1            to_unit_range(s)
    s = round((x + 1) * 127.5)   to_uint8(x)   (clamped to [-1, 1] first)

The augmentation is DrQ's random shift: replicate-pad by ``pad`` pixels and crop back at a
random integer offset in [0, 2 pad] per image (rows, columns).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def to_unit_range(images: torch.Tensor) -> torch.Tensor:
    """uint8 (..., 3, H, W) -> float32 in [-1, 1]."""
    if images.dtype != torch.uint8:
        raise TypeError(f"images must be uint8 (B, 3, H, W), got {images.dtype}")
    return images.float() / 127.5 - 1


def to_uint8(x: torch.Tensor) -> torch.Tensor:
    """float [-1, 1] -> uint8 [0, 255] (same layout)."""
    return ((x.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)


def shift_offsets(n: int, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """(n, 2) random (row, column) offsets in [0, 2 pad], drawn on the CPU generator."""
    return torch.randint(0, 2 * pad + 1, (n, 2), generator=generator)


def random_shift(
    x: torch.Tensor, pad: int, generator: torch.Generator | None = None, offsets: torch.Tensor | None = None
) -> torch.Tensor:
    """Shift each image (B, C, H, W) by a random integer offset (edge padding); float or uint8 in,
    same dtype out (uint8 stays exact: the offsets are integers).

    ``offsets`` (B, 2) (row, column) in [0, 2 pad]: given instead of drawn (data-parallel ranks
    take their slice of the global batch's draws; see :func:`shift_offsets`)."""
    if pad == 0:
        return x
    b, c, h, w = x.shape
    padded = F.pad(x.float() if x.dtype == torch.uint8 else x, (pad, pad, pad, pad), mode="replicate")
    off = (offsets if offsets is not None else shift_offsets(b, pad, generator)).to(x.device)
    rows = (off[:, 0:1] + torch.arange(h, device=x.device)).view(b, 1, h, 1).expand(b, c, h, w + 2 * pad)
    cols = (off[:, 1:2] + torch.arange(w, device=x.device)).view(b, 1, 1, w).expand(b, c, h, w)
    out = padded.gather(2, rows).gather(3, cols)
    return out.to(torch.uint8) if x.dtype == torch.uint8 else out
