"""Pretraining System 2 and System 3 on the 47-task corpus, and shipping them: ``trivla-min pretrain``.

    python -m data_tools.make_corpus --out data/corpus_mt50                    # ~2,070 episodes
    trivla-min pretrain --corpus data/corpus_mt50 --out runs/pretrain           # both systems
    trivla-min pretrain --corpus data/corpus_mt50 --out runs/pretrain --systems 3   # one per core:
    trivla-min pretrain --corpus data/corpus_mt50 --out runs/pretrain --systems 2   # two shells
    trivla-min pretrain --corpus data/corpus_mt50 --out runs/pretrain --ship   # -> checkpoints/

The analogue of TriVLA's priors (SVD fine-tuned on large video corpora, Eagle-2 pretrained on
image-text): System 3 (``video`` preset ``fast``) learns the dynamics of 47 MetaWorld tasks under
varied behaviour, System 2 (``vlm`` preset ``fast``) learns to caption their frames. Both are
train-or-load and resumable: rerun the same command after an interruption and it continues
(System 3 bit-identically; System 2 from its last partial checkpoint). ``--ship`` copies the
finished models into ``checkpoints/system3`` and ``checkpoints/system2`` and records them in
``checkpoints/MANIFEST.json`` (sha256 of every file, this command, the commit, the corpus'
fingerprint); the chapters and the README's main job load them from there.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import torch

from trivla_min.core import checkpoints as ck
from trivla_min.core.record import write_record
from trivla_min.core.utils import atomic_write_json, read_json, read_json_object
from trivla_min.system2.train import train_or_load_vlm
from trivla_min.system3.train import VideoData, VideoTrainConfig, evaluate, train_or_load_video

VIDEO_FILES = ["model.json", "model.safetensors", "config.json", "metrics.jsonl", "eval.json", "corpus.json"]
VLM_FILES = ["model.json", "model.safetensors", "config.json", "metrics.jsonl", "retrieval.json", "corpus.json"]


def check_corpus(run: Path, corpus: Path) -> None:
    """A run directory belongs to one corpus: record its fingerprint, refuse another one."""
    record = run / "corpus.json"
    now = {"path": str(corpus.resolve()), "fingerprint": ck.dataset_fingerprint(corpus)}
    if record.is_file():
        old = read_json_object(record, what="corpus record")
        if old.get("fingerprint") != now["fingerprint"]:
            raise SystemExit(
                f"error: {run} was pretrained on another corpus ({old.get('path')}, fingerprint "
                f"{str(old.get('fingerprint'))[:12]}); use a new --out for {corpus}"
            )
        return
    run.mkdir(parents=True, exist_ok=True)
    atomic_write_json(record, now)


def pretrain_video(corpus: Path, out: Path, threads: int, overrides: dict) -> Path:
    """System 3 on the corpus (train-or-load), then its held-out evaluation (eval.json)."""

    cfg = VideoTrainConfig.preset("fast", **overrides)
    run = out / "system3"
    check_corpus(run, corpus)
    model = train_or_load_video(corpus, cfg, run, threads=threads)
    if not (run / "eval.json").is_file():
        torch.set_num_threads(threads)
        res = evaluate(model, VideoData(corpus, cfg), n_windows=64)
        atomic_write_json(run / "eval.json", res)
    return run


def pretrain_vlm(corpus: Path, out: Path, threads: int, overrides: dict) -> Path:
    """System 2 on the corpus' frames and captions (train-or-load)."""

    torch.set_num_threads(threads)
    run = out / "system2"
    check_corpus(run, corpus)
    train_or_load_vlm(str(corpus), "fast", run, **overrides)
    return run


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="trivla-min pretrain", description=__doc__.split("\n\n")[0])
    p.add_argument("--corpus", type=Path, required=True, help="corpus directory (python -m data_tools.make_corpus)")
    p.add_argument("--out", type=Path, default=Path("runs/pretrain"), help="run directory (resumed / loaded)")
    p.add_argument("--systems", default="3,2", help="which to pretrain: 3, 2 or 3,2 (default)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per system (default 1)")
    p.add_argument("--ae-steps", type=int, help="override System 3's autoencoder steps")
    p.add_argument("--unet-steps", type=int, help="override System 3's UNet steps")
    p.add_argument("--vlm-steps", type=int, help="override System 2's steps")
    p.add_argument("--ship", nargs="?", const=str(ck.default_dir()), default=None, metavar="DIR",
                   help="copy the finished models into DIR (default: the repository's checkpoints/)")  # fmt: skip
    p.add_argument(
        "--record", type=Path, help="write a result record of the held-out evaluations (trivla_min.core.record)"
    )
    a = p.parse_args(argv)
    systems = [s.strip() for s in a.systems.split(",") if s.strip()]
    if not systems or any(s not in ("2", "3") for s in systems):
        raise SystemExit(f"error: --systems takes 3, 2 or 3,2, got {a.systems!r}")
    if a.threads < 1:
        raise SystemExit(f"error: --threads must be at least 1, got {a.threads}")
    if not (a.corpus / "index.json").is_file():
        raise SystemExit(
            f"error: no complete corpus at {a.corpus}: run python -m data_tools.make_corpus --out {a.corpus}"
        )
    video_over = {k: v for k, v in (("ae_steps", a.ae_steps), ("unet_steps", a.unet_steps)) if v is not None}
    vlm_over = {"steps": a.vlm_steps} if a.vlm_steps is not None else {}
    command = "trivla-min pretrain " + " ".join(shlex.quote(x) for x in (argv if argv is not None else sys.argv[1:]))
    runs = {}
    if "3" in systems:
        runs["system3"] = pretrain_video(a.corpus, a.out, a.threads, video_over)
        print(f"System 3: {runs['system3']}")
    if "2" in systems:
        runs["system2"] = pretrain_vlm(a.corpus, a.out, a.threads, vlm_over)
        print(f"System 2: {runs['system2']}")
    if a.record:
        figures = {"corpus": str(a.corpus), "corpus_fingerprint": ck.dataset_fingerprint(a.corpus)}
        for name, run in runs.items():
            held = run / ("eval.json" if name == "system3" else "retrieval.json")
            model = read_json(run / "model.json", what="checkpoint")
            figures[name] = {"heldout": read_json(held, what="held-out evaluation"), "config": model.get("config"),
                             "extra": model.get("extra")}  # fmt: skip
        print(f"recorded {write_record(a.record, 'pretrain', figures, command)}")
    if a.ship:
        for name, run in runs.items():
            files = VIDEO_FILES if name == "system3" else VLM_FILES
            entry = ck.ship(run, name, [f for f in files if (run / f).is_file()], command, data=a.corpus, root=a.ship)
            print(f"shipped {name}: {entry['bytes'] / 2**20:.1f} MiB -> {Path(a.ship) / name}")
        sizes = ck.verify_all(a.ship)
        print(f"{a.ship}: {sum(sizes.values()) / 2**20:.1f} MiB in {len(sizes)} checkpoint(s), all hashes verified")
    return 0


if __name__ == "__main__":
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
