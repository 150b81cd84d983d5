"""Train System 1 (the policy) by flow matching on demonstration windows.

    trivla-min train-policy --data data/mt10_30n --preset cpu --out runs/policy_only
    trivla-min train-policy --data data/mt10_30n --preset cpu --out runs/p10 --fraction 0.1
    trivla-min train-policy --data data/mt10_dev --variant s3 --video runs/video_cpu --out runs/s3
    trivla-min train-policy --data data/mt10_dev --variant s2s3 --video runs/video_cpu --vlm runs/vlm_cpu \
        --out runs/s2s3

Recipe: AdamW, linear warm-up then cosine decay of the learning rate, gradient clipping, an
exponential moving average (EMA) of the weights that is what gets saved for evaluation.

Run directory (everything data, nothing pickled)::

    RUN/config.json            resolved policy + training config (written at the start)
    RUN/metrics.jsonl          one row per log interval: step, loss, lr, seconds, steps/s
    RUN/train_state.{json,safetensors}   partial checkpoint (raw + EMA weights, AdamW moments),
                               written atomically every ``save_every`` steps: rerun the same
                               command to resume
    RUN/model.{json,safetensors}         the finished EMA policy with its config and the
                               dataset's normalisation statistics (Normalizer.to_dict)

Train-or-load: if RUN holds a finished model with the same configs, nothing is trained. Batch
indices and flow noise of step i are functions of (seed, i), so a resumed run draws the same
batches as an uninterrupted one.

Frozen System 2/3 outputs can be cached per training frame (``condition_cache``): a directory
of arrays F_p_static, F_p_wrist, Q_vl indexed like the DemoWindows, built once with
:func:`build_condition_cache` from the attached sources; the policy then reads them from the
batch and never runs System 2/3 while training. ``--video`` / ``--vlm`` (:func:`train_with_sources`)
load the frozen runs, size the Video Former from them, build or reuse ``RUN/condition_cache``
and record the runs in ``model.json``'s ``extra["sources"]`` for evaluation.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import ClassVar

import numpy as np
import torch

from trivla_min.core import distributed, training
from trivla_min.core.checkpoints import load_checkpoint, save_checkpoint
from trivla_min.core.config import Presets, apply_overrides, as_saved, check_positive, describe, parse_assignments
from trivla_min.core.images import random_shift
from trivla_min.core.outputs import check_output_dir, json_with
from trivla_min.core.utils import (
    DirLock,
    atomic_write_json,
    check_finite,
    config_to_dict,
    derive_seed,
    progress,
    read_json,
)
from trivla_min.data.dataset import DemoDataset, DemoWindows, WindowConfig, check_trainable
from trivla_min.data.lerobot_format import resolve_dataset as resolve_lerobot
from trivla_min.system1.action_head import EMBODIMENT_DIMS
from trivla_min.system1.checkpoint import (
    CHECKPOINT_KIND,
    load_source,
    policy_from_checkpoint,
    source_identity,
    source_overrides,
)
from trivla_min.system1.flow import sample_tau
from trivla_min.system1.policy import DROPPABLE, VARIANTS, PolicyConfig, TriVLAPolicy, video_features
from trivla_min.system1.sources import sources_device

STATE_KIND = "trivla-policy-train-state"
# Stated maxima (the paper's recipe: 100k steps, batch 256): a larger number is a typo that would
# run out of memory (a batch) or for weeks (steps) before any other check
MAX_STEPS = 10_000_000
MAX_BATCH = 4096
MAX_CACHE_DRAWS = 64
MAX_THREADS = 256


@dataclass
class TrainConfig(Presets):
    """How the policy is trained (saved with the run). The policy it trains is
    ``PolicyConfig.preset(policy_preset, variant=variant)`` with the run's ``--set policy.*``
    changes, saved beside it as the run's policy config."""

    policy_preset: str = "cpu"  # PolicyConfig preset: tiny | cpu | paper
    variant: str = "policy_only"  # policy_only | s3 | s2s3
    steps: int = 3000  # optimiser steps
    batch_size: int = 64
    lr: float = 3e-4  # peak AdamW learning rate (diffusion_policy / GR00T use 1e-4 .. 3e-4)
    weight_decay: float = 1e-4
    warmup: int = 200  # linear warm-up steps, then cosine to 0
    grad_clip: float = 1.0
    ema_decay: float = 0.999  # EMA of weights, with warm-up min(decay, (1 + i) / (10 + i))
    save_every: int = 500  # partial checkpoint interval (steps)
    log_every: int = 50
    seed: int = 0
    fraction: float | None = None  # keep the first ceil(f N) episodes per task (data efficiency)
    episodes_per_task: int | None = None
    condition_cache: str | None = None  # directory from build_condition_cache (System 2/3 variants)
    cache_draws: int = 1  # versions of every window in the cache: 1 clean + (D-1) shifted, fresh-noise draws

    PRESETS: ClassVar[dict] = {
        "tiny": dict(policy_preset="tiny", steps=20, batch_size=8, warmup=5, save_every=10, log_every=5),
        "cpu": dict(),
        "paper": dict(policy_preset="paper", steps=100_000, batch_size=256, lr=1e-4, warmup=1000, save_every=5000),
    }

    def __post_init__(self):
        if self.policy_preset not in PolicyConfig.PRESETS:
            raise ValueError(f"TrainConfig.policy_preset must be one of {sorted(PolicyConfig.PRESETS)}, "
                             f"got {self.policy_preset!r}")  # fmt: skip
        if self.variant not in VARIANTS:
            raise ValueError(f"TrainConfig.variant must be one of {sorted(VARIANTS)}, got {self.variant!r}")
        check_positive(self, "steps", "batch_size", "save_every", "log_every")
        for name, most in (("steps", MAX_STEPS), ("batch_size", MAX_BATCH), ("cache_draws", MAX_CACHE_DRAWS)):
            v = getattr(self, name)
            if isinstance(v, int) and v > most:  # a stated maximum, before it sizes memory or time
                raise ValueError(f"TrainConfig.{name} must be at most {most}, got {v}")
        if not 0 < self.lr < 1:
            raise ValueError(f"TrainConfig.lr must be in (0, 1), got {self.lr}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"TrainConfig.ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.fraction is not None and not 0 < self.fraction <= 1:
            raise ValueError(f"TrainConfig.fraction must be in (0, 1], got {self.fraction}")
        if not isinstance(self.cache_draws, int) or self.cache_draws < 1:
            raise ValueError(f"TrainConfig.cache_draws must be a positive int, got {self.cache_draws!r}")


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to cfg.lr, then cosine decay to 0 at cfg.steps."""
    return training.warmup_cosine(step, cfg.steps, cfg.lr, cfg.warmup, floor=0.0)


def build_condition_cache(
    windows: DemoWindows,
    policy: TriVLAPolicy,
    out: str | Path,
    batch_size: int = 32,
    meta: dict | None = None,
    draws: int = 1,
    shift: int = 4,
    seed: int = 0,
) -> Path:
    """Run the attached System 2/3 sources once over every window; write float16 arrays
    ``out/{F_p_static,F_p_wrist,Q_vl}.npy`` (N, ...), the bool ``Q_vl_mask.npy`` and
    ``out/cache.json`` (written last, so its presence means complete; ``meta`` is stored in it,
    e.g. the sources' identities, so that :func:`cache_matches` can tell a reusable cache).

    ``draws`` > 1 stores D versions of every window, arrays (N, D, ...), so that a policy trained
    on the cache cannot memorise one fixed feature per frame: draw 0 is what inference computes
    (the clean views, System 3's frozen noise x_{t'}), draws d >= 1 shift both views by a random
    integer offset in [-shift, shift] (as the policy's own augmentation) and give System 3 fresh
    noise, seeded by (seed, d, window batch)."""

    out = Path(out)
    (out / "cache.json").unlink(missing_ok=True)  # incomplete until rewritten
    out.mkdir(parents=True, exist_ok=True)
    n, arrays = len(windows), {}
    dev = sources_device(policy.sources)  # inputs go to the sources' device, outputs come back to the CPU
    n_vl = None  # Q_vl length varies with the instruction's word pieces: pad to the longest, mask False
    if "vlm" in policy.sources and n:
        first = windows[0]
        with torch.no_grad():
            n_vl = max(
                policy.sources["vlm"](first["static"][None].to(dev), first["wrist"][None].to(dev), [text])[0].shape[1]
                for text in sorted({e["instruction"] for e in windows.data.episodes} | {first["instruction"]})
            )
    if not isinstance(draws, int) or draws < 1:
        raise ValueError(f"draws must be a positive int, got {draws!r}")
    for d in range(draws):
        _cache_pass(windows, policy, out, batch_size, n_vl, arrays, d, draws, shift, seed, dev)
    for a in arrays.values():
        a.flush()
    info = {"windows": n, "keys": sorted(arrays), "dataset": str(windows.data.root), "meta": meta or {}}
    if draws > 1:
        info.update(draws=draws, shift=shift, seed=seed)
    atomic_write_json(out / "cache.json", as_saved(info))
    return out


def _cache_pass(windows, policy, out: Path, batch_size: int, n_vl, arrays: dict, d: int, draws: int, shift: int,
                seed: int, dev) -> None:  # fmt: skip
    """Draw ``d`` of every window into ``arrays`` (created on first use)."""
    n = len(windows)
    desc = "condition cache" if draws == 1 else f"condition cache, draw {d + 1}/{draws}"
    bar = progress(range(0, n, batch_size), desc=desc)
    t0, every = time.perf_counter(), max(1, n // batch_size // 10)
    for b, start in enumerate(bar):
        if getattr(bar, "disable", False) and b and b % every == 0:  # no live bar: a line per ~10%
            done = time.perf_counter() - t0
            print(f"  condition cache {start}/{n} windows, {done:.0f} s, ~{done * (n - start) / start:.0f} s left",
                  flush=True)  # fmt: skip
        items = [windows[i] for i in range(start, min(n, start + batch_size))]
        static = torch.stack([it["static"] for it in items])
        wrist = torch.stack([it["wrist"] for it in items])
        texts = [it["instruction"] for it in items]
        noise = None
        if d > 0:  # an augmented draw: shifted views, fresh System 3 noise
            gen = torch.Generator().manual_seed(derive_seed(seed, "cache-draw", d, start))
            static, wrist = (random_shift(x, shift, gen) for x in (static, wrist))
            noise = gen
        static, wrist = static.to(dev), wrist.to(dev)
        outs = {}
        with torch.no_grad():
            if "video" in policy.sources:
                outs["F_p_static"], outs["F_p_wrist"] = video_features(
                    policy.sources["video"], static, wrist, texts, noise=noise
                )
            if "vlm" in policy.sources:
                q_vl = policy.sources["vlm"](static, wrist, texts)
                q_vl, vl_mask = q_vl if isinstance(q_vl, tuple) else (q_vl, None)
                if vl_mask is not None and q_vl.shape[1] < n_vl:
                    pad = n_vl - q_vl.shape[1]
                    q_vl = torch.nn.functional.pad(q_vl, (0, 0, 0, pad))
                    vl_mask = torch.nn.functional.pad(vl_mask, (0, pad), value=False)
                outs["Q_vl"], outs["Q_vl_mask"] = q_vl, vl_mask
        for k, v in outs.items():
            if v is None:
                continue
            dtype = np.bool_ if v.dtype == torch.bool else np.float16
            if k not in arrays:
                shape = (n, *v.shape[1:]) if draws == 1 else (n, draws, *v.shape[1:])
                arrays[k] = np.lib.format.open_memmap(out / f"{k}.npy", "w+", dtype, shape)
            vals = v.detach().cpu().float().numpy().astype(dtype)
            if draws == 1:
                arrays[k][start : start + len(items)] = vals
            else:
                arrays[k][start : start + len(items), d] = vals


def cache_matches(cache_dir: str | Path, windows: DemoWindows, meta: dict) -> bool:
    """True if ``cache_dir`` holds a complete cache of these windows made with this ``meta``."""
    f = Path(cache_dir) / "cache.json"
    if not f.is_file():
        return False
    info = read_json(f, what="condition cache")
    return info.get("windows") == len(windows) and info.get("meta") == as_saved(meta)


class CachedWindows:
    """DemoWindows plus the cached System 2/3 outputs of each window (keys F_p_*, Q_vl), in
    ``draws`` versions per window (see :func:`build_condition_cache`)."""

    def __init__(self, windows: DemoWindows, cache_dir: str | Path):
        meta = read_json(Path(cache_dir) / "cache.json", what="condition cache")
        if meta["windows"] != len(windows):
            raise ValueError(f"condition cache {cache_dir} has {meta['windows']} windows, the data has {len(windows)}")
        self.windows = windows
        self.draws = int(meta.get("draws", 1))
        self.arrays = {k: np.load(Path(cache_dir) / f"{k}.npy", mmap_mode="r") for k in meta["keys"]}
        for k, a in self.arrays.items():
            want = (len(windows),) if self.draws == 1 else (len(windows), self.draws)
            if a.shape[: len(want)] != want:
                raise ValueError(f"condition cache {cache_dir}/{k}.npy has shape {a.shape}, expected {want} + (...)")

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int, draw: int = 0) -> dict:
        item = self.windows[i]
        for k, a in self.arrays.items():
            v = a[i] if self.draws == 1 else a[i, draw]
            item[k] = torch.from_numpy(np.array(v, dtype=bool if a.dtype == np.bool_ else np.float32))
        return item

    def batch(self, indices: np.ndarray, draws: np.ndarray | None = None) -> dict:
        """A collated batch: the windows' items, and each cached array read in ONE sorted pass over
        its memory map (a step reads a batch, not B separate windows). ``draws`` (B,) picks the
        version of each window (default 0)."""
        indices = np.asarray(indices, dtype=np.int64)
        out = _collate([self.windows[int(i)] for i in indices])
        order = np.argsort(indices, kind="stable")
        inverse = np.argsort(order, kind="stable")
        for k, a in self.arrays.items():
            if self.draws == 1:
                vals = a[indices[order]]
            else:
                d = np.zeros(len(indices), np.int64) if draws is None else np.asarray(draws, np.int64)
                vals = a[indices[order], d[order]]
            out[k] = torch.from_numpy(np.asarray(vals[inverse], dtype=bool if a.dtype == np.bool_ else np.float32))
        return out


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------


def step_draws(pcfg, n: int, seed: int) -> dict:
    """The randomness of one training step for a global batch of ``n``, from one CPU generator:
    shift offsets (n, 2 views, 2) when the image encoder augments, flow noise eps (n, H, D_a),
    flow times tau (n,) and, with condition dropout, which samples drop System 3 / 2 (n, 2).
    Drawn for the whole batch so that each data-parallel rank takes its rows and W processes see
    the noise one process sees."""

    g = torch.Generator().manual_seed(seed)
    out = {}
    if "images" in pcfg.encoders and pcfg.shift_augment:
        out["shift"] = torch.randint(0, 2 * pcfg.shift_augment + 1, (n, 2, 2), generator=g)
    out["noise"] = torch.randn((n, pcfg.head["chunk"], EMBODIMENT_DIMS[pcfg.embodiment][1]), generator=g)
    out["tau"] = sample_tau(n, generator=g)
    if pcfg.condition_dropout:  # drawn last, so a run without it draws what it always drew
        out["cond_drop"] = torch.rand((n, len(DROPPABLE)), generator=g) < pcfg.condition_dropout
    return out


def _collate(items: list[dict]) -> dict:
    out = {}
    for k in items[0]:
        v = [it[k] for it in items]
        out[k] = torch.stack(v) if isinstance(v[0], torch.Tensor) else v
    return out


INFERENCE_ONLY = ("n_action_steps",)  # policy fields that do not change training
LOCATION_ONLY = ("condition_cache",)  # train fields naming where things are, not what is trained


def _trained_fields(c: dict) -> dict:
    """A run's configs up to inference-only policy fields (changing those needs no retraining) and
    the condition cache's location (its contents are checked by :func:`cache_matches`; a run
    directory may be moved). Both are read through their classes first, so a config saved
    before a field was renamed or added compares by what it means."""

    def resolved(cls, d):
        return as_saved(cls.from_dict(d)) if d else {}

    return {
        "policy": {k: v for k, v in resolved(PolicyConfig, c["policy"]).items() if k not in INFERENCE_ONLY},
        "train": {k: v for k, v in resolved(TrainConfig, c["train"]).items() if k not in LOCATION_ONLY},
    }


def train(
    data: str | Path,
    out: str | Path,
    cfg: TrainConfig,
    policy_overrides: dict | None = None,
    sources: dict | None = None,
    quiet: bool = False,
    stop_at: int | None = None,
    source_info: dict | None = None,
    device: str | torch.device = "cpu",
    dtype: str = "float32",
) -> TriVLAPolicy | None:
    """Train (or load, or resume) a policy in ``out``; returns the EMA policy in eval mode.

    ``device`` / ``dtype``: see :mod:`trivla_min.core.distributed` (bfloat16 = autocast; weights and
    checkpoints stay float32). Under torchrun each process trains on its shard of every global
    batch with DistributedDataParallel and rank 0 alone writes the run directory.

    ``stop_at``: stop after that step without finishing (as a kill would; returns None).
    ``source_info``: {kind: source_identity(...)} of the frozen System 2/3 runs, saved in the
    checkpoint's ``extra["sources"]`` (see :func:`train_with_sources`)."""
    out = check_run_dir(out)
    pcfg = PolicyConfig.preset(cfg.policy_preset, variant=cfg.variant, **(policy_overrides or {}))
    dev = distributed.resolve_device(device)
    distributed.resolve_dtype(dtype)
    world = distributed.init(dev)
    say = (lambda *a: None) if quiet or not world.is_main else (lambda *a: print(*a, flush=True))
    configs = as_saved({"policy": config_to_dict(pcfg), "train": config_to_dict(cfg),
                        "data": str(Path(data).resolve())})  # fmt: skip
    configs["threads"] = torch.get_num_threads()  # intra-op threads change the trained weights' last bits
    recorded = as_saved(source_info or {})
    if (out / "model.json").is_file():
        _check_saved(out, "a finished policy", CHECKPOINT_KIND, "model", configs, recorded, source_info, data)
        say(f"{out} holds a finished policy with this config: loading it, no training")
        policy = policy_from_checkpoint(out).to(dev)
        policy.config.n_action_steps = pcfg.n_action_steps  # inference-only: the caller's value
        return _attach(policy, sources)

    _lock = DirLock(out, "train-policy") if world.is_main else None  # one writer per run directory
    dataset = DemoDataset(data, episodes_per_task=cfg.episodes_per_task, fraction=cfg.fraction)
    check_trainable(dataset.spec, data)
    windows = _windows(dataset, pcfg)
    if dataset.image_size != pcfg.image_size:
        raise ValueError(f"dataset {data} has {dataset.image_size} px images, the policy expects {pcfg.image_size}")
    run = _PolicyRun(out, cfg, pcfg, windows, sources, dev, world, dtype, configs, recorded, say)
    run.resume(source_info)
    world.barrier()  # every rank has read the run directory before rank 0 writes to it
    if world.is_main:
        atomic_write_json(out / "config.json", configs)
    say(f"resolved config of {out}:\n{describe({'policy': configs['policy'], 'train': configs['train']})}")
    say(f"training {cfg.variant} ({run.n_params / 1e6:.2f}M parameters) on {len(windows)} windows of "
        f"{len(dataset)} episodes for {cfg.steps} steps, batch {cfg.batch_size}")  # fmt: skip
    if "instruction" in pcfg.encoders:  # load MiniLM once, up front
        run.policy.instructions(sorted({e["instruction"] for e in dataset.episodes}))
    if not run.run(stop_at, quiet):
        world.barrier()
        return None
    final = run.finish(len(dataset))
    say(f"saved {out / 'model.json'} after {run.elapsed:.0f} s of training")
    return _attach(final.eval(), sources)


RUN_FILES = {"config.json": json_with("policy", "train"), "metrics.jsonl": lambda p: p.is_file()}


def check_run_dir(out: str | Path) -> Path:
    """Refuse a ``--out`` that is a file, a dataset, the checkpoints' folder, or another program's
    run (its config.json): training writes config.json and metrics.jsonl there (the kind of a
    model.json / train_state.json there is checked when it is loaded)."""
    return check_output_dir(out, "a train-policy run", own=RUN_FILES, allow=("model.json", "train_state.json"))


def _windows(dataset: DemoDataset, pcfg: PolicyConfig) -> DemoWindows:
    """The training windows of a policy: its chunk, no future frames, its action history."""
    return DemoWindows(dataset, WindowConfig(chunk=pcfg.head["chunk"], with_video=False, history=pcfg.action_history))


def _check_saved(out: Path, what: str, kind: str, name: str, configs: dict, recorded: dict, source_info,
                 data) -> tuple:  # fmt: skip
    """Refuse a run directory whose ``name`` checkpoint was made with another config, on other
    data (the dataset's fingerprint) or with other System 2/3 runs (naming what differs); returns
    the checkpoint's tensors."""
    tensors, saved_cfg, extra = load_checkpoint(out, kind, name=name)
    saved = _trained_fields({"policy": saved_cfg, "train": extra.get("train_config")})
    training.check_same_config(saved, _trained_fields(configs), out, what)
    training.check_same_data(extra, data, out, what, out / f"{name}.json")
    if source_info is not None and extra.get("sources", {}) != recorded:
        raise ValueError(f"{out} holds {what} trained on other System 2/3 runs ({extra.get('sources')}); "
                         "choose a new --out")  # fmt: skip
    return tensors, extra


class _PolicyRun:
    """One ``train`` call's state: policy, EMA, optimiser, the step function and the checkpoints."""

    def __init__(self, out, cfg, pcfg, windows, sources, dev, world, dtype, configs, recorded, say):
        self.out, self.cfg, self.pcfg, self.windows, self.sources = out, cfg, pcfg, windows, sources
        self.dev, self.world, self.dtype, self.configs, self.recorded, self.say = (
            dev, world, dtype, configs, recorded, say)  # fmt: skip
        self.source = CachedWindows(windows, cfg.condition_cache) if cfg.condition_cache else windows
        self.rows = world.shard(cfg.batch_size)  # this rank's rows of each global batch (all rows for one process)
        torch.manual_seed(cfg.seed)
        self.policy = TriVLAPolicy(pcfg).to(dev)
        self.policy.set_normalizers(windows.state_norm, windows.action_norm)
        self.ema = training.EMA(
            self.policy, cfg.ema_decay
        )  # before the frozen sources are attached (they are not averaged)
        _attach(self.policy, sources)
        self.params = [p for p in self.policy.parameters() if p.requires_grad]
        self.n_params = sum(p.numel() for p in self.params)
        self.opt = torch.optim.AdamW(self.params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.start, self.elapsed = 0, 0.0
        self.fingerprint = training.data_fingerprint(configs["data"])  # what it is trained on, in every checkpoint

    def resume(self, source_info) -> None:
        """Continue from a partial checkpoint (raw and EMA weights, AdamW moments, step, time)."""
        if not (self.out / "train_state.json").is_file():
            return
        tensors, extra = _check_saved(self.out, "a partial run", STATE_KIND, "train_state", self.configs,
                                      self.recorded, source_info, self.configs["data"])  # fmt: skip
        self.policy.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("raw.")})
        self.start, self.elapsed = int(extra["step"]), float(extra["seconds"])
        self.ema.load_state_dict({k[4:]: v.to(self.dev) for k, v in tensors.items() if k.startswith("ema.")},
                                 steps=self.start)  # fmt: skip
        training.load_optimizer_tensors(self.opt, tensors)
        self.say(f"resuming {self.out} at step {self.start}")

    def save_state(self, step: int) -> None:
        if self.world.is_main:  # the ranks hold identical weights; one writes them
            tensors = {f"raw.{k}": v for k, v in self.policy.state_dict().items()}
            tensors.update({f"ema.{k}": v for k, v in self.ema.state_dict().items()})
            tensors.update(training.optimizer_tensors(self.opt))
            save_checkpoint(self.out, tensors, self.pcfg, STATE_KIND, name="train_state",
                            extra={"train_config": self.configs["train"], "step": step, "seconds": self.elapsed,
                                   "sources": self.recorded, "processes": self.world.size,
                                   "data": self.configs["data"], "data_fingerprint": self.fingerprint})  # fmt: skip
        self.world.barrier()

    def batch(self, step: int) -> dict:
        """Step ``step``'s global batch (indices, cached draws, flow noise: functions of (seed,
        step)), this rank's rows of it, on the device."""
        cfg, rows, source = self.cfg, self.rows, self.source
        rng = np.random.default_rng(derive_seed(cfg.seed, "batch", step))
        indices = rng.integers(0, len(source), cfg.batch_size)[rows]  # the global batch, this rank's rows
        if isinstance(source, CachedWindows):  # one read per array, a random cached draw per window
            picks = rng.integers(0, source.draws, cfg.batch_size)[rows] if source.draws > 1 else None  # global
            batch = source.batch(indices, picks)
        else:
            batch = _collate([source[int(i)] for i in indices])
        draws = step_draws(self.pcfg, cfg.batch_size, derive_seed(cfg.seed, "noise", step))
        batch.update({k: v[rows] for k, v in draws.items()})
        if self.world.size > 1:  # DDP averages gradients: divide by the global count / W (distributed.py)
            m = batch.get("action_mask")
            local = batch["actions"][..., 0].numel() if m is None else m.sum()
            count = self.world.all_sum(torch.as_tensor(local, dtype=torch.float64)) * batch["actions"].shape[-1]
            batch["loss_denominator"] = float(count.clamp_min(1.0)) / self.world.size
        return distributed.to_device(batch, self.dev)

    def step(self, step: int) -> dict:
        t0 = time.perf_counter()
        batch = self.batch(step)
        training.set_lr(self.opt, lr_at(step, self.cfg))
        with distributed.autocast(self.dev, self.dtype):
            loss = self.model(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.cfg.grad_clip)
        check_finite(step + 1, loss, grad_norm, "train-policy")  # before the update; last checkpoint kept
        self.opt.step()
        self.ema.update(self.policy)
        self.elapsed += time.perf_counter() - t0
        return {"loss": self.world.all_sum(loss.detach().float()).item() / self.world.size}  # the global batch's

    def run(self, stop_at: int | None, quiet: bool) -> bool:
        """Train from the start (or resume) step; False if ``stop_at`` stopped it first."""
        self.policy.train()
        self.model = distributed.wrap_ddp(self.policy, self.dev, self.world)
        start = self.start  # rows past the checkpoint resumed from are logged again: each step once
        keep = lambda r: int(r.get("step") or 0) <= start  # noqa: E731
        log = training.ResumedLog(self.out / "metrics.jsonl", keep) if self.world.is_main else None
        live = training.live_bar(self.world.is_main and not quiet)

        def on_log(done: int, rows_: list[dict], rate: float) -> None:
            if log is None:
                return
            row = dict(step=done, loss=float(np.mean([r["loss"] for r in rows_])), lr=lr_at(done - 1, self.cfg),
                       seconds=self.elapsed, steps_per_s=rate)  # fmt: skip
            log.log(**row)
            if not quiet and not live:  # no live bar: print a line
                self.say(f"step {done}/{self.cfg.steps}  loss {row['loss']:.4f}  lr {row['lr']:.2e}  "
                         f"{rate:.2f} steps/s  {self.elapsed:.0f} s")  # fmt: skip

        cfg = self.cfg
        finished = training.run_steps(self.start, cfg.steps, self.step, desc="train-policy", log_every=cfg.log_every,
                                      on_log=on_log, save_every=cfg.save_every, save=self.save_state, stop_at=stop_at,
                                      show=self.world.is_main and not quiet)  # fmt: skip
        if log is not None:
            log.close()
        return finished

    def finish(self, episodes: int) -> TriVLAPolicy:
        """The EMA weights as the finished policy, saved as ``model`` with what made it."""
        final = TriVLAPolicy(self.pcfg).to(self.dev)
        final.load_state_dict(self.ema.state_dict())
        final.set_normalizers(self.windows.state_norm, self.windows.action_norm)
        norm = {"state": self.windows.state_norm.to_dict(), "action": self.windows.action_norm.to_dict()}
        c = self.configs
        extra = {"normalization": norm, "train_config": c["train"], "data": c["data"], "steps": self.cfg.steps,
                 "train_seconds": self.elapsed, "weights": "ema", "windows": len(self.windows), "episodes": episodes,
                 "params": self.n_params, "sources": self.recorded, "processes": self.world.size,
                 "threads": c["threads"], "data_fingerprint": self.fingerprint}  # fmt: skip
        if self.world.is_main:
            save_checkpoint(self.out, final.state_dict(), self.pcfg, CHECKPOINT_KIND, extra=extra)
        self.world.barrier()
        return final


def train_with_sources(
    data: str | Path,
    out: str | Path,
    cfg: TrainConfig,
    video: str | Path | None = None,
    vlm: str | Path | None = None,
    policy_overrides: dict | None = None,
    quiet: bool = False,
    stop_at: int | None = None,
    device: str | torch.device = "cpu",
    dtype: str = "float32",
    source_options: dict | None = None,
) -> TriVLAPolicy | None:
    """Train an s3 / s2s3 policy on frozen System 3 (``video``) and System 2 (``vlm``), each a run
    directory of ours or a Hugging Face model directory (trivla_min.system1.sources; ``source_options``
    {kind: options} e.g. {"vlm": {"select_layer": 12}}). Under torchrun, rank 0 builds the cache.

    1. load the frozen modules (:func:`trivla_min.system1.sources.load_source`);
    2. set the Video Former's T, C, H_p and vl_dim from them (:func:`source_overrides`);
    3. build ``out/condition_cache`` once (F_p^static, F_p^wrist, Q_vl per window), or reuse it
       if complete and made from the same sources (path + config hash), data and windows;
    4. :func:`train` on the cache, recording the sources in the checkpoint's ``extra["sources"]``
       so that :func:`trivla_min.system1.checkpoint.load_policy_with_sources` re-attaches them."""
    check_run_dir(out)
    given = {"video": video, "vlm": vlm}
    need = _frozen_runs(cfg.variant, given)
    dev = distributed.resolve_device(device)
    world = distributed.init(dev)
    opts = source_options or {}
    info = {k: source_identity(k, given[k], opts.get(k)) for k in need}
    sources = {k: load_source(k, given[k], device=dev, dtype=dtype, options=opts.get(k)) for k in need}
    overrides = _sized_by_sources(cfg, sources, policy_overrides)
    pcfg = PolicyConfig.preset(cfg.policy_preset, variant=cfg.variant, **overrides)
    dataset = DemoDataset(data, episodes_per_task=cfg.episodes_per_task, fraction=cfg.fraction)
    check_trainable(dataset.spec, data)
    windows = _windows(dataset, pcfg)
    cache = Path(out) / "condition_cache"
    meta = {"sources": info, "data": str(Path(data).resolve()), "chunk": pcfg.head["chunk"],
            "episodes_per_task": cfg.episodes_per_task, "fraction": cfg.fraction}  # fmt: skip
    if cfg.cache_draws > 1:  # (kept out of meta at 1, so caches built before draws existed stay valid)
        meta.update(draws=cfg.cache_draws, seed=cfg.seed)
    quiet = quiet or not world.is_main
    _lock = DirLock(out, "train-policy") if world.is_main else None  # held through the cache and train()
    _ensure_cache(cache, windows, meta, sources, cfg, dev, dtype, world, quiet)
    cfg = dataclasses.replace(cfg, condition_cache=str(cache))
    return train(data, out, cfg, overrides, sources=sources, quiet=quiet, stop_at=stop_at, source_info=info,
                 device=dev, dtype=dtype)  # fmt: skip


def _frozen_runs(variant: str, given: dict) -> list[str]:
    """The System 2/3 kinds ``variant`` conditions on; an error names a missing or unused run."""
    need = [e for e in VARIANTS[variant] if e in ("video", "vlm")]
    missing = [k for k in need if given[k] is None]
    if missing:
        flags = " ".join(f"--{k} RUN" for k in missing)
        raise ValueError(f"variant {variant!r} needs the frozen {', '.join(missing)} run(s): pass {flags}")
    extra_runs = [k for k in ("video", "vlm") if given[k] is not None and k not in need]
    if extra_runs:
        raise ValueError(f"variant {variant!r} does not use {extra_runs}; drop --{' --'.join(extra_runs)}")
    return need


def _sized_by_sources(cfg: TrainConfig, sources: dict, policy_overrides: dict | None) -> dict:
    """The policy overrides with the Video Former's T, C, H_p and vl_dim set from the loaded sources."""
    overrides = {**(policy_overrides or {})}
    image_size = PolicyConfig.preset(cfg.policy_preset, variant=cfg.variant, **overrides).image_size
    inferred = source_overrides(**sources, image_size=image_size)
    if "video_former" in inferred:
        overrides["video_former"] = {**overrides.get("video_former", {}), **inferred["video_former"]}
    if "vl_dim" in inferred:
        overrides["vl_dim"] = inferred["vl_dim"]
    return overrides


def _ensure_cache(cache: Path, windows, meta: dict, sources: dict, cfg: TrainConfig, dev, dtype, world,
                  quiet: bool) -> None:  # fmt: skip
    """Reuse ``cache`` if it matches ``meta`` and the windows, else build it (rank 0; the others wait)."""
    if cache_matches(cache, windows, meta):
        if not quiet:
            print(f"reusing the condition cache {cache}", flush=True)
    elif world.is_main:  # one process builds it, the others wait (distributed.init's long timeout)
        if not quiet:
            print(f"building the condition cache {cache} ({len(windows)} windows, {', '.join(sources)})", flush=True)
        t0 = time.perf_counter()
        with distributed.autocast(dev, dtype):
            build_condition_cache(windows, SimpleNamespace(sources=sources), cache, meta=meta,
                                  draws=cfg.cache_draws, seed=cfg.seed)  # fmt: skip
        if not quiet:
            print(f"condition cache built in {time.perf_counter() - t0:.0f} s", flush=True)
    world.barrier()


def parse_source_options(items: list[str]) -> dict:
    """``["vlm.select_layer=12", "video.feature_blocks=[0,1]"]`` -> {kind: {key: value}}; a value is
    read as JSON when it parses (numbers, lists, null), else kept as a string."""
    out: dict = {}
    for item in items:
        key = item.partition("=")[0]
        kind, dot, name = key.partition(".")
        if "=" not in item or not dot or kind not in ("video", "vlm") or not name:
            raise ValueError(f"--source-option {item!r}: expected video.KEY=VALUE or vlm.KEY=VALUE")
        out.setdefault(kind, {})[name] = parse_assignments([item], flag="--source-option")[key.strip()]
    return out


def resolve_assignments(cfg: TrainConfig, assignments: dict) -> tuple[TrainConfig, dict]:
    """``--set`` on train-policy: ``train.*`` into the TrainConfig, ``policy.*`` into the policy's
    config; returns (train config, policy overrides for :func:`train`)."""
    train_set, policy_set = {}, {}
    for key, value in assignments.items():
        head, _, rest = key.partition(".")
        if head not in ("train", "policy") or not rest:
            raise ValueError(f"--set {key}: expected train.FIELD=VALUE or policy.FIELD=VALUE")
        (train_set if head == "train" else policy_set)[rest] = value
    cfg = apply_overrides(cfg, train_set)
    base = PolicyConfig.preset(cfg.policy_preset, variant=cfg.variant)
    changed = apply_overrides(base, policy_set)
    return cfg, {f.name: getattr(changed, f.name) for f in dataclasses.fields(changed)
                 if getattr(changed, f.name) != getattr(base, f.name)}  # fmt: skip


def _attach(policy: TriVLAPolicy, sources: dict | None) -> TriVLAPolicy:
    if sources:
        policy.attach_sources(**sources)
    return policy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="trivla-min train-policy", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, type=Path, help="dataset directory (data_tools.make_demos)")
    p.add_argument("--out", required=True, type=Path, help="run directory (created, resumed or loaded)")
    p.add_argument("--preset", default="cpu", choices=sorted(TrainConfig.PRESETS))
    p.add_argument("--variant", default="policy_only", choices=sorted(VARIANTS))
    p.add_argument("--fraction", type=float, help="fraction of the episodes of each task to train on")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--cache-draws", type=int, help="versions per window in the System 2/3 cache (default 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 is fastest on a busy 2-core)")
    p.add_argument("--video", type=Path,
                   help="System 3 for variants s3, s2s3: a train-video run or a diffusers SVD directory")  # fmt: skip
    p.add_argument("--vlm", type=Path,
                   help="System 2 for variant s2s3: a train-vlm run or a SmolVLM/Idefics3 directory")  # fmt: skip
    p.add_argument("--source-option", action="append", default=[], metavar="KIND.KEY=VALUE",
                   help="option of a Hugging Face source (JSON value), e.g. vlm.select_layer=12, "
                        "video.feature_blocks=[0,1], video.feature_size=16, video.condition=image")  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="assignments",
                   help="any config field: train.FIELD=V or policy.FIELD[.SUB]=V, e.g. train.ema_decay=0.995, "
                        "policy.head.width=96 (trivla_min.core.config)")  # fmt: skip
    distributed.add_runtime_args(p)
    args = p.parse_args(argv)
    args.data = resolve_lerobot(args.data)  # a LeRobot v3 directory is converted once (docs/LEROBOT.md)
    if not 1 <= args.threads <= MAX_THREADS:
        print(f"error: --threads must be at least 1 and at most {MAX_THREADS}, got {args.threads}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    given = dict(steps=args.steps, batch_size=args.batch_size, lr=args.lr, cache_draws=args.cache_draws)
    overrides = {k: v for k, v in given.items() if v is not None}
    try:
        cfg = TrainConfig.preset(args.preset, variant=args.variant, fraction=args.fraction, seed=args.seed, **overrides)
        cfg, policy_overrides = resolve_assignments(cfg, parse_assignments(args.assignments))
        run = dict(device=distributed.resolve_device(args.device), dtype=args.dtype, policy_overrides=policy_overrides)
        if cfg.variant == "policy_only":
            if args.video or args.vlm:
                raise ValueError("variant 'policy_only' uses no System 2/3: drop --video / --vlm")
            train(args.data, args.out, cfg, **run)
        else:
            opts = parse_source_options(args.source_option)
            train_with_sources(args.data, args.out, cfg, video=args.video, vlm=args.vlm, source_options=opts, **run)
    except BrokenPipeError:  # stdout closed (`| head`): cli.run_command ends quietly
        raise
    except (ValueError, KeyError, OSError) as e:  # bad input, a damaged file, a locked or unusable --out
        print(f"error: {e.args[0] if isinstance(e, KeyError) and e.args else e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
