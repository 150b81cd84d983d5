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

The object position is simulator truth: here it is a probe TARGET, never an input of any model.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from trivla_min.core.record import write_record
from trivla_min.core.utils import atomic_write_json, config_to_dict, seed_everything
from trivla_min.data.dataset import read_spec
from trivla_min.system2.train import Frames, SigLIPHead, load_frames, load_vlm, retrieval
from trivla_min.system2.vlm import VLM
from trivla_min.system3.probes import probe_features, r2, ridge_cv_predict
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


def video_probe(model, data_dir, ks=(4, 8, 16), heldout_slots: int = 1, every: int = 2) -> list[dict]:
    """R^2 rows {features, target, k, r2} of the ridge probes on one probe set."""
    cfg = VideoTrainConfig(video=config_to_dict(model.cfg), heldout_slots=heldout_slots)  # every task, every episode
    data = VideoData(data_dir, cfg)
    tr = probe_features(model, data, data.train, every=every)
    te = probe_features(model, data, data.heldout, every=every)
    rows = []
    ytr, yte = {}, {}
    for k in ks:
        for name, y in _targets(data, tr, k).items():
            ytr[(k, name)] = y
        for name, y in _targets(data, te, k).items():
            yte[(k, name)] = y
    for feat in ("one_step", "clean_latent"):
        preds = ridge_cv_predict(tr[feat], ytr, tr["episode"], te[feat])
        for (k, target), (pred, _) in preds.items():
            rows.append({"features": feat, "target": target, "k": int(k), "r2": r2(yte[(k, target)], pred)})
    return rows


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


def main(argv: list[str] | None = None) -> int:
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
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, help="write the results as JSON")
    p.add_argument("--record", type=Path, help="write a result record (trivla_min.core.record), e.g. results/X.json")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    for d in a.data:
        if not read_spec(d).get("evaluation_only"):
            raise SystemExit(f"error: {d} is not a probe set (make it with make_demos --probe-set)")
    result = {"video": {}, "vlm": {}, "threads": a.threads}
    if a.video:
        trained = load_video_model(a.video)
        if a.feature_t is not None:
            trained.cfg = replace(trained.cfg, feature_t=a.feature_t)  # checked by VideoConfig
        seed_everything(0)
        models = {"pretrained": trained, "random_init": VideoModel(trained.cfg).eval()}
        for d in a.data:
            for name, m in models.items():
                rows = video_probe(m, d, heldout_slots=a.heldout_slots)
                result["video"].setdefault(d.name, {})[name] = rows
                best = {(r["features"], r["target"]): r["r2"] for r in rows if r["k"] == 8}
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
                            "feature_t": trained.cfg.feature_t if a.video else None}  # fmt: skip
        command = "trivla-min probes " + " ".join(map(str, argv if argv is not None else sys.argv[1:]))
        print(f"recorded {write_record(a.record, 'prior_probes', result, command)}")
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
