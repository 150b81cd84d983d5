"""Is the corpus prior real? System 3 and System 2 probed on scenes no model has seen.

    python -m data_tools.make_demos --suite mt10 --episodes-per-task 4 --probe-set --out data/probe_mt10
    trivla-min probes --video checkpoints/system3 --vlm checkpoints/system2 \\
        --data data/probe_mt10 data/probe_other data/probe_transfer --out results/prior_probes.json

Probe sets (``make_demos --probe-set``) are expert episodes on MetaWorld's held-out variations
40-49, which no corpus episode, no demonstration and no trainer uses (the trainers refuse them).
For each set and each System 3 (the one given, and the same architecture with random weights:
what the architecture alone gives), a ridge probe (trivla_min.system3.probes, lambda by grouped
cross-validation over episodes) maps features of the CURRENT frame s_t to the hand's and the
object's displacement k steps ahead, fitted on the first slots of each task and scored on the
last ``--heldout-slots`` (R^2). Features: ``one_step`` F_p of both views, ``clean_latent`` the
autoencoder latent of the clean current frame. For System 2, caption retrieval (trivla_min.system2.train)
on every frame of each set, against the same architecture with random weights.

Probes that can tell a future from a readable present (every row records its N, dimension and
penalty, and a 95% interval resampling held-out episodes):

- baselines: ``clean_latent`` and ``clean_task`` (the clean latent plus the task one-hot: F_p sees
  the instruction, the clean latent does not), and the same architecture with random weights;
- targets: the current hand position (k = 0, a sanity check every feature set should pass), the
  hand's and the object's displacement k steps ahead (on clean expert episodes a function of the
  current state: this measures readability, not foresight), the demonstration's next 10 actions
  (the policy's own chunk), and the autoencoder latents of the true future frames of the static
  view (whose ceiling is the future itself);
- readers: the ridge on pooled F_p, and a small attention probe over F_p's tokens (the policy reads
  F_p by attention), against the same probe on the clean latent's tokens;
- ``--feature-blocks`` reads other up blocks of the UNet.

The paired differences F_p - clean latent + task (ridge) and F_p - clean latent (attention) are
in the record's ``video_meta``, with intervals from the same episode draws.

The object position is simulator truth: here it is a probe TARGET, never an input of any model.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from trivla_min.core.record import write_record
from trivla_min.core.utils import atomic_write_json, config_to_dict, seed_everything
from trivla_min.data.dataset import VIEWS, read_spec
from trivla_min.system2.train import Frames, SigLIPHead, load_frames, load_vlm, retrieval
from trivla_min.system2.vlm import VLM
from trivla_min.system3.probes import attention_probe_predict, bootstrap_r2, r2, ridge_cv_predict
from trivla_min.system3.train import VideoData, VideoTrainConfig, load_video_model
from trivla_min.system3.video import VideoModel


def _targets(data, feats: dict, k: int) -> dict[str, np.ndarray]:
    """Displacements p_{t+k} - p_t of the hand (state[:3]) and of the object (privileged[4:7])."""
    out = {"hand": [], "object": []}
    for ep, t in zip(feats["episode"], feats["t"]):
        s = data.state[ep]
        priv = np.asarray(data.ds.array(int(ep), "privileged"))
        j = min(t + k, len(s) - 1)
        out["hand"].append(s[j, :3] - s[t, :3])
        out["object"].append(priv[j, 4:7] - priv[t, 4:7])
    return {n: np.array(v, np.float64) for n, v in out.items()}


@torch.no_grad()
def _inputs(model, data, episodes: list[int], every: int, blocks, pool: int = 4, batch: int = 64) -> dict:
    """Per frame s_t (t = 0, every, ...) of ``episodes``: F_p (pooled for the ridge, and as tokens
    for the attention probe), the clean latent (flat and as tokens), the task, and the targets a
    predictor can know: the current hand position, the demonstration's next 10 actions (the
    policy's own chunk) and the latents of the true future frames of the static view."""
    wins = [(ep, t) for ep in episodes for t in range(0, data.lengths[ep], every)]
    tasks = sorted({e["task"] for e in data.ds.episodes})
    acc: dict[str, list] = {k: [] for k in ("one_step", "fp_tokens", "clean_latent", "clean_tokens", "future_latent")}
    for i in range(0, len(wins), batch):
        chunk = wins[i : i + batch]
        views = {v: torch.stack([data.frames[ep][v][t] for ep, t in chunk]) for v in VIEWS}
        texts = [data.instructions[ep] for ep, _ in chunk]
        fp = {v: model.features(views[v], texts, blocks=blocks) for v in VIEWS}  # (B, T, C, H_p, W_p)
        z = {v: model.autoencoder.encode(views[v]) for v in VIEWS}  # (B, C_z, h, w)
        acc["one_step"].append(torch.cat([F.adaptive_avg_pool3d(fp[v], (fp[v].shape[2], pool, pool)).flatten(1)
                                          for v in VIEWS], 1))  # fmt: skip
        acc["fp_tokens"].append(torch.cat([fp[v].permute(0, 1, 3, 4, 2).flatten(1, 3) for v in VIEWS], 1))
        acc["clean_latent"].append(torch.cat([z[v].flatten(1) for v in VIEWS], 1))
        acc["clean_tokens"].append(torch.cat([z[v].flatten(2).transpose(1, 2) for v in VIEWS], 1))
        fut = torch.stack([data.frames[ep]["static"][data.future_index(ep, t)] for ep, t in chunk])  # (B, T, 3, H, W)
        acc["future_latent"].append(model.autoencoder.encode(fut.flatten(0, 1)).view(len(chunk), -1))
    out = {k: torch.cat(v).numpy().astype(np.float64 if k in ("one_step", "clean_latent") else np.float32)
           for k, v in acc.items()}  # fmt: skip
    out["episode"] = np.array([ep for ep, _ in wins])
    out["t"] = np.array([t for _, t in wins])
    task = np.array([tasks.index(data.ds.episodes[ep]["task"]) for ep, _ in wins])
    out["clean_task"] = np.concatenate([out["clean_latent"], np.eye(len(tasks))[task]], 1)
    actions = [np.asarray(data.ds.array(int(ep), "action")) for ep in range(len(data.ds))]
    out["action_chunk"] = np.stack([actions[ep][np.minimum(np.arange(t, t + 10), len(actions[ep]) - 1)].ravel()
                                    for ep, t in wins]).astype(np.float64)  # fmt: skip
    out["hand_position"] = np.stack([data.state[ep][t, :3] for ep, t in wins]).astype(np.float64)
    return out


RIDGE_SETS = ("one_step", "clean_latent", "clean_task")  # clean_task: the clean latent + the task one-hot
ATTENTION = {"one_step": "fp_tokens", "clean_latent": "clean_tokens"}  # token sets the attention probe reads
ATTENTION_TARGETS = (("hand", 8), ("action_chunk", 10))


def video_probe(model, data_dir, ks=(4, 8, 16), heldout_slots: int = 1, every: int = 2, blocks=None,
                n_boot: int = 1000) -> tuple[list[dict], dict]:  # fmt: skip
    """(rows, meta) of the probes on one probe set. Each row {features, target, k, r2, ci95, probe,
    lambda, dim}: ridge rows first for every feature set (lambda by grouped cross-validation over
    training episodes), then the attention probe's; ``ci95`` resamples held-out episodes. meta:
    N, episodes, dimensions, blocks read, and the paired differences F_p - clean latent + task
    (ridge) and F_p - clean latent (attention) with their intervals."""
    cfg = VideoTrainConfig(video=config_to_dict(model.cfg), heldout_slots=heldout_slots)  # every task, every episode
    data = VideoData(data_dir, cfg)
    blocks = tuple(blocks if blocks is not None else model.cfg.unet.feature_blocks)
    tr = _inputs(model, data, data.train, every, blocks)
    te = _inputs(model, data, data.heldout, every, blocks)
    ytr, yte = {("hand_position", 0): tr["hand_position"]}, {("hand_position", 0): te["hand_position"]}
    for k in ks:
        for name, y in _targets(data, tr, k).items():
            ytr[(name, k)] = y
        for name, y in _targets(data, te, k).items():
            yte[(name, k)] = y
    for key, k in (("action_chunk", 10), ("future_latent", data.stride * data.frames_T)):
        ytr[(key, k)], yte[(key, k)] = tr[key].astype(np.float64), te[key].astype(np.float64)
    preds: dict = {key: {} for key in ytr}
    lam: dict = {}
    for feat in RIDGE_SETS:
        for key, (pred, lam_) in ridge_cv_predict(tr[feat], ytr, tr["episode"], te[feat]).items():
            preds[key][f"ridge:{feat}"], lam[(key, feat)] = pred, lam_
    for key in (k for k in ATTENTION_TARGETS if k in ytr):
        for feat, tok in ATTENTION.items():
            preds[key][f"attention:{feat}"] = attention_probe_predict(tr[tok], ytr[key], te[tok])
    rows, paired = [], []
    for key, by in preds.items():
        ci = bootstrap_r2(yte[key], by, te["episode"], n_boot=n_boot)
        for name, pred in by.items():
            probe, feat = name.split(":")
            ridge = probe == "ridge"
            rows.append({"features": feat, "target": key[0], "k": int(key[1]), "r2": r2(yte[key], pred),
                         "ci95": ci[name], "probe": probe, "lambda": lam[(key, feat)] if ridge else None,
                         "dim": int(tr[feat].shape[1]) if ridge else list(tr[ATTENTION[feat]].shape[1:])})  # fmt: skip
        for a, b in (("ridge:one_step", "ridge:clean_task"), ("attention:one_step", "attention:clean_latent")):
            if a in by and b in by:
                diff = r2(yte[key], by[a]) - r2(yte[key], by[b])
                paired.append({"target": key[0], "k": int(key[1]), "a": a, "b": b, "diff": diff,
                               "ci95": ci[f"{a} - {b}"]})  # fmt: skip
    rows.sort(key=lambda r: r["probe"] != "ridge")  # ridge rows first: readers that take the first match
    meta = {"n_train": int(len(tr["t"])), "n_test": int(len(te["t"])), "train_episodes": len(data.train),
            "test_episodes": len(data.heldout), "every": every, "blocks": list(blocks), "n_boot": n_boot,
            "dims": {f: int(tr[f].shape[1]) for f in RIDGE_SETS}, "paired": paired}  # fmt: skip
    return rows, meta


def vlm_retrieval(vlm, head, data_dir) -> dict:
    """Caption retrieval (trivla_min.system2.train.retrieval) on every frame of a probe set."""
    train_f, held_f = load_frames(data_dir, heldout_fraction=0.5, image_size=vlm.cfg.image_size)
    return retrieval(vlm, head, _concat(train_f, held_f))  # none of these frames was trained on


def _concat(a: Frames, b: Frames) -> Frames:
    return Frames(
        torch.cat([a.static, b.static]), torch.cat([a.wrist, b.wrist]), a.facts + b.facts, a.captions + b.captions,
        np.concatenate([a.task, b.task]), np.concatenate([a.episode, b.episode]),
        np.concatenate([a.progress, b.progress]), np.concatenate([a.privileged, b.privileged]),
        np.concatenate([a.state, b.state]), a.tasks,
    )  # fmt: skip


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trivla-min probes", description=__doc__.split("\n\n")[0])
    p.add_argument("--video", type=Path, help="System 3 run or shipped checkpoint (e.g. checkpoints/system3)")
    p.add_argument("--vlm", type=Path, help="System 2 run or shipped checkpoint (e.g. checkpoints/system2)")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="probe sets (make_demos --probe-set)")
    p.add_argument("--heldout-slots", type=int, default=1, help="last slots of each task scored (default 1)")
    p.add_argument(
        "--feature-t",
        type=float,
        default=None,
        help="System 3's one-step noise level t' for F_p (default: the model's, 1 = pure noise)",
    )
    p.add_argument("--feature-blocks", help="System 3's up blocks to read, e.g. 0,1 (default: the model's)")
    p.add_argument("--episodes-every", type=int, default=2, help="probe every k-th frame of each episode")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, help="write the results as JSON")
    p.add_argument("--record", type=Path, help="write a result record (trivla_min.core.record), e.g. results/X.json")
    return p


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    torch.set_num_threads(a.threads)
    for d in a.data:
        if not read_spec(d).get("evaluation_only"):
            raise SystemExit(f"error: {d} is not a probe set (make it with make_demos --probe-set)")
    result = {"video": {}, "vlm": {}, "threads": a.threads}
    if a.video:
        trained = load_video_model(a.video)
        if a.feature_t is not None:
            trained.cfg = replace(trained.cfg, feature_t=a.feature_t)  # checked by VideoConfig
        blocks = None if a.feature_blocks is None else tuple(int(m) for m in a.feature_blocks.split(","))
        n_up = len(trained.cfg.unet.widths)
        if blocks is not None and (not blocks or not all(0 <= m < n_up for m in blocks)):
            raise ValueError(f"--feature-blocks {a.feature_blocks!r}: up blocks of this System 3 are 0..{n_up - 1}")
        seed_everything(0)
        models = {"pretrained": trained, "random_init": VideoModel(trained.cfg).eval()}
        for d in a.data:
            for name, m in models.items():
                rows, meta = video_probe(m, d, heldout_slots=a.heldout_slots, every=a.episodes_every, blocks=blocks)
                result["video"].setdefault(d.name, {})[name] = rows
                result.setdefault("video_meta", {}).setdefault(d.name, {})[name] = meta
                for pr in meta["paired"]:
                    print(f"  {pr['a']} - {pr['b']} {pr['target']} k={pr['k']}: {pr['diff']:+.3f} "
                          f"({pr['ci95'][0]:+.3f} to {pr['ci95'][1]:+.3f})", flush=True)  # fmt: skip
                best = {(r["features"], r["target"]): r["r2"] for r in rows if r["k"] == 8 and r["probe"] == "ridge"}
                print(f"System 3 {name:<11} {d.name:<16} k=8 R^2  hand: F_p {best[('one_step', 'hand')]:+.3f} "
                      f"clean {best[('clean_latent', 'hand')]:+.3f}   object: F_p {best[('one_step', 'object')]:+.3f} "
                      f"clean {best[('clean_latent', 'object')]:+.3f}", flush=True)  # fmt: skip
    if a.vlm:
        vlm, head, _ = load_vlm(a.vlm)
        seed_everything(0)
        rand = (VLM(vlm.cfg).eval(), SigLIPHead(vlm.cfg.lm_width).eval())
        for d in a.data:
            for name, (v, h) in {"pretrained": (vlm, head), "random_init": rand}.items():
                r = vlm_retrieval(v, h, d)
                result["vlm"].setdefault(d.name, {})[name] = r
                facts = " ".join(f"{k[5:]} {v:.2f}" for k, v in r.items() if k.startswith("fact_"))
                print(f"System 2 {name:<11} {d.name:<16} top1 {r['top1']:.3f} (chance {r['chance_top1']:.4f}) "
                      f"{facts}", flush=True)  # fmt: skip
    if a.out:
        atomic_write_json(a.out, result)
    if a.record:
        result["inputs"] = {"video": str(a.video) if a.video else None, "vlm": str(a.vlm) if a.vlm else None,
                            "data": [str(d) for d in a.data], "heldout_slots": a.heldout_slots,
                            "feature_t": trained.cfg.feature_t if a.video else None,
                            "feature_blocks": a.feature_blocks, "episodes_every": a.episodes_every}  # fmt: skip
        command = "trivla-min probes " + " ".join(map(str, argv if argv is not None else sys.argv[1:]))
        print(f"recorded {write_record(a.record, 'prior_probes', result, command)}")
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
