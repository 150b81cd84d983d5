"""Embodiment-specific state encoders (GR00T N1): robot state q_t -> one token Q_s.

    Q_s = W_2 GELU(W_1 q_t + c_1) + c_2       (B, S_e) -> (B, 1, D)

One MLP per embodiment e, chosen by name, because robots differ in what their state vector holds
(S_e numbers with different meanings); everything after Q_s is shared. GR00T N1 calls these
category-specific MLPs. The state is proprioception only (for the MetaWorld Sawyer: hand xyz and
gripper opening, min-max normalised to [-1, 1] by the dataset); object poses never enter.

    enc = StateEncoder(width=384)                  # {"sawyer": 4} by default
    q_s = enc(state, "sawyer")                     # (B, 4) -> (B, 1, 384)
"""

from __future__ import annotations

import torch
from torch import nn

from trivla_min.sim.embodiment import EMBODIMENTS


def default_embodiments() -> dict[str, int]:
    """Embodiment name -> state dimension, from trivla_min.sim.embodiment (the Sawyer: 4)."""
    return {name: e.state_dim for name, e in EMBODIMENTS.items()}


class StateEncoder(nn.Module):
    """A ModuleDict of 2-layer MLPs, one per embodiment; see the module docstring."""

    def __init__(self, width: int, embodiments: dict[str, int] | None = None, hidden: int | None = None):
        super().__init__()
        embodiments = dict(default_embodiments() if embodiments is None else embodiments)
        if not embodiments:
            raise ValueError("StateEncoder needs at least one embodiment")
        for name, dim in embodiments.items():
            if not isinstance(dim, int) or dim < 1:
                raise ValueError(f"embodiment {name!r}: state dimension must be a positive int, got {dim!r}")
        if width < 1:
            raise ValueError(f"width must be positive, got {width}")
        self.width = width
        self.state_dims = embodiments
        hidden = hidden or width
        self.mlps = nn.ModuleDict(
            {name: nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, width))
             for name, dim in embodiments.items()}
        )  # fmt: skip

    def forward(self, state: torch.Tensor, embodiment: str) -> torch.Tensor:
        """(B, S_e) float state of one embodiment -> Q_s (B, 1, D)."""
        if embodiment not in self.mlps:
            raise KeyError(f"unknown embodiment {embodiment!r}; this encoder knows {sorted(self.mlps)}")
        dim = self.state_dims[embodiment]
        if state.ndim != 2 or state.shape[-1] != dim:
            raise ValueError(f"{embodiment} state must be (B, {dim}), got {tuple(state.shape)}")
        return self.mlps[embodiment](state.float()).unsqueeze(1)
