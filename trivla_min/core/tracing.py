"""Traced inference: the fixed-shape tensor work of a model run as a frozen TorchScript graph.

At batch 1 on a CPU thread, System 1's head, System 2 and System 3 are small enough that
PyTorch's per-operator overhead (Python, dispatch, allocation) is a large share of their time.
``torch.jit.trace`` records the operators once; ``torch.jit.freeze`` folds the weights in as
constants. The graph then runs without Python in between and gives the same numbers (measured:
max |traced - eager| = 0 to 1e-6 on the shipped presets; docs/POLICY.md, "Traced inference").

:class:`TracedCall` wraps a module whose ``forward`` takes tensors (or None) only:

    fast = TracedCall(module, "system3")
    y = fast(x, ctx, mask)        # first call per input shape: trace, freeze, check, then run

A trace is specialised to the shapes, dtypes and devices it saw, and to Python control flow
(an ``if`` on a config value is fine, an ``if`` on tensor values is not), so one graph is kept
per input signature (the instruction's length changes the shapes of System 2 and System 3; an
MT10 evaluation makes a handful). The first call of each signature also runs the eager module
and compares: if the graphs differ by more than ``atol`` + ``rtol`` |eager|, or tracing fails,
the wrapper warns once and runs the eager module from then on, so a wrong graph never
silently replaces the model. Tracing costs 0.3 to 3 s per signature on the 2-core machine.

Only for inference: the graph holds no autograd, and weights are frozen into it, so a module
whose weights change afterwards (training) must not be traced (:meth:`TracedCall.reset` drops
the graphs).
"""

from __future__ import annotations

import warnings

import torch
from torch import nn


def _signature(args) -> tuple:
    return tuple(None if a is None else (tuple(a.shape), a.dtype, a.device.type) for a in args)


def _flat(out) -> list[torch.Tensor]:
    if isinstance(out, torch.Tensor):
        return [out]
    if isinstance(out, (tuple, list)):
        return [t for o in out for t in _flat(o)]
    if isinstance(out, dict):
        return [t for k in sorted(out) for t in _flat(out[k])]
    raise TypeError(f"traced modules must return tensors (or tuples/lists/dicts of them), got {type(out).__name__}")


class _Bound(nn.Module):
    """A :class:`TracedCall`'s eager call as a module whose forward takes the present tensors
    only (trace takes tensors; the None arguments of one signature are bound)."""

    def __init__(self, call, present: tuple[bool, ...]):
        super().__init__()
        self.module = call.module  # registered, so trace and freeze see its weights
        self.call, self.present = call, present

    def forward(self, *tensors):
        it = iter(tensors)
        return self.call._eager([next(it) if p else None for p in self.present])


class TracedCall:
    """Run ``module.method(*args)`` through one frozen trace per input signature (module docstring).

    ``names``: the method's parameter names for the tensor arguments, which are then passed by
    name (default: passed positionally); ``fixed``: non-tensor keyword arguments bound once (an
    embodiment name, a step count)."""

    def __init__(self, module: nn.Module, name: str, method: str = "forward", names: tuple[str, ...] | None = None,
                 atol: float = 1e-4, rtol: float = 1e-4, **fixed):  # fmt: skip
        self.module, self.name, self.method, self.names, self.fixed = module, name, method, names, fixed
        self.atol, self.rtol = atol, rtol
        self.graphs: dict[tuple, torch.jit.ScriptModule] = {}
        self.failed: str | None = None  # why tracing was given up (then the eager module runs)

    def reset(self) -> None:
        """Drop every graph (after the module's weights changed) and try tracing again."""
        self.graphs.clear()
        self.failed = None

    @torch.no_grad()
    def __call__(self, *args):
        if self.failed is not None:
            return self._eager(args)
        key = _signature(args)
        graph = self.graphs.get(key)
        tensors = [a for a in args if a is not None]
        if graph is not None:
            return graph(*tensors)
        eager = self._eager(args)
        try:
            graph = self._trace(args, tensors)
            got = graph(*tensors)
            self._check(eager, got)
        except Exception as e:  # any failure falls back to the eager module, said once
            self.failed = f"{type(e).__name__}: {e}"
            warnings.warn(f"traced {self.name}: {self.failed}; running it eagerly", RuntimeWarning, stacklevel=2)
            return eager
        self.graphs[key] = graph
        return got

    def _eager(self, args):
        # the class's method, bound: an instance may route its own attribute to this wrapper
        # (trivla_min.system1.deploy sends the Video Former's forward here while traced)
        fn = getattr(type(self.module), self.method).__get__(self.module)
        if self.names is None:
            return fn(*args, **self.fixed)
        if len(self.names) != len(args):
            raise TypeError(f"traced {self.name} takes tensor arguments {self.names}, got {len(args)}")
        return fn(**self.fixed, **dict(zip(self.names, args)))

    def _trace(self, args, tensors) -> torch.jit.ScriptModule:
        bound = _Bound(self, tuple(a is not None for a in args)).eval()
        with warnings.catch_warnings():  # TracerWarnings about Python ints from shapes: one graph per shape
            warnings.simplefilter("ignore")
            traced = torch.jit.trace(bound, tuple(tensors), check_trace=False)
            return torch.jit.freeze(traced)

    def _check(self, eager, got) -> None:
        a, b = _flat(eager), _flat(got)
        if len(a) != len(b):
            raise ValueError(f"the graph returns {len(b)} tensors, the module {len(a)}")
        for x, y in zip(a, b):
            if x.shape != y.shape or x.dtype != y.dtype:
                raise ValueError(f"the graph returns {y.dtype} {tuple(y.shape)}, the module {x.dtype} {tuple(x.shape)}")
            if x.is_floating_point() and not torch.allclose(x.float(), y.float(), atol=self.atol, rtol=self.rtol):
                raise ValueError(f"the graph differs from the module by {(x.float() - y.float()).abs().max():.3g}")
            if not x.is_floating_point() and not torch.equal(x, y):
                raise ValueError("the graph's integer/bool output differs from the module's")
