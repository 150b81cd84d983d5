"""Vision-language pretraining of System 2 on simulator captions (SigLIP's sigmoid loss).

A caption (:mod:`trivla_min.data.captions`) is five clauses, one per fact f (task, where, gripper, hand,
phase); fact f has values v (the task: the canonical instructions of the dataset's tasks). For a
frame i with views only (no instruction, so the task cannot be read off the text)::

    z_{i,f}  = normalize(W_f pool(VLM_k([CLS, <img:static>, I^static, <img:wrist>, I^wrist, SEP])))
    u_{f,v}  = centred, normalised pool(LM_k([CLS, clause(f, v), SEP]))      same frozen LM, same layer k
    L        = sum_f -(1/B) sum_i sum_v log sigmoid(y_{i,f,v} (t_f z_{i,f} . u_{f,v} + b_f))

with y = +1 for the frame's true value and -1 for every other value: SigLIP's sigmoid loss, with
the clauses the frame does *not* satisfy as its negatives (rather than the other captions of the
batch, which share most clauses). Both sides are read at layer k = ``select_layer``, the layer the
policy reads: the vision tower, connector and view markers learn to put what the captions say
into the frozen LM's layer-k space. t_f = exp(t'_f) and b_f are learned (init 10 and -2).
A first version contrasted whole captions in-batch and learned far less (docs/SYSTEM2.md).

Held-out episodes: the last ``heldout_fraction`` of each task's episodes (by slot) are never
trained on; image-to-text retrieval is measured on them against every caption the tasks can have.

    trivla-min train-vlm --data data/mt10_dev --preset cpu --out runs/vlm_cpu
    vlm, info = train_or_load_vlm("data/mt10_dev", "cpu", "runs/vlm_cpu")
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trivla_min.core import training
from trivla_min.core.checkpoints import load_checkpoint, save_checkpoint, verify_if_shipped
from trivla_min.core.config import Presets, apply_overrides, as_saved, check_positive, describe, parse_assignments
from trivla_min.core.distributed import add_runtime_args, autocast, init, resolve_device, wrap_ddp
from trivla_min.core.images import random_shift
from trivla_min.core.utils import (
    DirLock,
    atomic_write_json,
    check_finite,
    config_to_dict,
    seed_everything,
)
from trivla_min.data import captions as C
from trivla_min.data.dataset import DemoDataset, check_trainable, read_spec
from trivla_min.data.lerobot_format import resolve_dataset as resolve_lerobot
from trivla_min.system2.vlm import VLM, VLMConfig, pool

KIND = "system2-vlm"


@dataclass
class VLMTrainConfig(Presets):
    """Pretraining settings; ``vlm`` holds the resolved VLMConfig as a dict."""

    vlm_preset: str = "cpu"  # VLMConfig preset the run starts from
    vlm: dict = dataclasses.field(default_factory=dict)  # resolved VLMConfig (filled by resolve())
    steps: int = 600  # optimizer steps (about 0.7 s CPU each at batch 32, one thread)
    batch_size: int = 32  # frames per step; SigLIP needs a batch of mixed captions
    lr: float = 1e-3  # AdamW peak; the tower is trained from scratch
    weight_decay: float = 0.05
    warmup: int = 30  # linear warm-up steps, then cosine to 0
    heldout_fraction: float = 0.2  # last 20% of each task's episodes are held out
    shift: int = 4  # random-shift augmentation (pad by replication, random crop), pixels
    eval_every: int = 100  # held-out retrieval every N steps (and at the end)
    save_every: int = 100  # partial checkpoint every N steps (resume)
    eval_frames: int = 400  # held-out frames used for retrieval during training (all at the end)
    seed: int = 0

    PRESETS: ClassVar[dict] = {
        "tiny": dict(vlm_preset="tiny", steps=6, batch_size=8, warmup=2, eval_every=3, save_every=3,
                     eval_frames=32),
        "cpu": dict(),
        "cpu64": dict(vlm_preset="cpu64"),
        # the corpus pretraining of System 2 (trivla-min pretrain): 47 tasks, so more steps
        "fast": dict(vlm_preset="fast", steps=2000, heldout_fraction=0.1, eval_every=250, save_every=250),
        "paper": dict(vlm_preset="paper", steps=20000, batch_size=256, lr=3e-4),
    }  # fmt: skip

    def __post_init__(self):
        check_positive(self, "steps", "batch_size", "eval_every", "save_every", "eval_frames")
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be >= 2 for a contrastive loss, got {self.batch_size}")
        if not 0 < self.heldout_fraction < 1:
            raise ValueError(f"heldout_fraction must be in (0, 1), got {self.heldout_fraction}")
        if self.lr <= 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if self.vlm_preset not in VLMConfig.PRESETS:
            raise ValueError(f"VLMTrainConfig.vlm_preset must be one of {sorted(VLMConfig.PRESETS)}, "
                             f"got {self.vlm_preset!r}")  # fmt: skip
        self.resolve()

    def resolve(self, **vlm_overrides) -> VLMTrainConfig:
        """``vlm`` completed from ``vlm_preset`` (and ``vlm_overrides``) and checked by VLMConfig."""
        base = config_to_dict(VLMConfig.preset(self.vlm_preset))
        self.vlm = config_to_dict(VLMConfig(**{**base, **self.vlm, **vlm_overrides}))
        self.vlm["views"] = list(self.vlm["views"])
        return self

    def vlm_config(self) -> VLMConfig:
        return VLMConfig.from_dict(self.vlm)


class SigLIPHead(nn.Module):
    """Per fact f: z_f = normalize(W_f pool(h_k)); logit_{f,v} = exp(t'_f) z_f . u_{f,v} + b_f."""

    def __init__(self, width: int):
        super().__init__()
        self.proj = nn.ModuleDict({f: nn.Linear(width, width) for f in C.CLAUSE_FACTS})
        self.log_t = nn.Parameter(torch.full((len(C.CLAUSE_FACTS),), math.log(10.0)))
        self.bias = nn.Parameter(torch.full((len(C.CLAUSE_FACTS),), -2.0))

    def image_embedding(self, vlm: VLM, static: torch.Tensor, wrist: torch.Tensor) -> torch.Tensor:
        """Views only (no instruction the task could be copied from) -> z (B, n_facts, D), unit norm."""
        dev = self.log_t.device  # frames live on the CPU; the VLM and head on their device
        q, mask = vlm(static.to(dev), wrist.to(dev), [""] * static.shape[0])
        h = pool(q, mask)  # (B, D)
        return F.normalize(torch.stack([self.proj[f](h) for f in C.CLAUSE_FACTS], 1), dim=-1)

    def logits(self, z: torch.Tensor, bank: ClauseBank, task: torch.Tensor) -> list[torch.Tensor]:
        """Per fact, (B, V_f) logits against the clauses of each sample's task."""
        out = []
        for j, f in enumerate(C.CLAUSE_FACTS):
            u = bank.u[f][task]  # (B, V_f, D)
            out.append(self.log_t[j].exp() * torch.einsum("bd,bvd->bv", z[:, j], u) + self.bias[j])
        return out


def siglip_loss(logits: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
    """-(1/B) sum_ij log sigmoid(y_ij logits_ij), y = +1 on positives, -1 elsewhere."""
    y = positive.to(logits.dtype) * 2 - 1
    return -F.logsigmoid(y * logits).sum() / logits.shape[0]


def caption_embeddings(vlm: VLM, texts: list[str], batch: int = 256) -> torch.Tensor:
    """u = normalize(pool(LM_k([CLS, c, SEP]))): (M, D). Gradients flow only if the LM is trainable."""
    out = []
    for i in range(0, len(texts), batch):
        h, m = vlm.text_states(texts[i : i + batch])
        out.append(F.normalize(pool(h, m), dim=-1))
    return torch.cat(out)


class ClauseBank:
    """u_{f,v} for every task, fact and value: the layer-k embeddings of each clause, centred per (task, fact).

    Centring (subtracting the mean over a fact's values, then normalising) removes what the clauses of
    one fact share ("the gripper is ..."), so "open" and "closed" point in opposite directions.
    ``u[f]``: (n_tasks, V_f, D); ``values[f]``: the V_f values (task: the canonical instructions).
    """

    def __init__(self, vlm: VLM, tasks: list[str]):
        self.tasks = list(tasks)
        canon = [C.canonical_instruction(t) for t in self.tasks]
        self.values = {"task": canon, **{f: list(v) for f, v in C.FACTS.items()}}
        texts, where = [], {}
        for ti, t in enumerate(self.tasks):
            for f in C.CLAUSE_FACTS:
                for v in self.values[f]:
                    where[(ti, f, v)] = len(texts)
                    texts.append(C.clause(f, v, C.object_noun(t)))
        with torch.set_grad_enabled(not vlm.cfg.freeze_lm):
            e = caption_embeddings(vlm, texts)
        self.u = {}
        for f in C.CLAUSE_FACTS:
            idx = torch.tensor([[where[(ti, f, v)] for v in self.values[f]] for ti in range(len(self.tasks))])
            u = e[idx]  # (n_tasks, V_f, D)
            self.u[f] = F.normalize(u - u.mean(1, keepdim=True), dim=-1)

    def labels(self, facts: list[dict]) -> dict[str, torch.Tensor]:
        return {f: torch.tensor([self.values[f].index(x[f]) for x in facts]) for f in C.CLAUSE_FACTS}


# ---------------------------------------------------------------------------------------------
# Data: every frame of the dataset in memory, with its caption facts, split by episode
# ---------------------------------------------------------------------------------------------


@dataclass
class Frames:
    static: torch.Tensor  # uint8 (F, 3, H, W)
    wrist: torch.Tensor  # uint8 (F, 3, H, W)
    facts: list  # per frame, captions.facts(...)
    captions: list  # per frame, the caption string
    task: np.ndarray  # int (F,), index into tasks
    episode: np.ndarray  # int (F,), index into DemoDataset.episodes
    progress: np.ndarray  # float (F,)
    privileged: np.ndarray  # float32 (F, 39): probes only
    state: np.ndarray  # float32 (F, 4)
    tasks: list

    def subset(self, idx: np.ndarray) -> Frames:
        idx = np.asarray(idx)
        t = torch.as_tensor(idx)
        return Frames(
            self.static[t], self.wrist[t], [self.facts[i] for i in idx], [self.captions[i] for i in idx],
            self.task[idx], self.episode[idx], self.progress[idx], self.privileged[idx], self.state[idx], self.tasks,
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self.captions)


def load_frames(data_dir, heldout_fraction: float = 0.2, image_size: int | None = None) -> tuple[Frames, Frames]:
    """All frames of a dataset, split by episode into (train, heldout): the last slots of each task
    held out. Each split's images go straight into one preallocated uint8 tensor (no list of
    per-episode copies, no concatenation, no second copy for the split): the peak is the frames
    once, which matters for the 47-task corpus (5.6 GB of frames)."""

    ds = DemoDataset(data_dir)
    if image_size is not None and ds.image_size != image_size:
        raise ValueError(f"dataset {data_dir} has {ds.image_size} px frames, the VLM expects {image_size} px")
    per_task = ds.spec["episodes_per_task"]
    n_held = max(1, int(round(heldout_fraction * per_task))) if per_task > 1 else 0
    held = [rec["slot"] >= per_task - n_held for rec in ds.episodes]
    return _frames(ds, [i for i, h in enumerate(held) if not h]), _frames(ds, [i for i, h in enumerate(held) if h])


def _frames(ds: DemoDataset, episodes: list[int]) -> Frames:
    """The frames of ``episodes`` (dataset indices, in order), with their caption facts."""
    lengths = [len(ds.array(i, "state")) for i in episodes]
    size, total = ds.image_size, sum(lengths)
    views = {v: torch.empty((total, 3, size, size), dtype=torch.uint8) for v in ("static", "wrist")}
    facts, task, episode, progress, priv, state = [], [], [], [], [], []
    at = 0
    for i, n in zip(episodes, lengths):
        rec = ds.episodes[i]
        for v, out in views.items():  # through numpy's view of the tensor: one copy, from the memory map
            out.numpy()[at : at + n] = np.asarray(ds.array(i, v)).transpose(0, 3, 1, 2)
        p = np.asarray(ds.array(i, "privileged"), dtype=np.float32)
        prog = np.arange(n) / max(1, n - 1)
        facts += [C.facts(rec["task"], p[t], prog[t]) for t in range(n)]
        task.append(np.full(n, ds.tasks.index(rec["task"])))
        episode.append(np.full(n, i))
        progress.append(prog)
        priv.append(p)
        state.append(np.asarray(ds.array(i, "state"), dtype=np.float32))
        at += n

    def cat(parts: list, empty: np.ndarray) -> np.ndarray:
        return np.concatenate(parts) if parts else empty

    return Frames(
        views["static"], views["wrist"], facts, [C.render(x) for x in facts],
        cat(task, np.zeros(0, np.int64)), cat(episode, np.zeros(0, np.int64)), cat(progress, np.zeros(0)),
        cat(priv, np.zeros((0, 39), np.float32)), cat(state, np.zeros((0, 4), np.float32)), list(ds.tasks),
    )  # fmt: skip


def random_shift_vlm(x: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """trivla_min.core.images.random_shift on uint8 (B, 3, H, W), with this trainer's order of draws
    (all column offsets, then all row offsets), which its shipped checkpoint was trained with."""
    if pad == 0:
        return x
    ox = torch.randint(0, 2 * pad + 1, (len(x),), generator=gen)
    oy = torch.randint(0, 2 * pad + 1, (len(x),), generator=gen)
    return random_shift(x, pad, offsets=torch.stack([oy, ox], 1))


# ---------------------------------------------------------------------------------------------
# Evaluation: image-to-text retrieval on held-out episodes
# ---------------------------------------------------------------------------------------------


@torch.no_grad()
def retrieval(vlm: VLM, head: SigLIPHead, frames: Frames) -> dict:
    """Image-to-caption retrieval over every caption of the dataset's tasks, and per-fact accuracy.

    A caption's score is the sum over its clauses of log sigmoid(logit_{f, v}) (the facts as
    independent sigmoid predictions). Candidates: n_tasks x 9 x 2 x 3 x 3 captions; chance top-1 is one
    over that; per fact, chance is one over the number of its values.
    """
    was = vlm.training
    vlm.eval()
    bank = ClauseBank(vlm, frames.tasks)
    labels = bank.labels(frames.facts)
    n_tasks = len(frames.tasks)
    scores = {f: [] for f in C.CLAUSE_FACTS}  # per fact (F, n_tasks, V_f): logits under every task's clauses
    for i in range(0, len(frames), 128):
        z = head.image_embedding(vlm, frames.static[i : i + 128], frames.wrist[i : i + 128])
        for ti in range(n_tasks):
            task = torch.full((len(z),), ti, device=z.device)
            for f, lg in zip(C.CLAUSE_FACTS, head.logits(z, bank, task)):
                scores[f].append((ti, i, lg.float().cpu()))  # the scoring below runs on the CPU
    vlm.train(was)
    full = {}
    for f in C.CLAUSE_FACTS:
        t = torch.zeros(len(frames), n_tasks, len(bank.values[f]))
        for ti, i, lg in scores[f]:
            t[i : i + len(lg), ti] = lg
        full[f] = t
    true_task = torch.as_tensor(frames.task)
    ar = torch.arange(len(frames))
    # caption score (F, n_tasks, 9, 2, 3, 3): task clause + the other clauses under that task
    ls = {f: F.logsigmoid(full[f]) for f in C.CLAUSE_FACTS}
    task_term = ls["task"][ar, true_task]  # (F, n_tasks): the task clause's logits do not depend on the task slot
    total = task_term[:, :, None, None, None, None] + ls["where"][:, :, :, None, None, None]
    total = total + ls["gripper"][:, :, None, :, None, None] + ls["hand"][:, :, None, None, :, None]
    total = total + ls["phase"][:, :, None, None, None, :]
    total = total.flatten(1)  # (F, M), in the order of [c for t in tasks for c in all_captions(t)]
    per_task = total.shape[1] // n_tasks
    lab = labels
    true = true_task * per_task + ((lab["where"] * 2 + lab["gripper"]) * 3 + lab["hand"]) * 3 + lab["phase"]
    rank = (total > total.gather(1, true[:, None])).sum(1)
    out = {"frames": len(frames), "candidates": total.shape[1], "top1": float((rank == 0).float().mean()),
           "top5": float((rank < 5).float().mean()), "chance_top1": 1.0 / total.shape[1]}  # fmt: skip
    out["fact_task"] = float((full["task"][ar, true_task].argmax(1) == lab["task"]).float().mean())
    out["chance_task"] = 1.0 / n_tasks
    for f in C.FACTS:
        out[f"fact_{f}"] = float((full[f][ar, true_task].argmax(1) == lab[f]).float().mean())
        out[f"chance_{f}"] = 1.0 / len(bank.values[f])
    return out


# ---------------------------------------------------------------------------------------------
# Training, checkpoints, train-or-load
# ---------------------------------------------------------------------------------------------


def _trainable(vlm: VLM, head: SigLIPHead) -> dict[str, nn.Parameter]:
    params = {f"vlm.{k}": p for k, p in vlm.named_parameters() if p.requires_grad}
    params.update({f"head.{k}": p for k, p in head.named_parameters()})
    return params


def _state(vlm: VLM, head: SigLIPHead) -> dict:
    sd = {f"vlm.{k}": v for k, v in vlm.trainable_state_dict().items()}
    sd.update({f"head.{k}": v for k, v in head.state_dict().items()})
    return sd


def _load_state(vlm: VLM, head: SigLIPHead, sd: dict) -> None:
    vlm.load_trainable_state_dict({k[4:]: v for k, v in sd.items() if k.startswith("vlm.")})
    head.load_state_dict({k[5:]: v for k, v in sd.items() if k.startswith("head.")})


class _SigLIPLogits(nn.Module):
    """The VLM, its SigLIP head and the clause bank as one forward (views -> per-fact logits), so
    DistributedDataParallel can wrap the whole trained graph."""

    def __init__(self, vlm: VLM, head: SigLIPHead, tasks: list[str], bank: ClauseBank | None):
        super().__init__()
        self.vlm, self.head, self.tasks, self.bank = vlm, head, tasks, bank

    def forward(self, static: torch.Tensor, wrist: torch.Tensor, task: torch.Tensor) -> list[torch.Tensor]:
        step_bank = self.bank or ClauseBank(self.vlm, self.tasks)  # a trainable ("scratch") LM: re-embed each step
        z = self.head.image_embedding(self.vlm, static, wrist)
        return [lg.float() for lg in self.head.logits(z, step_bank, task)]


def lr_at(step: int, cfg: VLMTrainConfig) -> float:
    """Linear warm-up to cfg.lr, then cosine decay to 0 at cfg.steps."""
    return training.warmup_cosine(step, cfg.steps, cfg.lr, cfg.warmup, floor=0.0)


def train(
    data_dir,
    cfg: VLMTrainConfig,
    out_dir,
    log_every: int = 10,
    device="cpu",
    dtype: str = "float32",
    stop_at: int | None = None,
) -> tuple[VLM, SigLIPHead, dict] | None:
    """Pretrain; resumes from ``out_dir/partial.json`` if present. Returns (vlm, head, final metrics).

    ``device`` / ``dtype``: where, and in what compute precision (bfloat16 = autocast; weights and
    checkpoints stay float32), see trivla_min.core.distributed.

    Under torchrun (WORLD_SIZE > 1) each process trains on its rows of every global batch with
    DistributedDataParallel: all ranks draw the same frames and shifts and keep rows
    :meth:`World.shard`; each rank's SigLIP loss is a mean over equally many rows, so DDP's
    average of the gradients is the one-process gradient. Rank 0 alone evaluates and writes the
    run directory (the other ranks return empty metrics); ``batch_size`` must divide by the
    number of processes. A partial checkpoint keeps the two random streams, so a resumed run
    draws what an uninterrupted one would.

    ``stop_at``: stop after that step without finishing, as a kill would (returns None)."""

    dev = resolve_device(device)
    world = init(dev)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _lock = DirLock(out_dir, "train-vlm") if world.is_main else None  # one writer per run directory
    seed_everything(cfg.seed)
    if world.is_main:
        atomic_write_json(out_dir / "config.json", {"train": config_to_dict(cfg), "data": str(data_dir)})
    check_trainable(read_spec(data_dir), data_dir)
    run = _VLMRun(data_dir, cfg, out_dir, dev, world, dtype)
    run.resume()
    world.barrier()  # every rank has read the run directory before rank 0 writes to it
    run.prepare()
    finished = training.run_steps(run.start, cfg.steps, run.step, desc="train-vlm", log_every=log_every,
                                  on_log=run.on_log, save_every=cfg.save_every, save=run.save, stop_at=stop_at,
                                  show=world.is_main)  # fmt: skip
    if not finished:
        if run.logger is not None:
            run.logger.close()
        world.barrier()
        return None
    return run.finish()


class _VLMRun:
    """One ``train`` call's state: frames, VLM and head, optimiser, random streams, log."""

    def __init__(self, data_dir, cfg: VLMTrainConfig, out_dir: Path, dev, world, dtype: str):
        self.data_dir, self.cfg, self.out_dir, self.dev, self.world, self.dtype = (
            data_dir,
            cfg,
            out_dir,
            dev,
            world,
            dtype,
        )
        self.rows = world.shard(cfg.batch_size)  # this rank's rows of each global batch (all rows for one process)
        self.say = print if world.is_main else (lambda *a, **k: None)
        vcfg = cfg.vlm_config()
        self.train_f, self.held_f = load_frames(data_dir, cfg.heldout_fraction, vcfg.image_size)
        self.vlm, self.head = VLM(vcfg).to(dev), SigLIPHead(vcfg.lm_width).to(dev)
        self.params = params = _trainable(self.vlm, self.head)
        scalars = {"head.log_t", "head.bias"}  # temperature and bias: a faster rate (they start far from their optimum)
        decay = [p for n, p in params.items() if p.ndim >= 2]
        no_decay = [p for n, p in params.items() if p.ndim < 2 and n not in scalars]
        self.opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay, "scale": 1.0},
                                      {"params": no_decay, "weight_decay": 0.0, "scale": 1.0},
                                      {"params": [params[n] for n in sorted(scalars)], "weight_decay": 0.0,
                                       "scale": 20.0}], lr=cfg.lr)  # fmt: skip
        self.start = 0
        self.data = {"data": str(data_dir), "data_fingerprint": training.data_fingerprint(data_dir)}  # in each ckpt
        self.gen, self.rng = torch.Generator().manual_seed(cfg.seed * 1000), np.random.default_rng(cfg.seed * 1000)

    def resume(self) -> None:
        """Continue from ``partial.*``: weights, AdamW moments, step and both random streams."""
        out_dir = self.out_dir
        if not (out_dir / "partial.json").is_file():
            return
        sd, saved_cfg, extra = load_checkpoint(out_dir, KIND, name="partial")
        saved = as_saved(VLMTrainConfig.from_dict(saved_cfg))
        training.check_same_config(saved, as_saved(self.cfg), out_dir, "a partial System 2 run")
        training.check_same_data(extra, self.data_dir, out_dir, "a partial System 2 run", out_dir / "partial.json")
        if "rng" not in extra or "rng.torch" not in sd:
            raise ValueError(f"{out_dir} holds a partial run without its random streams (an older version): "
                             "delete partial.* to start again")  # fmt: skip
        _load_state(self.vlm, self.head, sd)
        training.load_optimizer_tensors(self.opt, sd)
        self.start = int(extra["step"])
        self.rng.bit_generator.state = extra["rng"]  # the streams exactly where the interrupted run left them
        self.gen.set_state(sd["rng.torch"].to(torch.uint8))
        self.say(f"resuming {out_dir} from step {self.start}")

    def prepare(self) -> None:
        """Clause labels (embeddings once, for a frozen LM), the DDP-wrapped logits, the log."""
        cfg, train_f, vcfg = self.cfg, self.train_f, self.vlm.cfg
        bank = ClauseBank(self.vlm, train_f.tasks) if vcfg.freeze_lm else None  # frozen LM: clause embeddings once
        self.all_labels = ClauseBank.labels(bank or ClauseBank(self.vlm, train_f.tasks), train_f.facts)
        self.model = wrap_ddp(_SigLIPLogits(self.vlm, self.head, train_f.tasks, bank), self.dev, self.world)
        perm = np.random.default_rng(cfg.seed).permutation(len(self.held_f))
        self.eval_sub = self.held_f.subset(perm[: cfg.eval_frames])
        self.vlm.train()
        start = self.start  # rows past the checkpoint resumed from are logged again: each step once
        keep = lambda r: int(r.get("step") or 0) <= start  # noqa: E731
        self.logger = training.ResumedLog(self.out_dir / "metrics.jsonl", keep) if self.world.is_main else None
        self.t0 = time.perf_counter()

    def step(self, step: int) -> dict:
        cfg, train_f, rows, dev = self.cfg, self.train_f, self.rows, self.dev
        idx = torch.as_tensor(self.rng.choice(len(train_f), cfg.batch_size, replace=False))
        s = random_shift_vlm(train_f.static[idx], cfg.shift, self.gen)[rows]  # the global batch's draws, this rank's
        w = random_shift_vlm(train_f.wrist[idx], cfg.shift, self.gen)[rows]
        idx = idx[rows]
        with autocast(dev, self.dtype):
            logits = self.model(s, w, torch.as_tensor(train_f.task)[idx].to(dev))
        losses = {f: siglip_loss(lg, F.one_hot(self.all_labels[f][idx], lg.shape[1]).bool().to(dev))
                  for f, lg in zip(C.CLAUSE_FACTS, logits)}  # fmt: skip
        loss = sum(losses.values())
        training.set_lr(self.opt, lr_at(step, cfg))  # each group at its scale
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(list(self.params.values()), 1.0)
        check_finite(step + 1, loss, grad_norm, "train-vlm")  # before the update; last checkpoint kept
        self.opt.step()
        world = self.world
        both = world.all_sum(torch.stack([loss.detach(), *(v.detach() for v in losses.values())])) / world.size
        row = {"loss": float(both[0]), **{f"loss_{f}": float(v) for f, v in zip(losses, both[1:])}}  # global batch
        done = step + 1
        if world.is_main and done % cfg.eval_every == 0 and done < cfg.steps:  # rank 0 alone evaluates
            metrics = retrieval(self.vlm, self.head, self.eval_sub)
            self.logger.log(step=done, split="heldout_subset", **metrics)
            print(f"step {done}: loss {row['loss']:.3f} held-out top1 {metrics['top1']:.3f} "
                  f"task {metrics['fact_task']:.3f}")  # fmt: skip
        return row

    def on_log(self, done: int, rows_: list[dict], rate: float) -> None:
        if self.logger is not None:
            mean = {k: float(np.mean([r[k] for r in rows_])) for k in rows_[0]}
            self.logger.log(step=done, lr=lr_at(done - 1, self.cfg), elapsed_s=time.perf_counter() - self.t0, **mean)

    def save(self, done: int) -> None:
        if self.world.is_main:  # the ranks hold identical weights and streams; one writes them
            sd = {
                **_state(self.vlm, self.head),
                **training.optimizer_tensors(self.opt),
                "rng.torch": self.gen.get_state(),
            }
            extra = {"step": done, "rng": self.rng.bit_generator.state, **self.data}
            save_checkpoint(self.out_dir, sd, self.cfg, KIND, extra=extra, name="partial")
        self.world.barrier()

    def finish(self) -> tuple[VLM, SigLIPHead, dict]:
        """Rank 0: the held-out retrieval, the finished checkpoint, the partial one removed."""
        vlm, head, held_f, out_dir, world = self.vlm, self.head, self.held_f, self.out_dir, self.world
        vlm.eval()
        if not world.is_main:  # the other ranks: rank 0 evaluates and writes the run directory
            world.barrier()
            return vlm, head, {}
        metrics = retrieval(vlm, head, held_f)
        metrics["train_seconds"] = time.perf_counter() - self.t0
        metrics["threads"] = torch.get_num_threads()
        metrics["train_frames"], metrics["heldout_episodes"] = len(self.train_f), len(set(held_f.episode.tolist()))
        self.logger.log(step=self.cfg.steps, split="heldout", **metrics)
        self.logger.close()
        extra = {"finished": True, "step": self.cfg.steps, "data": str(self.data_dir), "heldout": metrics,
                 "threads": torch.get_num_threads(), "data_fingerprint": self.data["data_fingerprint"]}  # fmt: skip
        save_checkpoint(out_dir, _state(vlm, head), self.cfg, KIND, extra=extra)
        atomic_write_json(out_dir / "retrieval.json", metrics)
        for p in (out_dir / "partial.json", out_dir / "partial.safetensors"):
            p.unlink(missing_ok=True)
        world.barrier()
        return vlm, head, metrics


def load_vlm(out_dir) -> tuple[VLM, SigLIPHead, dict]:
    """Load a finished run or a shipped checkpoint folder (``checkpoints/system2``, checked against
    MANIFEST.json first): (vlm in eval mode, head, extra with held-out metrics)."""
    verify_if_shipped(out_dir)
    sd, cfg_d, extra = load_checkpoint(out_dir, KIND)
    cfg = VLMTrainConfig.from_dict(cfg_d)
    vlm, head = VLM(cfg.vlm_config()), SigLIPHead(cfg.vlm_config().lm_width)
    _load_state(vlm, head, sd)
    return vlm.eval(), head.eval(), extra


def train_or_load_vlm(
    data_dir, preset: str = "cpu", out_dir=None, vlm_overrides: dict | None = None, **overrides
) -> tuple[VLM, dict]:
    """The run in ``out_dir`` if it finished with the same config, else train it. Returns (vlm, extra).

    ``overrides`` change VLMTrainConfig fields (steps, ...), ``vlm_overrides`` VLMConfig fields (select_layer, ...).
    """
    cfg = VLMTrainConfig.preset(preset, **overrides).resolve(**(vlm_overrides or {}))
    out_dir = Path(out_dir or Path("runs") / f"vlm_{preset}")
    if (out_dir / "model.json").is_file():
        _, saved_cfg, extra = load_checkpoint(out_dir, KIND)
        training.check_same_config(
            as_saved(VLMTrainConfig.from_dict(saved_cfg)), as_saved(cfg), out_dir, "a System 2 model"
        )
        if extra.get("data") != str(data_dir):
            raise ValueError(f"{out_dir} holds a System 2 model trained on {extra.get('data')}, not {data_dir}; "
                             "choose a new --out")  # fmt: skip
        training.check_same_data(extra, data_dir, out_dir, "a System 2 model", out_dir / "model.json")
        vlm, _, extra = load_vlm(out_dir)
        return vlm, extra
    vlm, _, metrics = train(data_dir, cfg, out_dir)
    return vlm.eval(), {"finished": True, "heldout": metrics}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="trivla-min train-vlm", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="demo dataset directory (data_tools.make_demos)")
    ap.add_argument("--preset", default="cpu", help="tiny | cpu | cpu64 | paper")
    ap.add_argument("--out", default=None, help="run directory (default runs/vlm_PRESET)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--select-layer", type=int, default=None, help="LM layer k read and trained at")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--force", action="store_true", help="retrain even if a finished run exists")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="assignments",
                   help="any config field, nested ones dotted: warmup=50, vlm.vit_layers=3 (core.config)")  # fmt: skip
    add_runtime_args(ap)
    a = ap.parse_args(argv)
    a.data = str(resolve_lerobot(a.data))  # a LeRobot v3 directory is converted once (docs/LEROBOT.md)
    if a.threads:
        torch.set_num_threads(a.threads)
    over = {} if a.steps is None else {"steps": a.steps}
    cfg = VLMTrainConfig.preset(a.preset, **over)
    if a.select_layer is not None:
        cfg.resolve(select_layer=a.select_layer)
    try:
        cfg = apply_overrides(cfg, parse_assignments(a.assignments))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out or Path("runs") / f"vlm_{a.preset}")
    print(f"resolved config of {out}:\n{describe(cfg)}")
    if a.force and (out / "model.json").is_file():
        (out / "model.json").unlink(missing_ok=True)  # missing_ok: under torchrun every rank unlinks
    if (out / "model.json").is_file():
        _, saved, extra = load_checkpoint(out, KIND)
        try:
            training.check_same_config(
                as_saved(VLMTrainConfig.from_dict(saved)), as_saved(cfg), out, "a finished System 2 run"
            )
        except ValueError as e:
            print(f"error: {e} (or pass --force to retrain it)", file=sys.stderr)
            return 2
        print(f"{out} already holds this finished run; held-out retrieval: {extra['heldout']}")
        return 0
    try:
        device = resolve_device(a.device)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    _, _, m = train(a.data, cfg, out, device=device, dtype=a.dtype)
    if not m:  # not rank 0 under torchrun: rank 0 evaluates and reports
        return 0
    print(f"held-out retrieval ({m['frames']} frames, {m['candidates']} candidate captions): top1 {m['top1']:.3f} "
          f"top5 {m['top5']:.3f}; per fact: " + ", ".join(f"{k[5:]} {v:.3f}" for k, v in m.items()
          if k.startswith("fact_")))  # fmt: skip
    return 0


if __name__ == "__main__":  # python -m trivla_min.system2.train, e.g. under torchrun (docs/GPU.md)
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
