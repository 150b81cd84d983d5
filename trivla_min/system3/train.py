"""Training System 3 on demonstration frames: ``trivla-min train-video``.

    trivla-min train-video --data data/mt10_dev --preset cpu --out runs/video_cpu

Two stages, one run directory:

1. the autoencoder on single frames of both views (MSE on pixels in [-1, 1]); afterwards the
   per-channel latent mean / std of the training frames are stored in the model (standardised z);
2. the VideoUNet on cached latents with the paper's x0 objective (eq. 1)::

       L_D = E_{x_0, eps, t ~ U(0,1)} || V(x_t, l_emb, s_0) - x_0 ||^2,
       x_0 = z(s_{t+stride k}), k = 1..T,   s_0 = s_t,   l_emb = MiniLM tokens of the instruction

   where the instruction is replaced by the learned null embedding with p = language_dropout.

The last ``heldout_slots`` episodes of every task are never trained on; ``evaluate`` reports on
them. Run directory: ``config.json`` (resolved config), ``metrics.jsonl`` (one row per log step),
``train_state.{json,safetensors}`` (resumable, written every ``save_every`` steps, atomically),
``model.{json,safetensors}`` (final), ``eval.json`` (held-out metrics). Rerunning the same
command on a finished run loads it; on a partial run it resumes.
"""

from __future__ import annotations

import argparse
import io
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
import torch.nn.functional as F

from trivla_min.core import training
from trivla_min.core.checkpoints import load_checkpoint, save_checkpoint, verify_if_shipped
from trivla_min.core.config import (
    VIDEO_TRAINING_KEYS,
    Presets,
    apply_overrides,
    as_saved,
    check_positive,
    describe,
    parse_assignments,
)
from trivla_min.core.distributed import add_runtime_args, autocast, init, resolve_device, world, wrap_ddp
from trivla_min.core.images import to_uint8
from trivla_min.core.utils import (
    DirLock,
    atomic_write_bytes,
    atomic_write_json,
    check_finite,
    config_to_dict,
    derive_seed,
    read_json,
    seed_everything,
)
from trivla_min.data.dataset import VIEWS, DemoDataset, check_trainable
from trivla_min.data.lerobot_format import resolve_dataset as resolve_lerobot
from trivla_min.system3.latency import measure
from trivla_min.system3.probes import run_probes
from trivla_min.system3.video import VideoConfig, VideoModel, diffusion_loss, psnr

KIND = "trivla-video"


@dataclass
class VideoTrainConfig(Presets):
    """How System 3 is trained (saved with the run); ``video`` holds the resolved
    :class:`VideoConfig` of the model it trains (preset ``video_preset`` with any changes), as a
    dict so that ``--set video.unet.feature_size=8`` reaches it."""

    video_preset: str = "cpu"  # VideoConfig preset the model starts from
    video: dict = field(default_factory=dict)  # changes to that preset's fields (resolved at construction)
    ae_steps: int = 600  # stage 1, the autoencoder: ~0.4 s per step on one loaded core
    ae_batch: int = 16
    ae_lr: float = 2e-3
    unet_steps: int = 1000  # stage 2, the video UNet: ~1 s per step on one loaded core
    unet_batch: int = 16
    unet_lr: float = 1e-3
    language_dropout: float = 0.1  # p of replacing l_emb by the learned null embedding while training
    heldout_slots: int = 2  # the last K episode slots of every task are held out (never trained on)
    data_tasks: tuple[str, ...] = ()  # train on these tasks only (empty: all tasks of the dataset)
    data_episodes_per_task: int = 0  # use the first K episodes of each task (0: all)
    seed: int = 0
    save_every: int = 250  # steps between resumable checkpoints

    PRESETS: ClassVar[dict] = {
        "tiny": dict(video_preset="tiny", ae_steps=30, ae_batch=8, unet_steps=30, unet_batch=4, heldout_slots=1,
                     save_every=20),
        "cpu": dict(),
        "fast": dict(video_preset="fast", ae_steps=1000, unet_steps=2500),  # the corpus pretraining
        "paper": dict(video_preset="paper"),
    }  # fmt: skip

    def __post_init__(self):
        if self.video_preset not in VideoConfig.PRESETS:
            raise ValueError(f"VideoTrainConfig.video_preset must be one of {sorted(VideoConfig.PRESETS)}, "
                             f"got {self.video_preset!r}")  # fmt: skip
        base = config_to_dict(VideoConfig.preset(self.video_preset))
        self.video = as_saved(VideoConfig.from_dict(_merge(base, as_saved(self.video))))
        self.data_tasks = tuple(self.data_tasks)  # JSON gives a list
        check_positive(self, "ae_batch", "unet_batch", "save_every")
        if self.ae_steps < 0 or self.unet_steps < 0:
            raise ValueError(f"training steps must be >= 0, got ae={self.ae_steps} unet={self.unet_steps}")
        if not 0 <= self.language_dropout < 1:
            raise ValueError(f"language_dropout must be in [0, 1), got {self.language_dropout}")
        if self.data_episodes_per_task < 0:
            raise ValueError(f"data_episodes_per_task must be >= 0, got {self.data_episodes_per_task}")
        if self.heldout_slots < 0:
            raise ValueError(f"heldout_slots must be >= 0, got {self.heldout_slots}")

    @property
    def model(self) -> VideoConfig:
        return VideoConfig.from_dict(self.video)

    @classmethod
    def from_dict(cls, d: dict) -> VideoTrainConfig:
        """A saved config; one saved before 2026-12-17 is flat (model and training fields in one
        dict, as the model's checkpoint config), and is split here."""
        if "video" not in d and "autoencoder" in d:
            d = {"video": {k: v for k, v in d.items() if k not in VIDEO_TRAINING_KEYS},
                 **{k: v for k, v in d.items() if k in VIDEO_TRAINING_KEYS}}  # fmt: skip
        return super().from_dict(d)


def _merge(base: dict, changes: dict) -> dict:
    """``base`` with ``changes`` applied, nested dicts key by key."""
    out = dict(base)
    for k, v in changes.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _same_training(saved: dict) -> dict:
    """A saved training config (either layout) as it compares: resolved, without the preset's
    name (what matters is the model it resolved to)."""
    d = as_saved(VideoTrainConfig.from_dict(saved))
    d.pop("video_preset")
    return d


# ---------------------------------------------------------------------------------------------
# Data: frames and latents of the demonstrations, split by episode slot
# ---------------------------------------------------------------------------------------------


class VideoData:
    """All frames of a dataset in memory, per episode and view: frames[ep][view] uint8 (L, 3, H, W).

    ``train`` / ``heldout`` are episode indices (held out: slot >= episodes_per_task - heldout_slots).
    Windows follow ``dataset.DemoWindows``: future frames t + stride k, k = 1..T, clamped at the end.
    """

    def __init__(self, root: str | os.PathLike, cfg: VideoTrainConfig):
        model = cfg.model
        self.ds = DemoDataset(
            root, tasks=list(cfg.data_tasks) or None, episodes_per_task=cfg.data_episodes_per_task or None
        )
        if self.ds.image_size != model.autoencoder.image_size:
            raise ValueError(
                f"dataset {root} has {self.ds.image_size}px frames, the config expects {model.autoencoder.image_size}"
            )
        epp = cfg.data_episodes_per_task or self.ds.spec["episodes_per_task"]
        if cfg.heldout_slots >= epp:
            raise ValueError(f"heldout_slots={cfg.heldout_slots} leaves no training episode (dataset has {epp}/task)")
        self.frames = [
            {v: torch.from_numpy(np.ascontiguousarray(np.asarray(self.ds.array(i, v)).transpose(0, 3, 1, 2)))
             for v in VIEWS}
            for i in range(len(self.ds))
        ]  # fmt: skip
        self.state = [np.asarray(self.ds.array(i, "state")) for i in range(len(self.ds))]
        self.instructions = [e["instruction"] for e in self.ds.episodes]
        self.lengths = [len(s) for s in self.state]
        cut = epp - cfg.heldout_slots
        self.train = [i for i, e in enumerate(self.ds.episodes) if e["slot"] < cut]
        self.heldout = [i for i, e in enumerate(self.ds.episodes) if e["slot"] >= cut]
        self.frames_T, self.stride = model.unet.frames, model.video_stride
        self.latents: list[dict[str, torch.Tensor]] | None = None

    def future_index(self, ep: int, t: int) -> np.ndarray:
        return np.minimum(t + self.stride * np.arange(1, self.frames_T + 1), self.lengths[ep] - 1)

    def random_frames(self, n: int, rng: np.random.Generator) -> torch.Tensor:
        """n random training frames of either view: uint8 (n, 3, H, W)."""
        out = []
        for _ in range(n):
            ep = self.train[rng.integers(len(self.train))]
            out.append(self.frames[ep][VIEWS[rng.integers(2)]][rng.integers(self.lengths[ep])])
        return torch.stack(out)

    def windows(self, episodes: list[int], n: int, rng: np.random.Generator) -> list[tuple[int, str, int]]:
        """n random (episode, view, t) windows of the given episodes."""
        out = []
        for _ in range(n):
            ep = episodes[rng.integers(len(episodes))]
            out.append((ep, VIEWS[rng.integers(2)], int(rng.integers(self.lengths[ep]))))
        return out

    @torch.no_grad()
    def encode_all(self, model: VideoModel, batch: int = 256, verbose: bool = True) -> None:
        """Cache standardised latents of every frame: latents[ep][view] (L, 4, h, w), on the model's
        device; on a large corpus this takes minutes, so it reports its progress."""
        self.latents = []
        dev = model.feature_noise.device
        total = sum(len(fr[VIEWS[0]]) for fr in self.frames)
        t0, done, next_report = time.perf_counter(), 0, 0.1
        if verbose:
            print(f"encoding {2 * total} frames ({len(self.frames)} episodes) into latents", flush=True)
        for fr in self.frames:
            self.latents.append(
                {v: torch.cat([model.autoencoder.encode(x.to(dev)) for x in fr[v].split(batch)]) for v in VIEWS}
            )
            done += len(fr[VIEWS[0]])
            if verbose and done / total >= next_report:
                print(f"  latents {done}/{total} steps ({time.perf_counter() - t0:.0f} s)", flush=True)
                next_report += 0.1

    def latent_batch(self, wins) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
        """x_0 (B, T, 4, h, w), z_0 (B, 4, h, w) and instructions of windows."""
        x0 = torch.stack([self.latents[ep][v][self.future_index(ep, t)] for ep, v, t in wins])
        z0 = torch.stack([self.latents[ep][v][t] for ep, v, t in wins])
        return x0, z0, [self.instructions[ep] for ep, _, _ in wins]


# ---------------------------------------------------------------------------------------------
# Checkpoints and the optimiser state (flattened to tensors: no pickles)
# ---------------------------------------------------------------------------------------------


def lr_at(step: int, total: int, base: float, warmup: int = 50) -> float:
    """Linear warm-up then cosine decay to 10% of ``base`` (both stages)."""
    return training.warmup_cosine(step, total, base, warmup, floor=0.1)


def load_video_model(run_dir: str | os.PathLike) -> VideoModel:
    """Load the finished model of a run directory (``model.{json,safetensors}``) or of a shipped
    checkpoint folder (``checkpoints/system3``: every file checked against MANIFEST.json first)."""
    verify_if_shipped(run_dir)
    state, cfg, extra = load_checkpoint(run_dir, KIND)
    if not extra.get("done"):
        raise ValueError(f"{run_dir}/model.json is not a finished System 3 model")
    model = VideoModel(VideoConfig.from_dict(cfg))  # a config saved before 2026-12-17 holds training fields too
    model.load_state_dict(state)
    return model.eval()


def training_config(run_dir: str | os.PathLike) -> VideoTrainConfig:
    """How the finished model of ``run_dir`` was trained (either layout of its ``model.json``)."""
    meta = read_json(Path(run_dir) / "model.json", what="System 3 checkpoint")
    return VideoTrainConfig.from_dict(meta.get("extra", {}).get("train_config") or meta["config"])


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------


class _AutoencoderLoss(torch.nn.Module):
    """Stage 1's loss as a module's forward, so DistributedDataParallel can wrap it."""

    def __init__(self, autoencoder: torch.nn.Module):
        super().__init__()
        self.autoencoder = autoencoder

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.mse_loss(self.autoencoder.decode_raw(self.autoencoder.encode_raw(x)).float(), x)


def _null_language(model: VideoModel, ctx, mask, drop: torch.Tensor):
    """Replace the l_emb of rows where ``drop`` by the learned null token (language dropout)."""
    if not drop.any():
        return ctx, mask
    ctx, mask = ctx.clone(), mask.clone()
    ctx[drop] = 0.0
    ctx[drop, 0] = model.unet.null_text[0]
    mask[drop] = False
    mask[drop, 0] = True
    return ctx, mask


def train_video(
    data_dir: str | os.PathLike,
    cfg: VideoTrainConfig,
    out_dir: str | os.PathLike,
    threads: int | None = None,
    log_every: int = 25,
    verbose: bool = True,
    stop_at: int | None = None,
    device: str | torch.device = "cpu",
    dtype: str = "float32",
) -> VideoModel | None:
    """Train (or resume) both stages in ``out_dir``; returns the trained model in eval mode.

    ``device`` / ``dtype``: where, and in what compute precision (bfloat16 = autocast; weights
    and checkpoints stay float32), see trivla_min.core.distributed.

    Under torchrun (WORLD_SIZE > 1) each process trains on its rows of every global batch with
    DistributedDataParallel: all ranks draw the same frames, windows, times and noise (functions
    of (seed, stage, step)) and keep rows :meth:`World.shard`; each rank's loss is a mean over
    equally many rows, so DDP's average of the gradients is the one-process gradient. Rank 0
    alone writes the run directory; ``ae_batch`` and ``unet_batch`` must divide by the number of
    processes.

    ``stop_at``: stop after that many optimiser steps of both stages (autoencoder steps first),
    as a kill would (the last partial checkpoint is every ``save_every`` steps); returns None."""
    out = Path(out_dir)
    dev = resolve_device(device)
    world = init(dev)
    if threads:
        torch.set_num_threads(threads)
    seed_everything(cfg.seed)  # before the model is built: its initial weights
    data = VideoData(data_dir, cfg)
    check_trainable(data.ds.spec, data_dir)
    run = _VideoRun(out, cfg, dev, world, dtype, log_every, verbose, data_dir)
    stage, step = run.resume()
    if stage == "autoencoder":
        if not run.autoencoder_stage(data, step, stop_at):  # a stop_at past this stage does not stop it
            return None
        step = 0
    if not run.unet_stage(data, step, None if stop_at is None else stop_at - cfg.ae_steps):
        return None
    return run.finish()


class _VideoRun:
    """The state of one ``train_video`` call: model, optimisers, run directory, log."""

    def __init__(self, out: Path, cfg: VideoTrainConfig, dev, world, dtype: str, log_every: int, verbose: bool,
                 data_dir) -> None:  # fmt: skip
        self.data = {"data": str(data_dir), "data_fingerprint": training.data_fingerprint(data_dir)}  # in each ckpt
        self.data_dir = data_dir
        self.out, self.cfg, self.dev, self.world, self.dtype, self.log_every = out, cfg, dev, world, dtype, log_every
        out.mkdir(parents=True, exist_ok=True)
        self._lock = DirLock(out, "train-video") if world.is_main else None  # one writer per run directory
        self.say = print if verbose and world.is_main else (lambda *a, **k: None)
        self.show = verbose and world.is_main
        if world.is_main:
            atomic_write_json(out / "config.json", config_to_dict(cfg))
        self.model = VideoModel(cfg.model).to(dev)
        self.ae_opt = torch.optim.AdamW(self.model.autoencoder.parameters(), lr=cfg.ae_lr, weight_decay=0.0)
        self.un_opt = torch.optim.AdamW(self.model.unet.parameters(), lr=cfg.unet_lr, weight_decay=0.01)
        self.logger = training.ResumedLog(out / "metrics.jsonl", lambda r: True) if world.is_main else None
        self.t_start = time.perf_counter()

    def resume(self) -> tuple[str, int]:
        """(stage, step) to start from: a partial checkpoint's, or the autoencoder's step 0."""
        stage, step = "autoencoder", 0
        if (self.out / "train_state.json").is_file():
            state, saved_cfg, extra = load_checkpoint(self.out, KIND, name="train_state")
            saved, current = _same_training(saved_cfg), _same_training(as_saved(self.cfg))
            training.check_same_config(saved, current, self.out, "a partial System 3 run")
            training.check_same_data(extra, self.data_dir, self.out, "a partial System 3 run",
                                     self.out / "train_state.json")  # fmt: skip
            self.model.load_state_dict({k: v for k, v in state.items() if not k.startswith("opt.")})
            stage, step = extra["stage"], extra["step"]
            training.load_optimizer_tensors(self.ae_opt if stage == "autoencoder" else self.un_opt, state)
            self.say(f"resuming {self.out}: stage {stage}, step {step}")
        if self.logger is not None:  # rows past the checkpoint resumed from are logged again: each step once
            order = {"autoencoder": 0, "unet": 1}
            self.logger = training.ResumedLog(self.out / "metrics.jsonl", lambda r: r.get("stage") in order and (
                order[r["stage"]], int(r.get("step", 0)) + 1) <= (order[stage], step))  # fmt: skip
        self.world.barrier()  # every rank has read the run directory before rank 0 writes to it
        return stage, step

    def rngs(self, stage: str, step: int):
        """Per-step random streams: a resumed run draws exactly what an uninterrupted one would."""
        s = derive_seed(self.cfg.seed, stage, step)
        return np.random.default_rng(s), torch.Generator().manual_seed(s)

    def global_loss(self, loss: torch.Tensor) -> float:
        """The global batch's loss (the mean of the ranks' equal-sized shards); a collective."""
        return self.world.all_sum(loss.detach()).item() / self.world.size

    def checkpoint(self, stage: str, step: int, opt, done: bool = False) -> None:
        if self.world.is_main:  # the ranks hold identical weights; one writes them
            sd = {**self.model.state_dict(), **training.optimizer_tensors(opt)}
            extra = {"stage": stage, "step": step, "done": done, **self.data}
            save_checkpoint(self.out, sd, self.cfg, KIND, extra=extra, name="train_state")
        self.world.barrier()

    def log(self, stage: str, done: int, rows: list[dict], extra: dict | None = None) -> float:
        loss = float(np.mean([r["loss"] for r in rows]))
        row = {"stage": stage, "step": done - 1, "loss": loss, **(extra or {}),
               "elapsed_s": time.perf_counter() - self.t_start}  # fmt: skip
        if self.logger is not None:
            self.logger.log(**row)
        return loss

    def autoencoder_stage(self, data: VideoData, start: int, stop_at: int | None) -> bool:
        """Stage 1: the autoencoder on single frames (MSE in [-1, 1]); then the latents' statistics."""
        cfg, ae, dev = self.cfg, self.model.autoencoder, self.dev
        rows = self.world.shard(cfg.ae_batch)  # this rank's rows of each global batch
        ae.train()
        ae_loss = wrap_ddp(_AutoencoderLoss(ae), dev, self.world)

        def step_fn(step: int) -> dict:
            training.set_lr(self.ae_opt, lr_at(step, cfg.ae_steps, cfg.ae_lr))
            rng, _ = self.rngs("autoencoder", step)
            x = ae.to_float(data.random_frames(cfg.ae_batch, rng)[rows].to(dev))  # the global batch, this rank's rows
            with autocast(dev, self.dtype):
                loss = ae_loss(x)
            self.ae_opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(ae.parameters(), float("inf"))  # norm only
            check_finite(step + 1, loss, grad_norm, "train-video (autoencoder)")  # before the update
            self.ae_opt.step()
            return {"loss": self.global_loss(loss)}

        def on_log(done: int, rows_: list[dict], rate: float) -> None:
            mse255 = float(np.mean([r["loss"] for r in rows_])) * 127.5**2
            psnr_db = 10 * math.log10(255**2 / max(mse255, 1e-9))
            loss = self.log("autoencoder", done, rows_, {"psnr_db": psnr_db})
            self.say(f"[ae {done:5d}/{cfg.ae_steps}] loss {loss:.5f} psnr {psnr_db:.2f} dB")

        finished = training.run_steps(start, cfg.ae_steps, step_fn, desc="autoencoder", log_every=self.log_every,
                                      on_log=on_log, save_every=cfg.save_every,
                                      save=lambda done: self.checkpoint("autoencoder", done, self.ae_opt),
                                      stop_at=stop_at, show=self.show)  # fmt: skip
        if not finished:
            return False
        ae.eval()
        set_latent_stats(self.model, data, self.rngs("latent-stats", 0)[0])  # the same on every rank
        self.checkpoint("unet", 0, self.un_opt)
        return True

    def unet_stage(self, data: VideoData, start: int, stop_at: int | None) -> bool:
        """Stage 2: the UNet on cached latents, x0-prediction (paper eq. 1), language dropout."""
        cfg, model, dev = self.cfg, self.model, self.dev
        rows = self.world.shard(cfg.unet_batch)
        model.autoencoder.eval()
        data.encode_all(model, verbose=self.show)
        for s in sorted(set(data.instructions)):
            model.text_tokens(s)  # cache l_emb once per instruction
        model.unet.train()
        unet = wrap_ddp(model.unet, dev, self.world)

        def step_fn(step: int) -> dict:
            training.set_lr(self.un_opt, lr_at(step, cfg.unet_steps, cfg.unet_lr))
            rng, gen = self.rngs("unet", step)
            n = cfg.unet_batch  # the global batch: every rank draws all of it and keeps its rows
            x0, z0, texts = data.latent_batch(data.windows(data.train, n, rng)[rows])
            ctx, mask = model.language(texts)
            drop = (torch.rand(n, generator=gen) < cfg.language_dropout)[rows].to(dev)
            ctx, mask = _null_language(model, ctx, mask, drop)
            t = torch.rand(n, generator=gen)[rows].to(dev)  # drawn on the CPU generator, then moved
            eps = torch.randn((n, *x0.shape[1:]), generator=gen)[rows].to(dev)
            with autocast(dev, self.dtype):
                loss = diffusion_loss(unet, x0, z0, ctx, mask, t=t, eps=eps)  # paper eq. 1 (x0-prediction)
            self.un_opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.unet.parameters(), 1.0)
            check_finite(step + 1, loss, grad_norm, "train-video (unet)")  # before the update
            self.un_opt.step()
            return {"loss": self.global_loss(loss)}

        def on_log(done: int, rows_: list[dict], rate: float) -> None:
            loss = self.log("unet", done, rows_, {"lr": self.un_opt.param_groups[0]["lr"]})
            self.say(f"[unet {done:5d}/{cfg.unet_steps}] loss {loss:.5f}")

        return training.run_steps(start, cfg.unet_steps, step_fn, desc="video unet", log_every=self.log_every,
                                  on_log=on_log, save_every=cfg.save_every,
                                  save=lambda done: self.checkpoint("unet", done, self.un_opt),
                                  stop_at=stop_at, show=self.show)  # fmt: skip

    def finish(self) -> VideoModel:
        self.model.eval()
        elapsed = time.perf_counter() - self.t_start
        if self.world.is_main:
            save_checkpoint(self.out, self.model.state_dict(), self.cfg.model, KIND,
                            extra={"done": True, "train_config": as_saved(self.cfg),
                                   "train_seconds_this_call": elapsed, "threads": torch.get_num_threads(),
                                   "processes": self.world.size, **self.data})  # fmt: skip
        self.checkpoint("unet", self.cfg.unet_steps, self.un_opt, done=True)
        if self.logger is not None:
            self.logger.log(stage="done", elapsed_s=elapsed)
            self.logger.close()
        self.say(f"trained in {elapsed:.0f} s -> {self.out}")
        return self.model


@torch.no_grad()
def set_latent_stats(model: VideoModel, data: VideoData, rng: np.random.Generator, n: int = 1024) -> None:
    """Per-channel mean / std of raw latents of n training frames -> the autoencoder's buffers."""
    x = model.autoencoder.to_float(data.random_frames(n, rng).to(model.feature_noise.device))
    z = torch.cat([model.autoencoder.encode_raw(b) for b in x.split(256)])
    model.autoencoder.latent_mean.copy_(z.mean((0, 2, 3)))
    model.autoencoder.latent_std.copy_(z.std((0, 2, 3)).clamp_min(1e-3))


def train_or_load_video(
    data_dir: str | os.PathLike, preset: str | VideoTrainConfig, out_dir: str | os.PathLike, **kwargs
) -> VideoModel:
    """Load ``out_dir/model`` if it is a finished run of the same config; otherwise train/resume."""
    cfg = VideoTrainConfig.preset(preset) if isinstance(preset, str) else preset
    out = Path(out_dir)
    if (out / "model.json").is_file():
        meta = read_json(out / "model.json", what="checkpoint config")
        saved = meta.get("extra", {}).get("train_config") or meta.get("config") or {}  # before 2026-12-17: one dict
        if not meta.get("extra", {}).get("done"):
            raise ValueError(f"{out}/model.json is not a finished System 3 model; delete it or use another --out")
        training.check_same_config(_same_training(saved), _same_training(as_saved(cfg)), out, "a System 3 model")
        training.check_same_data(meta.get("extra", {}), data_dir, out, "a System 3 model", out / "model.json")
        return load_video_model(out)
    return train_video(data_dir, cfg, out, **kwargs)


# ---------------------------------------------------------------------------------------------
# Held-out evaluation: autoencoder PSNR, one-step and full predictions against copying s_0
# ---------------------------------------------------------------------------------------------


@torch.no_grad()
def evaluate(model: VideoModel, data: VideoData, n_windows: int = 48, seed: int = 1, steps: int | None = None) -> dict:
    """Metrics on held-out episodes (pixels uint8, 0..255).

    - autoencoder PSNR over all held-out frames of both views
    - future-frame MSE per frame k of: the full N-step prediction, the decoded one-step x0_hat,
      copying the current frame (the baseline), and copying its autoencoder reconstruction
      (the same baseline through the autoencoder, so that reconstruction error is shared);
      also on "moving" pixels only (|truth - current| > 16 in any channel), where motion shows.
    """
    rng = np.random.default_rng(seed)
    ae = model.autoencoder
    fr = torch.cat([data.frames[ep][v] for ep in data.heldout for v in VIEWS])
    rec = torch.cat([to_uint8(ae.decode(ae.encode(b))) for b in fr.split(256)])
    out = {"ae_psnr_db": psnr(rec, fr), "heldout_episodes": len(data.heldout), "heldout_frames": int(len(fr))}
    wins = data.windows(data.heldout, n_windows, rng)
    cur = torch.stack([data.frames[ep][v][t] for ep, v, t in wins])  # (B, 3, H, W)
    truth = torch.stack([data.frames[ep][v][data.future_index(ep, t)] for ep, v, t in wins])  # (B, T, 3, H, W)
    texts = [data.instructions[ep] for ep, _, _ in wins]
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn((len(wins), *model.feature_noise.shape), generator=g)
    t0 = time.perf_counter()
    full = to_uint8(model.predict(cur, texts, steps=steps, noise=noise))
    out["full_sampling_s_per_clip"] = (time.perf_counter() - t0) / len(wins)
    one = to_uint8(model.one_step_prediction(cur, texts, noise=noise))
    copy = cur[:, None].expand_as(truth)
    copy_ae = to_uint8(ae.decode(ae.encode(cur)))[:, None].expand_as(truth)
    moving = ((truth.int() - copy.int()).abs().amax(2, keepdim=True) > 16).expand_as(truth)
    out["moving_pixel_fraction"] = moving.float().mean().item()
    for name, pred in [("full", full), ("one_step", one), ("copy", copy), ("copy_ae", copy_ae)]:
        err = (pred.float() - truth.float()).pow(2)  # (B, T, 3, H, W)
        out[f"mse_{name}"] = err.mean().item()
        out[f"mse_{name}_per_frame"] = err.mean((0, 2, 3, 4)).tolist()
        out[f"mse_{name}_moving"] = err[moving].mean().item() if moving.any() else float("nan")
    out["n_windows"], out["sample_steps"] = len(wins), steps or model.cfg.sample_steps
    return out


@torch.no_grad()
def vp_examples(model: VideoModel, data: VideoData, n: int = 3, pool: int = 32, seed: int = 2, view: str = "static"):
    """Held-out examples for the paper's Figure "vp": the n windows with the most motion (largest
    copy-baseline error) among ``pool`` random held-out windows of ``view``.

    Returns numpy uint8 arrays current (n, H, W, 3), truth / full / one_step (n, T, H, W, 3),
    F_p (n, T, C, H_p, W_p) float32 and the window list."""
    rng = np.random.default_rng(seed)
    wins = [(ep, view, t) for ep, _, t in data.windows(data.heldout, pool, rng)]
    cur = torch.stack([data.frames[ep][v][t] for ep, v, t in wins])
    truth = torch.stack([data.frames[ep][v][data.future_index(ep, t)] for ep, v, t in wins])
    motion = (truth.float() - cur[:, None].float()).pow(2).mean((1, 2, 3, 4))
    pick = motion.argsort(descending=True)[:n].tolist()
    wins = [wins[i] for i in pick]
    cur, truth = cur[pick], truth[pick]
    texts = [data.instructions[ep] for ep, _, _ in wins]
    noise = model.feature_noise.expand(len(wins), *model.feature_noise.shape)
    full = to_uint8(model.predict(cur, texts, noise=noise))
    one = to_uint8(model.one_step_prediction(cur, texts, noise=noise))
    fp = model.features(cur, texts, noise=noise)

    def hwc(x):
        return x.movedim(-3, -1).numpy()

    return {
        "current": hwc(cur), "truth": hwc(truth), "full": hwc(full), "one_step": hwc(one),
        "F_p": fp.numpy().astype(np.float32), "windows": [[int(ep), v, int(t)] for ep, v, t in wins],
        "instructions": texts,
    }  # fmt: skip


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def log_figure_inputs(
    model: VideoModel, data: VideoData, run: str | os.PathLike, quick: bool = False, train_seconds: float | None = None
) -> dict:
    """Log what ``figures/fig_video_one_step.py`` draws: ``run/fig_video_one_step.npz`` (the held-out
    examples of :func:`vp_examples`) and ``run/fig_video_one_step.json`` (held-out eval, one-step vs
    full timing on this machine, the future-hand probe). Returns the JSON record."""

    run = Path(run)
    ex = vp_examples(model, data, n=3)
    ev = evaluate(model, data, n_windows=8 if quick else 64)
    timing = {k: v for k, v in measure(model, n=10 if quick else 30).items() if not k.startswith("_")}
    flat = {f"{k}_p50_ms": v["p50_ms"] for k, v in timing.items() if isinstance(v, dict) and "p50_ms" in v}
    flat.update({f"{k}_p90_ms": v["p90_ms"] for k, v in timing.items() if isinstance(v, dict) and "p90_ms" in v})
    flat["ratio_2views"] = flat["full_2views_p50_ms"] / flat["features_2views_p50_ms"]
    flat["ratio_1view"] = flat["full_1view_p50_ms"] / flat["features_1view_p50_ms"]
    flat["threads"] = torch.get_num_threads()
    probe = run_probes(model, data, ks=(4, 8, 16), every=6 if quick else 3)
    info = {"windows": ex.pop("windows"), "instructions": ex.pop("instructions"), "eval": ev, "timing": flat,
            "probe": probe, "sample_steps": model.cfg.sample_steps, "video_stride": model.cfg.video_stride,
            "quick": quick, "train_seconds": train_seconds}  # fmt: skip
    buf = io.BytesIO()
    np.savez_compressed(buf, **ex)
    atomic_write_bytes(run / "fig_video_one_step.npz", buf.getvalue())
    atomic_write_json(run / "fig_video_one_step.json", info)
    return info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="trivla-min train-video", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset directory (trivla-min-demos)")
    p.add_argument("--preset", default="cpu", choices=sorted(VideoTrainConfig.PRESETS))
    p.add_argument("--out", required=True, help="run directory (resumed / loaded if it exists)")
    p.add_argument(
        "--threads", type=int, default=1, help="torch threads (default 1: faster than 2 on a shared 2-core machine)"
    )
    p.add_argument("--ae-steps", type=int, help="override the preset's autoencoder steps")
    p.add_argument("--unet-steps", type=int, help="override the preset's UNet steps")
    p.add_argument("--eval-windows", type=int, default=48, help="held-out windows for eval.json (0: skip)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="assignments",
                   help="any config field, nested ones dotted, e.g. unet_lr=2e-4 or video.unet.feature_size=8 "
                        "(trivla_min.core.config)")  # fmt: skip
    add_runtime_args(p)
    a = p.parse_args(argv)
    a.data = str(resolve_lerobot(a.data))  # a LeRobot v3 directory is converted once (docs/LEROBOT.md)
    over = {k: v for k, v in [("ae_steps", a.ae_steps), ("unet_steps", a.unet_steps)] if v is not None}
    try:
        cfg = apply_overrides(VideoTrainConfig.preset(a.preset, **over), parse_assignments(a.assignments))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"resolved config of {a.out}:\n{describe(cfg)}")
    if not Path(a.data).exists():
        print(f"error: no dataset at {a.data} (make one with python -m data_tools.make_demos)", file=sys.stderr)
        return 2
    try:
        device = resolve_device(a.device)
        model = train_or_load_video(a.data, cfg, a.out, threads=a.threads, device=device, dtype=a.dtype)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    model = model.cpu()  # the held-out evaluation below runs on the CPU

    if a.eval_windows and world().is_main:  # under torchrun, rank 0 alone evaluates and writes
        torch.set_num_threads(a.threads)
        res = evaluate(model, VideoData(a.data, cfg), n_windows=a.eval_windows)
        atomic_write_json(Path(a.out) / "eval.json", res)
        print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in res.items() if "per_frame" not in k})
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
