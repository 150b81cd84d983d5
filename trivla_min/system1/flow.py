"""Flow matching for action chunks: the one time convention of this package.

Convention (GR00T N1's; stated here once, tested in tests/test_flow.py)::

    tau in [0, 1]           flow time; tau = 0 is pure noise, tau = 1 is clean data
    x_tau = (1 - tau) eps + tau a         eps ~ N(0, I), a = the (normalised) action chunk
    v*(x_tau, tau) = d x_tau / d tau = a - eps        the target velocity
    L = E_{tau, eps} || v_theta(x_tau, tau | c) - (a - eps) ||^2
    tau = (s - u) / s,  u ~ Beta(1.5, 1),  s = 0.999       (more weight near the noisy end)
    inference: x_0 = eps, x_{k+1} = x_k + (1/K) v_theta(x_k, k/K | c),  k = 0..K-1  ->  x_K ~ a

Other libraries run time the other way (openpi and LeRobot's pi0: tau = 1 is noise); code
ported from them must flip tau -> 1 - tau and the sign of the velocity.

Shapes: ``a``, ``eps``, ``x`` are (B, H, D_a) for a chunk of H actions of D_a dimensions
(any trailing shape works); ``tau`` is (B,).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

BETA_ALPHA = 1.5  # GR00T N1: Beta(1.5, 1) over u, so tau leans to the noisy end (the second parameter is
# fixed at 1: sample_tau draws Beta(a, 1) by inversion, which needs it)
NOISE_S = 0.999  # GR00T N1's ``noise_s``: tau never reaches exactly 1 in training


def _expand(tau: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B,) -> (B, 1, ..., 1) broadcastable against ``like`` (B, ...)."""
    if tau.dim() != 1 or tau.shape[0] != like.shape[0]:
        raise ValueError(f"tau must have shape (B,) = ({like.shape[0]},), got {tuple(tau.shape)}")
    return tau.reshape(-1, *([1] * (like.dim() - 1))).to(like.dtype)


def sample_tau(n: int, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
    """(n,) flow times tau = (s - u) / s with u ~ Beta(1.5, 1), clamped to [0, 1].

    Drawn on the generator's device (the policy keeps a CPU generator, so a seed gives the same
    draws on every device), then moved to ``device``."""
    # Beta(a, 1) by inversion: u = U^(1/a) for U ~ Uniform(0, 1) (its CDF is u^a).
    uniform = torch.rand(n, generator=generator, device=generator.device if generator is not None else None)
    uniform = uniform.to(device) if device is not None else uniform
    u = uniform ** (1.0 / BETA_ALPHA)
    return ((NOISE_S - u) / NOISE_S).clamp(0.0, 1.0)


def interpolate(a: torch.Tensor, eps: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """x_tau = (1 - tau) eps + tau a; tau (B,), a and eps (B, ...)."""
    if a.shape != eps.shape:
        raise ValueError(f"a and eps must have the same shape, got {tuple(a.shape)} and {tuple(eps.shape)}")
    t = _expand(tau, a)
    return (1 - t) * eps + t * a


def target_velocity(a: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """v* = a - eps, the time derivative of :func:`interpolate` (constant along the path)."""
    return a - eps


def flow_matching_loss(
    v_pred: torch.Tensor,
    a: torch.Tensor,
    eps: torch.Tensor,
    mask: torch.Tensor | None = None,
    denominator: float | torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean squared error between v_pred and a - eps over (B, H, D_a).

    ``mask`` (B, H) bool drops padded chunk steps (past the end of an episode) from the mean.
    ``denominator``: divide the (masked) sum by this instead of its own element count. Data
    parallel training passes (elements of the global batch) / world size, so that the average of
    the ranks' gradients is exactly the gradient of the global batch's mean
    (:mod:`trivla_min.core.distributed`).
    """
    err = (v_pred - target_velocity(a, eps)) ** 2  # (B, H, D_a)
    if mask is None:
        return err.mean() if denominator is None else err.sum() / denominator
    if mask.shape != err.shape[:2]:
        raise ValueError(f"mask must have shape {tuple(err.shape[:2])}, got {tuple(mask.shape)}")
    m = mask.to(err.dtype).unsqueeze(-1).expand_as(err)
    return (err * m).sum() / (m.sum().clamp_min(1.0) if denominator is None else denominator)


def euler_times(steps: int, device=None) -> torch.Tensor:
    """The K + 1 grid points 0, 1/K, ..., 1 of the Euler integrator (on ``device``)."""
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"the number of Euler steps K must be a positive int, got {steps!r}")
    return torch.linspace(0.0, 1.0, steps + 1, device=device)


def euler_integrate(
    velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x0: torch.Tensor, steps: int
) -> torch.Tensor:
    """Integrate dx/dtau = velocity(x, tau) from tau = 0 (x0 = noise) to tau = 1 in K steps.

    ``velocity(x, tau)`` takes x (B, ...) and tau (B,) and returns (B, ...). Exact for a
    velocity field that is constant in x and tau (tested).
    """
    grid = [k / steps for k in range(steps + 1)]  # Python floats: no device sync per step
    x = x0
    for k in range(steps):
        tau = torch.full((x.shape[0],), grid[k], dtype=x.dtype, device=x.device)
        x = x + (grid[k + 1] - grid[k]) * velocity(x, tau)
    return x
