"""What the integrity checks cost on the normal path: per load and per training step.

    python scripts/bench_integrity.py DATASET [--ckpt checkpoints/policy_only_mt10] [--steps 30] [--repeats 21]

Every check that runs when nothing is wrong is timed beside the work it guards, so the overhead
can be read against what it protects (docs/INTEGRITY.md quotes the output):

- per load: the duplicate-key hook of ``read_json`` (index.json parsed with and without it), the
  dataset's fingerprint (sha256 of index.json, train-or-load and resume), opening the dataset
  (fast and full verification, for scale), a checkpoint's sha256 of its weights, its metadata
  check (``meta_sha256`` and validation) and the manifest check of a shipped folder, against the
  whole ``policy_from_checkpoint``; trimming a resumed run's 10,000-row ``metrics.jsonl``; an
  ``export_lerobot`` rerun's checksum of each finished unit;
- per step: ``check_finite`` (the loss and gradient norm read back and tested) and the lazy
  sha256 of arrays read for the first time, timed inside real ``train-policy`` steps of the cpu
  preset, against the step's own time.

Each figure is p50 and p90 over ``--repeats`` runs (per-process hash caches emptied, files in the
page cache), in milliseconds, printed as one JSON object with the thread count and the CPU model
(lscpu's "Model name"). The per-step figures come from one training run of ``--steps`` steps.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _pct(xs: list[float]) -> dict:
    """p50/p90 in ms of seconds ``xs``."""
    a = np.asarray(xs) * 1e3
    return {"p50_ms": round(float(np.percentile(a, 50)), 4), "p90_ms": round(float(np.percentile(a, 90)), 4),
            "n": len(xs)}  # fmt: skip


def _timed(fn, repeats: int, before=None) -> dict:
    out = []
    for _ in range(repeats):
        if before is not None:
            before()
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return _pct(out)


def _model_name() -> str:
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unknown (no lscpu)"
    return next((ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("Model name")), "unknown")


def per_load(data: Path, ckpt: Path, repeats: int, tmp: Path) -> dict:
    from safetensors.torch import load as st_load

    from trivla_min.core import checkpoints as ck
    from trivla_min.core import utils
    from trivla_min.core.training import trim_log
    from trivla_min.data import dataset as ds
    from trivla_min.system1.checkpoint import policy_from_checkpoint

    fresh = ds._HASHED.clear  # a new process: nothing hashed yet
    index = data / "index.json"
    text = index.read_text()
    out = {
        "index_json_bytes": len(text),
        "index_json_parse_plain": _timed(lambda: json.loads(text), repeats),
        "index_json_parse_duplicate_key_check": _timed(
            lambda: json.loads(text, object_pairs_hook=utils._unique_keys), repeats
        ),
        "dataset_fingerprint_sha256_index": _timed(lambda: ck.dataset_fingerprint(data), repeats),
        "dataset_open_fast": _timed(lambda: ds.DemoDataset(data), repeats, before=fresh),
        "dataset_open_full": _timed(lambda: ds.DemoDataset(data, verify="full"), repeats, before=fresh),
    }
    meta = utils.read_json_object(ckpt / "model.json")
    blob = (ckpt / meta["weights"]).read_bytes()
    state = st_load(blob)
    out["checkpoint_weights_bytes"] = len(blob)
    out["checkpoint_safetensors_parse"] = _timed(lambda: st_load(blob), repeats)
    out["checkpoint_weights_sha256"] = _timed(lambda: hashlib.sha256(blob).hexdigest(), repeats)
    out["checkpoint_metadata_check"] = _timed(
        lambda: ck.check_metadata(ckpt, ckpt / "model.json", meta, meta["kind"], state), repeats
    )
    out["checkpoint_manifest_check"] = _timed(lambda: ck.verify_if_shipped(ckpt), repeats)
    out["policy_from_checkpoint_total"] = _timed(lambda: policy_from_checkpoint(ckpt), repeats)

    log = tmp / "metrics.jsonl"
    rows = "".join(json.dumps({"step": s, "loss": 0.1, "lr": 1e-4, "elapsed_s": s * 0.5}) + "\n" for s in range(10_000))

    def trim():
        log.write_text(rows)
        t0 = time.perf_counter()
        trim_log(log, lambda r: r["step"] <= 5000)
        return time.perf_counter() - t0

    out["resume_trim_log_10000_rows"] = _pct([trim() for _ in range(max(3, repeats // 3))])
    out.update(_export_units(data, tmp, repeats))
    return out


def _export_units(data: Path, tmp: Path, repeats: int) -> dict:
    """An export_lerobot rerun: the sha256 check of every finished unit (skipped without the extras)."""
    try:
        from trivla_min.data import lerobot_format as lf

        lf._require()
    except ImportError as e:
        return {"export_rerun_unit_checks": f"skipped ({e})"}
    out = tmp / "export"
    lf.export(data, out, episodes_per_file=5, log=lambda *a: None)
    recs = sorted((out / lf.EXPORT_DIR).glob("unit-*.json"))
    loaded = [(int(p.stem.split("-")[1]), json.loads(p.read_text())) for p in recs]

    def check_all():
        assert all(lf._unit_damage(out, u, r) is None for u, r in loaded)

    size = sum((out / rel).stat().st_size for _, r in loaded for rel in r["files"])
    return {
        "export_units": len(loaded),
        "export_unit_bytes": size,
        "export_rerun_unit_checks": _timed(check_all, repeats),
    }


def per_step(data: Path, steps: int, tmp: Path) -> dict:
    """``check_finite`` and lazy hashing timed inside real train-policy steps (cpu preset)."""
    from trivla_min.data import dataset as ds
    from trivla_min.system1 import train as tr

    ds._HASHED.clear()
    checks, hashes, step_times, current = [], [], [], {"hash": 0.0}
    real_check, real_hash, real_step = tr.check_finite, ds._sha256, tr._PolicyRun.step

    def check(*a, **k):
        t0 = time.perf_counter()
        real_check(*a, **k)
        checks.append(time.perf_counter() - t0)

    def hashed(p):
        t0 = time.perf_counter()
        try:
            return real_hash(p)
        finally:
            current["hash"] += time.perf_counter() - t0

    def step(self, i):
        current["hash"] = 0.0
        t0 = time.perf_counter()
        try:
            return real_step(self, i)
        finally:
            step_times.append(time.perf_counter() - t0)
            hashes.append(current["hash"])

    tr.check_finite, ds._sha256, tr._PolicyRun.step = check, hashed, step
    try:
        cfg = tr.TrainConfig.preset("cpu", steps=steps, save_every=10 * steps, log_every=steps)
        tr.train(data, tmp / "run", cfg, quiet=True)
    finally:
        tr.check_finite, ds._sha256, tr._PolicyRun.step = real_check, real_hash, real_step
    rest = slice(1, None)  # the first step also builds caches
    return {
        "preset": "cpu",
        "steps": steps,
        "step_total": _pct(step_times[rest]),
        "check_finite": _pct(checks[rest]),
        "lazy_sha256_in_step": _pct(hashes),
        "lazy_sha256_all_steps_s": round(sum(hashes), 4),
        "check_finite_share_of_step_p50": round(float(np.median(checks[rest]) / np.median(step_times[rest])), 6),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path, help="a dataset made by make_demos")
    p.add_argument("--ckpt", type=Path, default=Path("checkpoints/policy_only_mt10"), help="a policy checkpoint")
    p.add_argument("--steps", type=int, default=30, help="train-policy steps timed (cpu preset)")
    p.add_argument("--repeats", type=int, default=21, help="runs of each per-load check")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="bench_integrity_") as tmp:
        result = {
            "machine": _model_name(),
            "threads": torch.get_num_threads(),
            "load_average_1min_at_start": round(os.getloadavg()[0], 2),
            "data": str(args.data),
            "ckpt": str(args.ckpt),
            "per_load": per_load(args.data, args.ckpt, args.repeats, Path(tmp)),
            "per_step": per_step(args.data, args.steps, Path(tmp)),
        }
    result["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
