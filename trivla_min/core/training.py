"""One training loop for the three systems, and what every trainer shares around it.

Each trainer (System 1 ``trivla-min train-policy``, System 2 ``train-vlm``, System 3
``train-video``) keeps only its model-specific step (``step_fn``: one optimiser step, returning
what it measured) and hands the rest to :func:`run_steps`:

- the learning rate of step i: :func:`warmup_cosine` (linear warm-up, cosine decay to
  ``floor`` x the peak; each trainer names its floor);
- the progress bar (tqdm; without a terminal it prints a line per log instead, so a log file of
  a long run shows its progress), the log cadence (after steps ``log_every``, 2 ``log_every``, ...
  and the last), partial checkpoints every ``save_every`` steps, and ``stop_at`` (stop after that
  step as a kill would: tests and chapters use it to show that resume is exact);
- train-or-load with one config check that names what differs (:func:`check_same_config`);
- the optimiser state as tensors in a safetensors checkpoint (:func:`optimizer_tensors`);
- the EMA of the weights through ``torch.optim.swa_utils.AveragedModel`` (:class:`EMA`).

Resume is bit-identical for all three: a partial checkpoint holds the weights, the optimiser
state and the step, and every random draw of a step is a function of (seed, step) (System 1 and
3) or of a random stream saved with the partial (System 2), so a run killed and restarted with
the same command ends with the weights of a run never interrupted (tests/test_policy.py,
test_video.py, test_vlm.py check it).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import torch
from torch.optim.swa_utils import AveragedModel

from trivla_min.core.checkpoints import dataset_fingerprint
from trivla_min.core.utils import JsonlLogger, atomic_write_bytes, json_dumps, progress, read_jsonl

# ---------------------------------------------------------------------------------------------
# Schedule
# ---------------------------------------------------------------------------------------------


def warmup_cosine(step: int, total: int, peak: float, warmup: int, floor: float = 0.0) -> float:
    """Learning rate of 0-based ``step``: linear warm-up over ``warmup`` steps to ``peak``, then
    cosine decay to ``floor * peak`` at ``total``."""
    if step < warmup:
        return peak * (step + 1) / warmup
    p = min(1.0, (step - warmup) / max(1, total - warmup))
    return peak * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * p)))


def set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    """Every parameter group at ``lr`` times its ``scale`` (1 unless the group sets one)."""
    for g in opt.param_groups:
        g["lr"] = lr * g.get("scale", 1.0)


# ---------------------------------------------------------------------------------------------
# Config check (train-or-load, resume)
# ---------------------------------------------------------------------------------------------


def config_differences(saved, current, prefix: str = "") -> list[str]:
    """Dotted paths where two JSON-like configs differ, each with both values."""
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for k in sorted(set(saved) | set(current), key=str):
            path = f"{prefix}.{k}" if prefix else str(k)
            if k not in saved:
                out.append(f"{path}: absent there, {current[k]!r} now")
            elif k not in current:
                out.append(f"{path}: {saved[k]!r} there, absent now")
            else:
                out += config_differences(saved[k], current[k], path)
        return out
    return [] if saved == current else [f"{prefix or 'config'}: {saved!r} there, {current!r} now"]


def trim_log(path, keep: Callable[[dict], bool]) -> int:
    """Rewrite the JSONL log ``path`` (atomically) with the rows ``keep`` accepts, before a resumed
    run appends to it: a run killed after its last checkpoint logged steps that the resumed run
    logs again, so each step is in the log once. A torn last line is dropped; returns the rows
    removed. Call it before the log is opened for appending."""
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        return 0
    rows = read_jsonl(path)
    kept = [r for r in rows if isinstance(r, dict) and keep(r)]
    text = "".join(json_dumps(r, sort_keys=True) + "\n" for r in kept)
    if text.encode() != path.read_bytes():
        atomic_write_bytes(path, text.encode())
    return len(rows) - len(kept)


class ResumedLog:
    """The JSONL log a (possibly resumed) run appends to: before its first row it drops the rows
    ``keep`` refuses (:func:`trim_log`), so a run that stops before logging leaves the file as it was."""

    def __init__(self, path, keep: Callable[[dict], bool]):
        from pathlib import Path

        self.path, self.keep, self._log = Path(path), keep, None

    def log(self, **row) -> None:

        if self._log is None:
            trim_log(self.path, self.keep)
            self._log = JsonlLogger(self.path)
        self._log.log(**row)

    def close(self) -> None:
        if self._log is not None:
            self._log.close()


def data_fingerprint(data) -> str:
    """The dataset's fingerprint (sha256 of its index.json, which lists every episode with its
    arrays' sha256): recorded in every checkpoint of a run, checked on resume and train-or-load."""
    from pathlib import Path

    if not (Path(data) / "index.json").is_file():
        raise FileNotFoundError(f"--data {data}: no index.json there (not a complete dataset)")
    return dataset_fingerprint(data)


def check_same_data(extra: dict, data, where, what: str, record) -> str:
    """Refuse ``where``, holding ``what`` whose checkpoint ``record`` has ``extra``, if it was
    trained on other data than ``data`` (a dataset regenerated at the same path, another --data):
    a resume would mix the two datasets, a train-or-load would return a model of the other one.
    A record without a fingerprint (written before they were recorded) gets a warning. Returns
    ``data``'s fingerprint."""
    import sys

    fingerprint, now = extra.get("data_fingerprint"), data_fingerprint(data)
    if fingerprint is None:
        print(f"warning: {record} records no dataset fingerprint (written before they were recorded): it "
              f"cannot be checked that it was trained on {data}", file=sys.stderr)  # fmt: skip
    elif fingerprint != now:
        raise ValueError(
            f"{where} holds {what} trained on other data than --data {data} (its index.json sha256 is {now[:12]}, "
            f"the run's {fingerprint[:12]}, from {extra.get('data')}): the dataset was regenerated or is another "
            "one; choose a new --out, or give the dataset it was trained on"
        )
    return now


def check_same_config(saved: dict, current: dict, where, what: str) -> None:
    """Raise ValueError naming the differences if ``where`` holds ``what`` made with another config."""
    diff = config_differences(saved, current)
    if diff:
        shown = "; ".join(diff[:6]) + (f"; and {len(diff) - 6} more" if len(diff) > 6 else "")
        raise ValueError(f"{where} holds {what} with a different config ({shown}); choose a new --out")


# ---------------------------------------------------------------------------------------------
# Optimiser state as tensors (safetensors holds tensors only)
# ---------------------------------------------------------------------------------------------


def optimizer_tensors(opt: torch.optim.Optimizer, prefix: str = "opt.") -> dict[str, torch.Tensor]:
    """The optimiser's per-parameter state as ``{prefix}{index}.{key}`` tensors (scalars as 0-d)."""
    out = {}
    for i, st in opt.state_dict()["state"].items():
        for k, v in st.items():
            out[f"{prefix}{i}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def load_optimizer_tensors(opt: torch.optim.Optimizer, tensors: dict, prefix: str = "opt.") -> None:
    """Inverse of :func:`optimizer_tensors` (other keys of ``tensors`` are ignored)."""
    sd = opt.state_dict()
    state: dict = {}
    for name, v in tensors.items():
        if name.startswith(prefix):
            i, k = name[len(prefix) :].split(".", 1)
            state.setdefault(int(i), {})[k] = v
    sd["state"] = state
    opt.load_state_dict(sd)


# ---------------------------------------------------------------------------------------------
# EMA of the weights
# ---------------------------------------------------------------------------------------------


class EMA:
    """Exponential moving average of a module's parameters and floating buffers, through
    ``torch.optim.swa_utils.AveragedModel`` (other buffers are copied). It starts at the module's
    weights when built; after optimiser step s (0-based) it is updated with decay
    ``min(decay, (1 + s) / (10 + s))``, so early weights fade fast.

    Build it before attaching anything that must not be copied (AveragedModel deep-copies)."""

    def __init__(self, module: torch.nn.Module, decay: float):
        self.decay = decay
        self.step = 0  # optimiser steps averaged so far (a Python int: the weights may be on any device)

        @torch.no_grad()
        def average(ema: list[torch.Tensor], new: list[torch.Tensor], n_averaged: torch.Tensor) -> None:
            s = self.step  # the optimiser step just taken (0-based)
            d = min(self.decay, (1 + s) / (10 + s))
            if ema[0].is_floating_point():
                torch._foreach_mul_(ema, d)
                torch._foreach_add_(ema, new, alpha=1 - d)
            else:
                torch._foreach_copy_(ema, new)

        self.model = AveragedModel(module, multi_avg_fn=average, use_buffers=True)
        self.model.update_parameters(module)  # update 0: the starting weights

    def update(self, module: torch.nn.Module) -> None:
        """Average in the weights after one more optimiser step."""
        self.model.update_parameters(module)
        self.step += 1

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The averaged weights, keyed as the module's own state dict."""
        return self.model.module.state_dict()

    def load_state_dict(self, sd: dict, steps: int) -> None:
        """Restore the average after ``steps`` optimiser steps (for the decay's warm-up)."""
        self.model.module.load_state_dict(sd)
        self.model.n_averaged.fill_(steps + 1)  # > 0: the next update averages, never copies
        self.step = steps


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------


def run_steps(
    start: int,
    total: int,
    step_fn: Callable[[int], dict],
    *,
    desc: str,
    log_every: int,
    on_log: Callable[[int, list[dict], float], None] | None = None,
    save_every: int | None = None,
    save: Callable[[int], None] | None = None,
    stop_at: int | None = None,
    show: bool = True,
) -> bool:
    """Run 0-based steps ``start .. total - 1``; True when all ran, False when ``stop_at`` stopped it.

    ``step_fn(i)``: one optimiser step, returning what it measured ({name: float}). After steps
    ``log_every``, 2 ``log_every``, ... and the last: ``on_log(done, rows, steps_per_s)`` with the
    rows since the previous log. Every ``save_every`` steps (except the last): ``save(done)``.
    ``show``: a progress bar on a terminal (``TRIVLA_PROGRESS=1`` forces it); False on the
    non-main ranks of a data-parallel run."""
    bar = progress(range(start, total), total=total - start, desc=desc, disable=None if show else True)
    rows: list[dict] = []
    t_log = time.perf_counter()
    for i in bar:
        rows.append(step_fn(i))
        done = i + 1
        if done % log_every == 0 or done == total:
            rate = len(rows) / max(1e-9, time.perf_counter() - t_log)
            if on_log is not None:
                on_log(done, rows, rate)
            if show and "loss" in rows[-1]:
                bar.set_postfix(loss=f"{rows[-1]['loss']:.4f}")
            rows, t_log = [], time.perf_counter()
        if save is not None and save_every and done % save_every == 0 and done < total:
            save(done)
        if stop_at is not None and done >= stop_at and done < total:
            return False
    return True


def live_bar(show: bool) -> bool:
    """Whether :func:`run_steps` draws a live bar (else the trainer prints a line per log)."""
    import os
    import sys

    return show and (sys.stderr.isatty() or os.environ.get("TRIVLA_PROGRESS") == "1")
