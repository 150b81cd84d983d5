"""System 1's action head: a flow-matching diffusion transformer (DiT), GR00T N1-style.

Token sequence and velocity (time convention in :mod:`trivla_min.system1.flow`)::

    z = [Q_s ; E_emb(x_tau)] + P                 (B, 1 + H, D)   Q_s state token, H = 10 actions
    c = MLP(sinusoid(1000 tau))                  (B, D)          flow-time embedding
    for each block j:  (cross-attention to the conditioning tokens when j is even, else self)
        z = z + g_a(c) * Attn(AdaLN(z, c), kv)   kv = [Q_vl ; Q_p] (cross) or z (self)
        z = z + g_f(c) * FF(AdaLN(z, c))
    v_theta(x_tau, tau | c) = D_emb(AdaLN(z, c)[:, 1:])      (B, H, D_a)

AdaLN(z, c) = LN(z) * (1 + scale(c)) + shift(c); the gates g(c) start at zero ("adaLN-Zero",
DiT), so every block starts as the identity. E_emb and D_emb (the action encoder/decoder) are
embodiment-specific, one pair per robot chosen by name ("sawyer": action 4), like the state
encoder that gives Q_s (trivla_min.system1.state_encoder; Q_s = None uses a learned "no state" token).
The conditioning tokens enter only through cross-attention keys and values, which do not change
between Euler steps: :meth:`DiTActionHead.condition` computes them once per chunk and
:meth:`DiTActionHead.sample` reuses them for all K steps (the AdaLN modulations of the K flow
times are computed together in one matmul too).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from trivla_min.core.attention import Attention
from trivla_min.core.config import Presets, check_positive
from trivla_min.core.embeddings import timestep_embedding
from trivla_min.system1 import flow

# The registry of robots: embodiment name -> (state_dim, action_dim). trivla_min.sim.env.EMBODIMENTS["sawyer"]
# has 4 and 4; another robot is one entry more (chapter 03 adds its 2-D toy: EMBODIMENT_DIMS["toy2d"] = (0, 2)).
EMBODIMENT_DIMS: dict[str, tuple[int, int]] = {"sawyer": (4, 4)}


@dataclass
class DiTConfig(Presets):
    """Sizes of the action head. GR00T N1 (paper preset): 16 blocks, width 1536, chunk 16."""

    width: int = 128  # D; on the 2-core CPU, one thread: width 192 x 4 blocks x 4 steps = 11.5 ms, so 128 for ~5 ms
    heads: int = 4  # attention heads (width / heads = 32 per head)
    blocks: int = 4  # alternating cross (even) / self (odd) blocks, GR00T's interleaving
    ff_mult: int = 4  # feed-forward hidden = ff_mult * width
    cond_dim: int = 128  # width of the conditioning tokens (projected to D if different)
    chunk: int = 10  # H: actions per chunk (TriVLA, VPP)
    euler_steps: int = 4  # K: Euler steps at inference (GR00T N1)
    embodiments: tuple[str, ...] = ("sawyer",)  # one encoder/decoder set per name
    time_scale: float = 1000.0  # sinusoid of 1000 tau, as diffusion timesteps
    dropout: float = 0.0

    PRESETS: ClassVar[dict] = {
        "tiny": dict(width=32, heads=2, blocks=2, cond_dim=32),
        "cpu": dict(),
        "paper": dict(width=1536, heads=32, blocks=16, cond_dim=1536, chunk=16),  # GR00T N1
    }

    def __post_init__(self):
        check_positive(self, "width", "heads", "blocks", "ff_mult", "cond_dim", "chunk", "euler_steps")
        if self.width % self.heads:
            raise ValueError(f"DiTConfig.width {self.width} is not divisible by heads {self.heads}")
        if not self.embodiments:
            raise ValueError("DiTConfig.embodiments is empty")
        unknown = [e for e in self.embodiments if e not in EMBODIMENT_DIMS]
        if unknown:
            raise ValueError(f"unknown embodiments {unknown}; known: {sorted(EMBODIMENT_DIMS)}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"DiTConfig.dropout must be in [0, 1), got {self.dropout}")


class DiTBlock(nn.Module):
    """AdaLN-Zero block: (cross- or self-) attention and feed-forward, both modulated by c."""

    def __init__(self, cfg: DiTConfig, cross: bool):
        super().__init__()
        d = cfg.width
        self.cross = cross
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False)
        self.attn = Attention(d, cfg.heads)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False)
        self.ff = nn.Sequential(nn.Linear(d, cfg.ff_mult * d), nn.GELU(), nn.Linear(cfg.ff_mult * d, d))
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, z, mod, kv=None, mask=None):
        """z (B, 1 + H, D); mod (B, 6, D): shift, scale, gate of attention and feed-forward."""
        s1, m1, g1, s2, m2, g2 = mod.unsqueeze(2).unbind(1)  # each (B, 1, D)
        h = self.norm1(z) * (1 + m1) + s1
        h = self.attn(h, kv=kv, mask=mask) if self.cross else self.attn(h)  # cross: cond's K, V (condition())
        z = z + g1 * self.drop(h)
        h = self.norm2(z) * (1 + m2) + s2
        return z + g2 * self.drop(self.ff(h))


class EmbodimentIO(nn.Module):
    """One robot's action encoder E_emb and decoder D_emb (Q_s comes from its state encoder,
    trivla_min.system1.state_encoder.StateEncoder, GR00T's category-specific MLP)."""

    def __init__(self, state_dim: int, action_dim: int, width: int):
        super().__init__()
        self.state_dim, self.action_dim = state_dim, action_dim
        self.encode = nn.Sequential(nn.Linear(action_dim, width), nn.SiLU(), nn.Linear(width, width))
        self.decode = nn.Linear(width, action_dim)


class DiTActionHead(nn.Module):
    """v_theta(x_tau, tau | Q_s, cond) for chunks (B, H, D_a); sampling with K Euler steps."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.width
        self.io = nn.ModuleDict({name: EmbodimentIO(*EMBODIMENT_DIMS[name], width=d) for name in cfg.embodiments})
        self.pos = nn.Parameter(torch.randn(1, 1 + cfg.chunk, d) * 0.02)  # state slot + H actions
        self.no_state = nn.Parameter(torch.zeros(1, 1, d))  # the state slot when Q_s is None
        self.time = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.cond_proj = nn.Linear(cfg.cond_dim, d) if cfg.cond_dim != d else nn.Identity()
        self.cond_norm = nn.LayerNorm(d)
        self.blocks = nn.ModuleList([DiTBlock(cfg, cross=(j % 2 == 0)) for j in range(cfg.blocks)])
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False)
        # All AdaLN modulations (6 per block + shift/scale of the final norm) in one matmul;
        # they depend on tau only, so sampling computes them for all K steps at once.
        self.ada = nn.Linear(d, (6 * cfg.blocks + 2) * d)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def _io(self, embodiment: str) -> EmbodimentIO:
        if embodiment not in self.io:
            raise KeyError(f"embodiment {embodiment!r} has no encoder/decoder here; known: {list(self.io)}")
        return self.io[embodiment]

    def condition(self, cond: torch.Tensor, mask: torch.Tensor | None = None) -> dict:
        """Cross-attention keys/values of cond (B, N, cond_dim), once per chunk (cached over K)."""
        if cond.dim() != 3 or cond.shape[-1] != self.cfg.cond_dim:
            raise ValueError(f"cond must be (B, N, {self.cfg.cond_dim}), got {tuple(cond.shape)}")
        ctx = self.cond_norm(self.cond_proj(cond))  # (B, N, D)
        kv = [blk.attn.project_kv(ctx) if blk.cross else None for blk in self.blocks]
        return {"kv": kv, "mask": mask}

    def velocity(
        self,
        x: torch.Tensor,
        tau: torch.Tensor,
        q_s: torch.Tensor | None,
        cache: dict,
        embodiment: str = "sawyer",
        mod: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """x (B, H, D_a), tau (B,), Q_s (B, 1, D) or None, cache from :meth:`condition` -> (B, H, D_a).

        ``mod``: precomputed :meth:`modulation` of tau (sampling computes all K at once)."""
        io = self._io(embodiment)
        if x.dim() != 3 or x.shape[1:] != (self.cfg.chunk, io.action_dim):
            raise ValueError(f"x must be (B, {self.cfg.chunk}, {io.action_dim}), got {tuple(x.shape)}")
        mod = self.modulation(tau) if mod is None else mod  # (B, 6 blocks + 2, D)
        if q_s is None:
            q_s = self.no_state.expand(x.shape[0], -1, -1)
        if q_s.shape != (x.shape[0], 1, self.cfg.width):
            raise ValueError(f"Q_s must be (B, 1, {self.cfg.width}) = ({x.shape[0]}, 1, ...), got {tuple(q_s.shape)}")
        z = torch.cat([q_s, io.encode(x)], dim=1) + self.pos  # (B, 1 + H, D)
        for j, (blk, kv) in enumerate(zip(self.blocks, cache["kv"])):
            z = blk(z, mod[:, 6 * j : 6 * j + 6], kv=kv, mask=cache["mask"])
        shift, scale = mod[:, -2:].unsqueeze(2).unbind(1)
        z = self.final_norm(z) * (1 + scale) + shift
        return io.decode(z[:, 1:])  # drop the state slot

    def modulation(self, tau: torch.Tensor) -> torch.Tensor:
        """tau (B,) -> every AdaLN shift/scale/gate (B, 6 blocks + 2, D), from c = MLP(sinusoid)."""
        c = self.time(timestep_embedding(tau, self.cfg.width, self.cfg.time_scale))  # (B, D)
        return self.ada(F.silu(c)).view(tau.shape[0], -1, self.cfg.width)

    def loss(
        self,
        actions: torch.Tensor,
        q_s: torch.Tensor | None,
        cond: torch.Tensor,
        cond_mask: torch.Tensor | None = None,
        action_mask: torch.Tensor | None = None,
        embodiment: str = "sawyer",
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        tau: torch.Tensor | None = None,
        denominator: float | torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Flow-matching loss on normalised chunks a (B, H, D_a) (see :mod:`trivla_min.system1.flow`).

        eps and tau are drawn from ``generator`` (on its device, then moved to the actions'
        device) unless given as ``noise`` (B, H, D_a) and ``tau`` (B,): data-parallel training
        draws them for the global batch and hands each rank its slice. ``denominator``: see
        :func:`trivla_min.system1.flow.flow_matching_loss`."""
        b, dev = actions.shape[0], actions.device
        eps = noise if noise is not None else _randn(actions.shape, generator, dev)
        tau = tau if tau is not None else flow.sample_tau(b, generator=generator, device=dev)
        eps, tau = eps.to(dev), tau.to(dev)
        x = flow.interpolate(actions, eps, tau)
        v = self.velocity(x, tau, q_s, self.condition(cond, cond_mask), embodiment)
        return flow.flow_matching_loss(v, actions, eps, action_mask, denominator)

    def initial_noise(self, batch: int, embodiment: str, generator: torch.Generator | None, device) -> torch.Tensor:
        """x at tau = 0: N(0, I) of shape (batch, H, D_a), drawn from ``generator`` (what
        :meth:`sample` draws when no noise is given)."""
        return _randn((batch, self.cfg.chunk, self._io(embodiment).action_dim), generator, device)

    @torch.no_grad()
    def sample(
        self,
        q_s: torch.Tensor | None,
        cond: torch.Tensor,
        cond_mask: torch.Tensor | None = None,
        embodiment: str = "sawyer",
        steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """K Euler steps from eps (B, H, D_a) at tau = 0 to a chunk at tau = 1 (normalised)."""
        b = cond.shape[0]
        if noise is None:
            noise = self.initial_noise(b, embodiment, generator, cond.device)
        noise = noise.to(cond.device)
        k = steps or self.cfg.euler_steps
        cache = self.condition(cond, cond_mask)  # keys/values computed once for all K steps
        grid = flow.euler_times(k, device=cond.device)[:-1]  # tau of each step: 0, 1/K, ..., (K-1)/K
        mods = self.modulation(grid.repeat_interleave(b)).view(k, b, -1, self.cfg.width)  # one matmul
        step = iter(range(k))

        def v(x, tau):
            return self.velocity(x, tau, q_s, cache, embodiment, mod=mods[next(step)])

        return flow.euler_integrate(v, noise, k)


def _randn(shape, generator: torch.Generator | None, device) -> torch.Tensor:
    """N(0, I) drawn on the generator's device (the policy's is a CPU generator, so one seed gives
    the same noise on every device), then moved to ``device``; a few hundred numbers per chunk."""
    gen_device = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=gen_device).to(device)
