"""Devices, number formats and data-parallel training: the runtime glue of the trainers.

Every command that trains, evaluates or benchmarks takes ``--device`` and ``--dtype``
(:func:`add_runtime_args`)::

    --device auto | cpu | cuda | cuda:N | mps      auto = cuda if present, else mps, else cpu
    --dtype  float32 | bfloat16                    bfloat16 = autocast (mixed precision)

``bfloat16`` runs matmuls and convolutions in bf16 under :func:`torch.autocast`; weights,
optimiser state, EMA and checkpoints stay float32 (so a checkpoint does not depend on the
number format it was trained in). Frozen Hugging Face sources may also be *loaded* in bf16
(:mod:`trivla_min.system1.sources`), since nothing updates them.

Data parallel training runs on PyTorch's own engine, ``torchrun`` + DistributedDataParallel::

    torchrun --standalone --nproc_per_node 8 -m trivla_min.system1.train --data D --out RUN --device cuda

torchrun sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT; :func:`init` joins the group
(NCCL on CUDA, gloo on the CPU). The recipe, chosen so that W processes reach the weights one
process reaches (tested with two CPU processes on gloo, tests/test_distributed.py):

- every rank draws the same global batch of B indices and the same flow noise (functions of
  (seed, step)); rank r loads and trains on rows [r B/W, (r + 1) B/W) only (:meth:`World.shard`);
- the loss is the rank's masked sum divided by (global element count) / W, so DDP's average
  of the W gradients is exactly the gradient of the global batch's mean;
- rank 0 alone writes config, metrics and checkpoints; the others wait at a barrier; every rank
  reads a partial checkpoint to resume, so a resumed W-process run equals an uninterrupted one.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
from dataclasses import dataclass

import torch

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def add_runtime_args(parser: argparse.ArgumentParser) -> None:
    """``--device`` and ``--dtype`` with the meanings of the module docstring."""
    parser.add_argument("--device", default="auto", help="auto (cuda, else mps, else cpu), cpu, cuda, cuda:N, mps")
    parser.add_argument("--dtype", default="float32", choices=sorted(DTYPES),
                        help="bfloat16 = autocast mixed precision; weights stay float32")  # fmt: skip


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """A torch.device from a ``--device`` value; a clear error if it is not there.

    Under torchrun, ``cuda`` means this process's GPU, ``cuda:LOCAL_RANK``."""
    if isinstance(name, torch.device):
        return name
    name = (name or "auto").strip().lower()
    if name == "auto":
        if torch.cuda.is_available():
            name = "cuda"
        elif getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            name = "mps"
        else:
            name = "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"--device {name!r} is not a device name (cpu, cuda, cuda:N, mps): {e}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"--device {name}: this torch ({torch.__version__}) sees no CUDA GPU; install a CUDA build "
                "of torch (docs/GPU.md, 'Setup with your own torch') or use --device cpu"
            )
        if dev.index is None:
            dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        if dev.index >= torch.cuda.device_count():
            raise ValueError(f"--device {dev}: only {torch.cuda.device_count()} CUDA device(s) visible")
    elif dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ValueError("--device mps: the MPS backend is not available here; use --device cpu")
    elif dev.type not in ("cpu", "cuda", "mps", "meta"):
        raise ValueError(f"--device {name}: unsupported device type {dev.type!r} (cpu, cuda, mps)")
    return dev


def resolve_dtype(name: str | torch.dtype) -> torch.dtype:
    if isinstance(name, torch.dtype):
        if name not in DTYPES.values():
            raise ValueError(f"--dtype must be one of {sorted(DTYPES)}, got {name}")
        return name
    if name not in DTYPES:
        raise ValueError(f"--dtype must be one of {sorted(DTYPES)}, got {name!r}")
    return DTYPES[name]


def autocast(device: torch.device | str, dtype: str | torch.dtype = "float32"):
    """The compute-precision context: nothing for float32, torch.autocast(bf16) for bfloat16."""
    dtype, device = resolve_dtype(dtype), torch.device(device)
    if dtype == torch.float32 or device.type == "meta":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def module_device(module, default: str = "cpu") -> torch.device:
    """The device of a module's first parameter or buffer (``default`` if it has none)."""
    for t in list(getattr(module, "parameters", lambda: [])()) + list(getattr(module, "buffers", lambda: [])()):
        return t.device
    return torch.device(default)


# ---------------------------------------------------------------------------------------------
# Data parallel
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class World:
    """This process's place among ``size`` data-parallel processes (size 1: no group)."""

    rank: int = 0
    size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shard(self, n: int) -> slice:
        """Rows of a global batch of ``n`` that this rank trains on (n must divide evenly)."""
        if n % self.size:
            raise ValueError(f"the global batch size {n} must be divisible by the number of processes {self.size}")
        per = n // self.size
        return slice(self.rank * per, (self.rank + 1) * per)

    def barrier(self) -> None:
        if self.size > 1:
            torch.distributed.barrier()

    def all_sum(self, x: torch.Tensor) -> torch.Tensor:
        """Sum of ``x`` over ranks (a copy; ``x`` itself for one process)."""
        if self.size == 1:
            return x
        y = x.detach().clone()
        torch.distributed.all_reduce(y, op=torch.distributed.ReduceOp.SUM)
        return y


def world() -> World:
    """The current World: the initialised process group's, else one process."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return World(torch.distributed.get_rank(), torch.distributed.get_world_size())
    return World()


def init(device: torch.device | None = None, timeout_min: float = 120.0) -> World:
    """Join the process group torchrun describes (WORLD_SIZE > 1), once; a World either way.

    NCCL when training on CUDA, gloo otherwise. The long timeout covers rank 0 building the
    condition cache while the others wait."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1 or torch.distributed.is_initialized():
        return world()
    if not torch.distributed.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this torch has no torch.distributed")
    backend = "nccl" if device is not None and torch.device(device).type == "cuda" else "gloo"
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.set_device(torch.device(device))
    torch.distributed.init_process_group(backend, timeout=datetime.timedelta(minutes=timeout_min))
    return world()


def wrap_ddp(model: torch.nn.Module, device: torch.device, w: World) -> torch.nn.Module:
    """DistributedDataParallel around ``model`` when there are several processes, else ``model``.

    ``find_unused_parameters``: parameters a variant does not use (e.g. the head's "no state"
    token) get no gradient, which DDP must be told about."""
    if w.size == 1:
        return model
    from torch.nn.parallel import DistributedDataParallel

    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids, find_unused_parameters=True)


def to_device(batch: dict, device: torch.device) -> dict:
    """A batch with its tensors moved to ``device`` (strings and lists stay)."""
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
