"""Benchmark System 3: one-step feature extraction against full N-step sampling.

    python -m trivla_min.bench system3 [--preset cpu] [--run runs/video_cpu] [--threads 1] [--n 30]
                                       [--device auto|cpu|cuda|mps] [--dtype float32|bfloat16]

Timed, per control step (batch 1 per view, p50/p90 over ``--n`` calls after warm-up):

    features_2views   what the policy calls: encode s_t of both views + ONE UNet pass at t' = 1
                      (up to the last feature block) for both views in one batch -> F_p per view
    features_1view    the same for one view
    full_1view        full prediction of one view: encode + N full UNet passes (DDIM) + decode
    full_2views       the same for both views in one batch

and ratio = full / features (same views). Language embeddings are cached per instruction (the
first MiniLM call is timed separately). Weights do not change the cost: without ``--run`` a
randomly initialised model of the preset is timed. ``--dtype bfloat16`` times the calls under
bf16 autocast (trivla_min.core.distributed); on CUDA every timed call ends with a synchronisation, so
the times are kernel times, not launch times.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch

from trivla_min.bench import add_record_arg, record
from trivla_min.core.distributed import add_runtime_args, resolve_device
from trivla_min.core.machine import machine_info
from trivla_min.core.utils import print_json_line
from trivla_min.system3.latency import measure
from trivla_min.system3.train import load_video_model
from trivla_min.system3.video import VideoConfig, VideoModel, count_parameters


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trivla_min.bench system3", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="cpu", choices=sorted(VideoConfig.PRESETS))
    p.add_argument("--run", default=None, help="a train-video run directory to load (default: runs/video_<preset>)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--n", type=int, default=30, help="timed calls per measurement")
    p.add_argument("--steps", type=int, default=None, help="N for full sampling (default: the preset's)")

    add_runtime_args(p)
    add_record_arg(p)
    a = p.parse_args(argv)
    try:
        device = resolve_device(a.device)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    torch.set_num_threads(a.threads)
    run = Path(a.run or f"runs/video_{a.preset}")
    if (run / "model.json").is_file():
        model, source = load_video_model(run), str(run)
    else:
        torch.manual_seed(0)
        model, source = VideoModel(VideoConfig.preset(a.preset)).eval(), "random init (timing only)"
    model = model.to(device)
    cfg = model.cfg
    steps = a.steps or cfg.sample_steps
    res = measure(model, n=a.n, steps=steps, dtype=a.dtype)
    text, img = res.pop("_text"), res.pop("_images")
    first_text_ms, cached_text = res.pop("text_first_ms"), res.pop("text_cached")
    with torch.no_grad():
        f = model.features_views(img, [text])["static"]
    print(f"System 3 ({a.preset} preset, {source}) on {device} in {a.dtype}, torch threads = "
          f"{torch.get_num_threads()}, N = {steps}")  # fmt: skip
    print(f"  UNet {count_parameters(model.unet) / 1e6:.2f}M params, autoencoder "
          f"{count_parameters(model.autoencoder) / 1e6:.2f}M; F_p per view {tuple(f.shape)}")  # fmt: skip
    for k, v in res.items():
        print(f"  {k:<16} p50 {v['p50_ms']:8.2f} ms   p90 {v['p90_ms']:8.2f} ms")
    r1 = res["full_1view"]["p50_ms"] / res["features_1view"]["p50_ms"]
    r2 = res["full_2views"]["p50_ms"] / res["features_2views"]["p50_ms"]
    target = 0.8 * steps
    print(f"  ratio full / one-step (p50): 1 view {r1:.1f}x, 2 views {r2:.1f}x (target >= 0.8 N = {target:.0f}x: "
          f"{'met' if min(r1, r2) >= target else 'MISSED'})")  # fmt: skip
    print(f"  language: first MiniLM call {first_text_ms:.0f} ms, cached {cached_text['p50_ms']:.3f} ms")
    load = os.getloadavg()
    print(f"  machine load average (1 min) {load[0]:.1f} on {os.cpu_count()} cores: shared machines inflate p90")
    figures = {
        "bench": "system3", "preset": a.preset, "weights": source, "threads": torch.get_num_threads(),
        "device": str(device), "dtype": a.dtype,
        "sample_steps": steps, "feature_shape": list(f.shape), "unet_params": count_parameters(model.unet),
        **{f"{k}_p50_ms": v["p50_ms"] for k, v in res.items()}, **{f"{k}_p90_ms": v["p90_ms"] for k, v in res.items()},
        "ratio_1view": r1, "ratio_2views": r2, "ratio_target": target, "ratio_met": min(r1, r2) >= target,
        "text_first_ms": first_text_ms, "text_cached_p50_ms": cached_text["p50_ms"], "loadavg_1min": load[0],
        "machine": machine_info(),
    }  # fmt: skip
    print_json_line(figures)
    record(a.record, "system3", figures, argv, threads=torch.get_num_threads())
    return 0
