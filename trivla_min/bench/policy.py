"""Benchmark: latency per action chunk of each policy variant, with chunk and action rates.

    python -m trivla_min.bench policy                  # cpu preset, 1 and 2 threads
    python -m trivla_min.bench policy --threads 1 --n 50
    python -m trivla_min.bench policy --device cuda --dtype bfloat16 --threads 1
    python -m trivla_min.bench policy --threads 1 --trace on  # traced inference only (default: both)

For each variant of the paper's Table 4 (policy_only, s3 = + System 3, s2s3 = + System 2 too;
full = the paper's own System 1 on Q_vl, Q_p and Q_s, no image CNN) one ``predict_action_chunk``
call (preprocessing, every encoder, K Euler steps of the head) is timed ``n`` times after
warm-up; the policy's own timer splits it into parts (image_encoder, instruction, system3,
video_former, system2, state_encoder, head). System 2/3 are the real modules (trivla_min.system2.vlm.VLM,
trivla_min.system3.video.VideoModel) of the ``--systems`` presets (default ``fast``, the shipped
checkpoints' sizes; random weights: the cost does not depend on the weights). Chunk rate = 1000 /
p50 chunk ms; action rate = chunk rate x n_action_steps (actions executed per chunk), the figure
the paper's "Hz" mixes up with it. Weights are untrained. ``--trace``: eager modules (off), traced
inference (on: DeployedPolicy.set_tracing, frozen TorchScript graphs giving the same actions), or
both, each variant timed both ways in the same process.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from trivla_min.bench import add_record_arg, record
from trivla_min.core.distributed import add_runtime_args, resolve_device
from trivla_min.core.machine import machine_info
from trivla_min.core.utils import print_json_line
from trivla_min.data.dataset import Normalizer
from trivla_min.experiments.paper import CHUNK_TARGET_MS as TARGET_MS
from trivla_min.experiments.paper import TABLE4_OVERHEAD as PAPER_OVERHEAD
from trivla_min.system1.deploy import DeployedPolicy
from trivla_min.system1.latency import time_policy
from trivla_min.system1.policy import PolicyConfig


def _sources(variant: str, systems: str = "fast") -> tuple[dict, dict, str | None]:
    """(sources, video former overrides, reason when unavailable) for a variant. ``systems``: the
    System 2/3 presets, ``fast`` (the corpus-pretrained checkpoints' sizes) or ``cpu`` (the earlier ones)."""
    if variant == "policy_only":
        return {}, {}, None
    out, vf = {}, {}
    try:
        from trivla_min.system3 import video

        vm = video.VideoModel(video.VideoConfig.preset(systems)).eval()
        f = vm.features(torch.zeros(1, 3, 64, 64, dtype=torch.uint8), ["warm up"])  # (1, T, C, H_p, W_p)
        vf = {"frames": f.shape[1], "feature_channels": f.shape[2], "feature_size": f.shape[3]}
        out["video"] = vm
    except (ImportError, AttributeError, TypeError) as e:
        return {}, {}, f"System 3 (trivla_min.system3.video) not available yet: {e}"
    if variant in ("s2s3", "full"):
        try:
            from trivla_min.system2.vlm import VLM, VLMConfig

            out["vlm"] = VLM(VLMConfig.preset(systems)).eval()
        except (ImportError, AttributeError, TypeError) as e:
            return {}, {}, f"System 2 (trivla_min.system2.vlm) not available yet: {e}"
    return out, vf, None


def bench_variant(
    variant: str,
    threads: int,
    n: int,
    preset: str = "cpu",
    device: str = "cpu",
    dtype: str = "float32",
    systems: str = "fast",
    trace: bool = False,
) -> dict:
    """``device`` / ``dtype``: where the policy and its System 2/3 run, and the compute precision
    (bfloat16 = autocast; trivla_min.core.distributed). Part timings synchronise CUDA."""
    sources, vf, missing = _sources(variant, systems)
    if missing:
        return {"variant": variant, "available": False, "reason": missing}
    vl_dim = {"vl_dim": sources["vlm"].cfg.lm_width} if "vlm" in sources else {}
    torch.manual_seed(0)
    policy = DeployedPolicy(PolicyConfig.preset(preset, variant=variant, video_former=vf, **vl_dim)).to(device)
    policy.attach_sources(**{k: v.to(device) for k, v in sources.items()}).eval()
    policy.compute_dtype = dtype
    policy.set_tracing(trace)
    ident = Normalizer(np.full(4, -1, np.float32), np.ones(4, np.float32))
    policy.set_normalizers(ident, ident)
    return {"variant": variant, "available": True, "device": str(device), "dtype": dtype,
            **time_policy(policy, threads, n)}  # fmt: skip


def _print_row(r: dict, device, dtype: str) -> None:
    parts = "  ".join(f"{k} {v:.2f}" for k, v in r["parts_p50_ms"].items())
    mode = "traced" if r["traced"] else "eager"
    print(f"{r['variant']:<12} {device} {dtype} {mode} threads {r['threads']}: chunk p50 {r['chunk_p50_ms']:.2f} ms  "
          f"p90 {r['chunk_p90_ms']:.2f} ms  -> {r['chunk_rate_hz']:.1f} chunks/s, "
          f"{r['action_rate_hz']:.0f} actions/s (n_action_steps {r['n_action_steps']})")  # fmt: skip
    first = f"first call {r['first_call_ms']:.0f} ms"
    print(f"{'':<12} parts p50 ms: {parts}  (chunk min {r['chunk_min_ms']:.2f} ms, {first})")


def _verdict(ones: list[dict]) -> None:
    """The full system against the 28 ms target, and its overhead over the policy alone (one thread)."""
    by = {r["variant"]: r for r in ones}
    full = [by[v] for v in ("full", "s2s3") if v in by][:1]  # the paper's full system, else the additive one
    if not full:
        return
    f, mode = full[0], "traced" if full[0]["traced"] else "eager"
    print(f"full system ({f['variant']}, {mode}), one thread: {f['chunk_p50_ms']:.1f} ms p50 vs target "
          f"{TARGET_MS:.0f} ms: {'met' if f['chunk_p50_ms'] <= TARGET_MS else 'MISSED'}")  # fmt: skip
    if "policy_only" in by:
        print(f"overhead of System 2 + 3 over the policy alone ({mode}, one thread, p50): "
              f"{f['chunk_p50_ms'] / by['policy_only']['chunk_p50_ms']:.1f}x "
              f"(paper: 142.69 / 29.29 = {PAPER_OVERHEAD:.1f}x on an H100)")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trivla_min.bench policy", description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--n", type=int, default=30, help="timed calls per variant")
    p.add_argument("--variants", default="policy_only,s3,s2s3,full")
    p.add_argument("--preset", default="cpu", choices=["tiny", "cpu"])
    p.add_argument(
        "--trace",
        default="both",
        choices=["off", "on", "both"],
        help="time the eager modules, traced inference, or both (docs/POLICY.md)",
    )
    p.add_argument("--systems", default="fast", choices=["fast", "cpu"],
                   help="System 2/3 presets: fast (the shipped checkpoints) or cpu (the earlier ones)")  # fmt: skip
    add_record_arg(p)
    add_runtime_args(p)
    args = p.parse_args(argv)
    try:
        device = resolve_device(args.device)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    modes = {"off": [False], "on": [True], "both": [False, True]}[args.trace]
    results = []
    for variant in args.variants.split(","):
        for threads in args.threads:
            for trace in modes:
                r = bench_variant(variant, threads, args.n, args.preset, device, args.dtype, args.systems, trace)
                results.append(r)
                if not r["available"]:
                    break
                _print_row(r, device, args.dtype)
            if not r["available"]:
                print(f"{variant:<12} {r['reason']}")
                break
    for trace in modes:
        _verdict([r for r in results if r.get("available") and r["threads"] == 1 and r["traced"] == trace])
    figures = {"bench": "policy", "preset": args.preset, "systems": args.systems, "n": args.n, "trace": args.trace,
               "device": str(device), "dtype": args.dtype, "machine": machine_info(), "target_ms": TARGET_MS,
               "results": results}  # fmt: skip
    print_json_line(figures)
    threads = args.threads[0] if len(args.threads) == 1 else None  # the timed calls' threads, not this process'
    record(args.record, "policy", figures, argv, threads=threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
