"""Vision-language pretraining of System 2 on simulator captions (SigLIP's sigmoid loss).

For a batch of B frames with captions c_j (:mod:`trivla_min.captions`)::

    z_i = normalize(W pool(VLM_k([CLS, <img:static>, I^static, <img:wrist>, I^wrist, SEP])))   image i
    u_j = normalize(pool(LM_k([CLS, c_j, SEP])))                          caption j, same frozen LM
    L   = -(1/B) sum_ij log sigmoid(y_ij (t z_i . u_j + b)),   y_ij = +1 if c_i == c_j else -1

Both sides are read at the LM's ``select_layer`` k, the layer the policy will read: the vision
tower, connector and view markers learn to put what the captions say into the frozen LM's layer-k
space. Frames of one episode share captions, so y_ij marks every equal caption as a positive
(SigLIP's labels, made multi-positive). t = exp(t'), t' and b are learned (SigLIP: log 10, -10).

Held-out episodes: the last ``heldout_fraction`` of each task's episodes (by slot) are never
trained on; image-to-text retrieval is measured on them against every caption the tasks can have.

    trivla-min train-vlm --data data/mt10_dev --preset cpu --out runs/vlm_cpu
    vlm, info = train_or_load_vlm("data/mt10_dev", "cpu", "runs/vlm_cpu")
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trivla_min import captions as C
from trivla_min.utils import (
    JsonlLogger,
    atomic_write_json,
    config_from_dict,
    config_to_dict,
    load_checkpoint,
    progress,
    save_checkpoint,
    seed_everything,
)
from trivla_min.vlm import VLM, VLMConfig, pool

KIND = "system2-vlm"


@dataclass
class VLMTrainConfig:
    """Pretraining settings; ``vlm`` holds the resolved VLMConfig as a dict."""

    vlm_preset: str = "cpu"  # VLMConfig preset the run starts from
    vlm: dict = dataclasses.field(default_factory=dict)  # resolved VLMConfig (filled by resolve())
    steps: int = 400  # optimizer steps (about 0.7 s CPU each at batch 32, one thread)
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

    def __post_init__(self):
        for name in ("steps", "batch_size", "eval_every", "save_every", "eval_frames"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"VLMTrainConfig.{name} must be a positive int, got {v!r}")
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be >= 2 for a contrastive loss, got {self.batch_size}")
        if not 0 < self.heldout_fraction < 1:
            raise ValueError(f"heldout_fraction must be in (0, 1), got {self.heldout_fraction}")
        if self.lr <= 0:
            raise ValueError(f"lr must be positive, got {self.lr}")

    @classmethod
    def preset(cls, name: str, **overrides) -> VLMTrainConfig:
        presets = {
            "tiny": dict(vlm_preset="tiny", steps=6, batch_size=8, warmup=2, eval_every=3, save_every=3,
                         eval_frames=32),
            "cpu": dict(),
            "cpu64": dict(vlm_preset="cpu64"),
            "paper": dict(vlm_preset="paper", steps=20000, batch_size=256, lr=3e-4),
        }  # fmt: skip
        if name not in presets:
            raise ValueError(f"unknown train-vlm preset {name!r}; choose from {sorted(presets)}")
        return cls(**{**presets[name], **overrides}).resolve()

    def resolve(self, **vlm_overrides) -> VLMTrainConfig:
        base = config_to_dict(VLMConfig.preset(self.vlm_preset))
        self.vlm = config_to_dict(VLMConfig(**{**base, **self.vlm, **vlm_overrides}))
        self.vlm["views"] = list(self.vlm["views"])
        return self

    def vlm_config(self) -> VLMConfig:
        return config_from_dict(VLMConfig, self.vlm)


class SigLIPHead(nn.Module):
    """z = normalize(W pool(h_k)); logits = exp(t') z . u + b."""

    def __init__(self, width: int):
        super().__init__()
        self.proj = nn.Linear(width, width)
        self.log_t = nn.Parameter(torch.tensor(math.log(10.0)))
        self.bias = nn.Parameter(torch.tensor(-10.0))

    def image_embedding(self, vlm: VLM, static: torch.Tensor, wrist: torch.Tensor) -> torch.Tensor:
        q, mask = vlm(static, wrist, [""] * static.shape[0])  # views only: no instruction to copy the task from
        return F.normalize(self.proj(pool(q, mask)), dim=-1)  # (B, D)

    def logits(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.log_t.exp() * z @ u.T + self.bias  # (B, M)


def siglip_loss(logits: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
    """-(1/B) sum_ij log sigmoid(y_ij logits_ij), y = +1 on positives, -1 elsewhere."""
    y = positive.to(logits.dtype) * 2 - 1
    return -F.logsigmoid(y * logits).sum() / logits.shape[0]


@torch.no_grad()
def caption_embeddings(vlm: VLM, texts: list[str], batch: int = 256) -> torch.Tensor:
    """u = normalize(pool(LM_k([CLS, c, SEP]))): (M, D)."""
    out = []
    for i in range(0, len(texts), batch):
        h, m = vlm.text_states(texts[i : i + batch])
        out.append(F.normalize(pool(h, m), dim=-1))
    return torch.cat(out)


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
    """All frames of a dataset, split by episode into (train, heldout): the last slots of each task held out."""
    from trivla_min.dataset import DemoDataset

    ds = DemoDataset(data_dir)
    if image_size is not None and ds.image_size != image_size:
        raise ValueError(f"dataset {data_dir} has {ds.image_size} px frames, the VLM expects {image_size} px")
    per_task = ds.spec["episodes_per_task"]
    n_held = max(1, int(round(heldout_fraction * per_task))) if per_task > 1 else 0
    cols = {k: [] for k in ("static", "wrist", "facts", "captions", "task", "episode", "progress", "priv", "state")}
    held = []
    for i, rec in enumerate(ds.episodes):
        priv = np.asarray(ds.array(i, "privileged"), dtype=np.float32)
        n = len(priv)
        prog = np.arange(n) / max(1, n - 1)
        cols["static"].append(torch.from_numpy(np.asarray(ds.array(i, "static")).transpose(0, 3, 1, 2).copy()))
        cols["wrist"].append(torch.from_numpy(np.asarray(ds.array(i, "wrist")).transpose(0, 3, 1, 2).copy()))
        f = [C.facts(rec["task"], priv[t], prog[t]) for t in range(n)]
        cols["facts"] += f
        cols["captions"] += [C.render(x) for x in f]
        cols["task"].append(np.full(n, ds.tasks.index(rec["task"])))
        cols["episode"].append(np.full(n, i))
        cols["progress"].append(prog)
        cols["priv"].append(priv)
        cols["state"].append(np.asarray(ds.array(i, "state"), dtype=np.float32))
        held.append(np.full(n, rec["slot"] >= per_task - n_held))
    frames = Frames(
        torch.cat(cols["static"]), torch.cat(cols["wrist"]), cols["facts"], cols["captions"],
        np.concatenate(cols["task"]), np.concatenate(cols["episode"]), np.concatenate(cols["progress"]),
        np.concatenate(cols["priv"]), np.concatenate(cols["state"]), list(ds.tasks),
    )  # fmt: skip
    held = np.concatenate(held)
    return frames.subset(np.flatnonzero(~held)), frames.subset(np.flatnonzero(held))


def random_shift(x: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """DrQ's augmentation on uint8 (B, 3, H, W): replicate-pad by ``pad`` and crop back at a random offset."""
    if pad == 0:
        return x
    b, _, h, w = x.shape
    xp = F.pad(x.float(), (pad,) * 4, mode="replicate")
    ox = torch.randint(0, 2 * pad + 1, (b,), generator=gen)
    oy = torch.randint(0, 2 * pad + 1, (b,), generator=gen)
    rows = (oy[:, None] + torch.arange(h)[None])[:, None, :, None].expand(b, 3, h, w + 2 * pad)
    xp = xp.gather(2, rows)
    cols = (ox[:, None] + torch.arange(w)[None])[:, None, None, :].expand(b, 3, h, w)
    return xp.gather(3, cols).to(torch.uint8)


# ---------------------------------------------------------------------------------------------
# Evaluation: image-to-text retrieval on held-out episodes
# ---------------------------------------------------------------------------------------------


@torch.no_grad()
def image_embeddings(vlm: VLM, head: SigLIPHead, frames: Frames, batch: int = 128) -> torch.Tensor:
    was = vlm.training
    vlm.eval()
    z = [head.image_embedding(vlm, frames.static[i : i + batch], frames.wrist[i : i + batch])
         for i in range(0, len(frames), batch)]  # fmt: skip
    vlm.train(was)
    return torch.cat(z)


@torch.no_grad()
def retrieval(vlm: VLM, head: SigLIPHead, frames: Frames) -> dict:
    """Top-1/top-5 over all captions of the dataset's tasks, and per-fact accuracy (one fact varied).

    Chance: 1 / (number of candidate captions) for top-1; 1 / (values of the fact) per fact.
    """
    z = image_embeddings(vlm, head, frames)  # (F, D)
    pool_caps = [c for t in frames.tasks for c in C.all_captions(t)]
    index = {c: i for i, c in enumerate(pool_caps)}
    u = caption_embeddings(vlm, pool_caps)  # (M, D)
    sims = z @ u.T  # (F, M); ranking needs no temperature or bias
    true = torch.tensor([index[c] for c in frames.captions])
    rank = (sims > sims.gather(1, true[:, None])).sum(1)  # 0 = retrieved first
    out = {
        "frames": len(frames),
        "candidates": len(pool_caps),
        "top1": float((rank == 0).float().mean()),
        "top5": float((rank < 5).float().mean()),
        "chance_top1": 1.0 / len(pool_caps),
    }
    task_ok = []  # task fact: the true caption against the same facts under every other task
    for fact, values in C.FACTS.items():
        ok = []
        for i, f in enumerate(frames.facts):
            cand = [index[c] for c in C.variants(f, fact)]
            ok.append(int(np.argmax(sims[i, cand].numpy())) == values.index(f[fact]))
        out[f"fact_{fact}"] = float(np.mean(ok))
        out[f"chance_{fact}"] = 1.0 / len(values)
    for i, f in enumerate(frames.facts):
        cand = []
        for t in frames.tasks:
            g = {**f, "task": C.canonical_instruction(t), "noun": C.object_noun(t)}
            cand.append(index[C.render(g)])
        task_ok.append(int(np.argmax(sims[i, cand].numpy())) == int(frames.task[i]))
    out["fact_task"] = float(np.mean(task_ok))
    out["chance_task"] = 1.0 / len(frames.tasks)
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


def _opt_state(opt: torch.optim.Optimizer, params: dict) -> dict:
    names = {id(p): n for n, p in params.items()}
    out = {}
    for p, st in opt.state.items():
        for k, v in st.items():
            out[f"opt.{names[id(p)]}.{k}"] = torch.as_tensor(v)
    return out


def _load_opt_state(opt: torch.optim.Optimizer, params: dict, sd: dict) -> None:
    for n, p in params.items():
        st = {
            k.rsplit(".", 1)[1]: v
            for k, v in sd.items()
            if k.startswith(f"opt.{n}.") and k.count(".") == n.count(".") + 2
        }  # noqa: E501
        if st:
            opt.state[p] = st


def lr_at(step: int, cfg: VLMTrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    frac = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, frac)))


def train(data_dir, cfg: VLMTrainConfig, out_dir, log_every: int = 10) -> tuple[VLM, SigLIPHead, dict]:
    """Pretrain; resumes from ``out_dir/partial.json`` if present. Returns (vlm, head, final metrics)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(cfg.seed)
    vcfg = cfg.vlm_config()
    atomic_write_json(out_dir / "config.json", {"train": config_to_dict(cfg), "data": str(data_dir)})
    train_f, held_f = load_frames(data_dir, cfg.heldout_fraction, vcfg.image_size)
    vlm, head = VLM(vcfg), SigLIPHead(vcfg.lm_width)
    params = _trainable(vlm, head)
    decay = [p for n, p in params.items() if p.ndim >= 2]
    no_decay = [p for n, p in params.items() if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay,
                             "weight_decay": 0.0}], lr=cfg.lr)  # fmt: skip
    start = 0
    if (out_dir / "partial.json").is_file():
        sd, saved_cfg, extra = load_checkpoint(out_dir, KIND, name="partial")
        if saved_cfg == config_to_dict(cfg):
            _load_state(vlm, head, sd)
            _load_opt_state(opt, params, sd)
            start = int(extra["step"])
            print(f"resuming {out_dir} from step {start}")
    uniq = sorted(set(train_f.captions))
    cap_id = torch.tensor([uniq.index(c) for c in train_f.captions])
    u_all = None if not vcfg.freeze_lm else caption_embeddings(vlm, uniq)  # frozen LM: once
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + start)
    rng = np.random.default_rng(cfg.seed * 1000 + start)
    eval_sub = held_f.subset(np.random.default_rng(cfg.seed).permutation(len(held_f))[: cfg.eval_frames])
    metrics = {}
    vlm.train()
    logger = JsonlLogger(out_dir / "metrics.jsonl")
    t0 = time.perf_counter()
    for step in progress(range(start, cfg.steps), desc="train-vlm", total=cfg.steps, disable=None):
        idx = torch.as_tensor(rng.choice(len(train_f), cfg.batch_size, replace=False))
        s = random_shift(train_f.static[idx], cfg.shift, gen)
        w = random_shift(train_f.wrist[idx], cfg.shift, gen)
        ids = cap_id[idx]
        u = u_all[ids] if u_all is not None else F.normalize(pool(*vlm.text_states([uniq[i] for i in ids])), dim=-1)
        z = head.image_embedding(vlm, s, w)
        loss = siglip_loss(head.logits(z, u), ids[:, None] == ids[None, :])
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(list(params.values()), 1.0)
        opt.step()
        done = step + 1
        if done % log_every == 0 or done == cfg.steps:
            logger.log(step=done, loss=float(loss.detach()), lr=lr_at(step, cfg), t=float(head.log_t.detach().exp()),
                       b=float(head.bias.detach()), elapsed_s=time.perf_counter() - t0)  # fmt: skip
        if done % cfg.eval_every == 0 and done < cfg.steps:
            metrics = retrieval(vlm, head, eval_sub)
            logger.log(step=done, split="heldout_subset", **metrics)
            print(f"step {done}: loss {float(loss.detach()):.3f} held-out top1 {metrics['top1']:.3f} "
                  f"task {metrics['fact_task']:.3f}")  # fmt: skip
        if done % cfg.save_every == 0 and done < cfg.steps:
            sd = {**_state(vlm, head), **_opt_state(opt, params)}
            save_checkpoint(out_dir, sd, cfg, KIND, extra={"step": done}, name="partial")
    vlm.eval()
    metrics = retrieval(vlm, head, held_f)
    metrics["train_seconds"] = time.perf_counter() - t0
    metrics["threads"] = torch.get_num_threads()
    metrics["train_frames"], metrics["heldout_episodes"] = len(train_f), len(set(held_f.episode.tolist()))
    logger.log(step=cfg.steps, split="heldout", **metrics)
    logger.close()
    save_checkpoint(out_dir, _state(vlm, head), cfg, KIND, extra={"finished": True, "step": cfg.steps,
                    "data": str(data_dir), "heldout": metrics})  # fmt: skip
    atomic_write_json(out_dir / "retrieval.json", metrics)
    for p in (out_dir / "partial.json", out_dir / "partial.safetensors"):
        p.unlink(missing_ok=True)
    return vlm, head, metrics


def load_vlm(out_dir) -> tuple[VLM, SigLIPHead, dict]:
    """Load a finished run: (vlm in eval mode, head, extra with held-out metrics)."""
    sd, cfg_d, extra = load_checkpoint(out_dir, KIND)
    cfg = config_from_dict(VLMTrainConfig, cfg_d)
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
        if saved_cfg == config_to_dict(cfg) and extra.get("finished") and extra.get("data") == str(data_dir):
            vlm, _, extra = load_vlm(out_dir)
            return vlm, extra
        print(f"{out_dir} holds a different VLM run: retraining")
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
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    over = {} if a.steps is None else {"steps": a.steps}
    cfg = VLMTrainConfig.preset(a.preset, **over)
    if a.select_layer is not None:
        cfg.resolve(select_layer=a.select_layer)
    out = Path(a.out or Path("runs") / f"vlm_{a.preset}")
    if a.force and (out / "model.json").is_file():
        (out / "model.json").unlink()
    if (out / "model.json").is_file():
        _, saved, extra = load_checkpoint(out, KIND)
        if saved == config_to_dict(cfg) and extra.get("finished"):
            print(f"{out} already holds this finished run; held-out retrieval: {extra['heldout']}")
            return 0
    _, _, m = train(a.data, cfg, out)
    print(f"held-out retrieval ({m['frames']} frames, {m['candidates']} candidate captions): top1 {m['top1']:.3f} "
          f"top5 {m['top5']:.3f}; per fact: " + ", ".join(f"{k[5:]} {v:.3f}" for k, v in m.items()
          if k.startswith("fact_")))  # fmt: skip
    return 0
