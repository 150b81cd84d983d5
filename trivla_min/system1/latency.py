"""The policy's latency per action chunk: what ``bench policy`` prints and the ablation records.

:class:`Timer` collects wall-clock durations per named section; it is attached to a policy from
outside (trivla_min.system1.deploy.DeployedPolicy: hooks on the encoders, the sources and the
head), so the model's code carries no timing. :func:`time_policy` times ``predict_action_chunk``
on a fixed random observation with a given number of torch threads (p50/p90/min of the chunk,
p50/p90 of each part: System 3, System 2, the instruction, the head), and counts the parameters
(policy, frozen System 2/3).
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict

import numpy as np
import torch
from torch import nn

from trivla_min.core.utils import percentiles_ms, torch_threads
from trivla_min.system1.policy import TriVLAPolicy


def _sync() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


class Timer:
    """Collects wall-clock durations (s) per named section while ``enabled``. A section runs from
    :meth:`begin` to :meth:`end` (or is a ``with`` :meth:`section`); CUDA is synchronised at both
    ends, since its kernels run asynchronously."""

    def __init__(self):
        self.enabled = False
        self.samples: dict[str, list[float]] = defaultdict(list)
        self._open: dict[str, float] = {}

    def begin(self, name: str) -> None:
        if self.enabled:
            _sync()
            self._open[name] = time.perf_counter()

    def end(self, name: str) -> None:
        t0 = self._open.pop(name, None)
        if t0 is not None and self.enabled:
            _sync()  # wait for the section's kernels before reading the clock
            self.samples[name].append(time.perf_counter() - t0)

    @contextlib.contextmanager
    def section(self, name: str):
        self.begin(name)
        yield
        self.end(name)

    def hook(self, module: nn.Module, name: str, begin: bool = True) -> None:
        """Time every call of ``module`` as section ``name`` (``begin=False``: only end it there)."""
        if begin:
            module.register_forward_pre_hook(lambda m, args: self.begin(name))
        module.register_forward_hook(lambda m, args, out: self.end(name))

    def clear(self) -> None:
        self.samples = defaultdict(list)
        self._open = {}


def time_policy(policy: TriVLAPolicy, threads: int, n: int, instruction: str = "open the drawer") -> dict:
    """Latency of ``predict_action_chunk`` on a fixed random observation: p50/p90/min of the
    chunk and p50/p90 of each part, rates, and parameter counts (policy, frozen System 2/3).
    Five untimed calls first (the first one's time is reported: it includes any tracing)."""
    s = policy.config.image_size
    rng = np.random.default_rng(0)
    obs = {
        "static": rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
        "state": rng.uniform(-1, 1, 4).astype(np.float32),
    }
    params = sum(p.numel() for p in policy.parameters())
    params_src = sum(p.numel() for src in policy.sources.values() for p in src.parameters())
    with torch_threads(threads), torch.no_grad():
        t0 = time.perf_counter()
        policy.predict_action_chunk(obs, instruction)  # traced inference (DeployedPolicy.set_tracing): the tracing
        first = time.perf_counter() - t0
        for _ in range(4):
            policy.predict_action_chunk(obs, instruction)
        policy.timer.clear()
        policy.timer.enabled = True
        for _ in range(n):
            policy.predict_action_chunk(obs, instruction)
        policy.timer.enabled = False
    parts = {k: percentiles_ms(v) for k, v in policy.timer.samples.items()}
    chunk = parts.pop("chunk")
    rate = 1000.0 / chunk["p50_ms"]
    steps = policy.config.n_action_steps
    return {
        "threads": threads,
        "chunk_p50_ms": chunk["p50_ms"],
        "chunk_p90_ms": chunk["p90_ms"],
        "chunk_min_ms": float(min(policy.timer.samples["chunk"]) * 1e3),  # least disturbed by other load
        "first_call_ms": first * 1e3,  # warm-up's first call: lazy setup, and the tracing when traced
        "traced": getattr(policy, "graphs", None) is not None,  # DeployedPolicy.set_tracing
        "chunk_rate_hz": rate,
        "action_rate_hz": rate * steps,
        "n_action_steps": steps,
        "parts_p50_ms": {k: v["p50_ms"] for k, v in parts.items()},
        "parts_p90_ms": {k: v["p90_ms"] for k, v in parts.items()},
        "policy_params": params,
        "frozen_params": params_src,
    }
