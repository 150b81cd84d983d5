"""Benchmark: the System 2 / System 3 sizes considered for the full system's 28 ms budget.

    python -m trivla_min.bench presets               # one thread, fp32 and bf16 autocast
    python -m trivla_min.bench presets --n 40

The measurements behind the ``fast`` presets (docs/PRETRAINING.md, section 2): for each
candidate, System 3's one-step features of both views in one batched pass and System 2's Q_vl of
both views plus the instruction, timed ``n`` times after warm-up with ``time.thread_time`` (CPU
time of the single torch thread: other processes sharing the machine inflate it much less than
wall time; the wall-clock chunk latency is ``bench policy``'s). Random weights: the cost does not
depend on them.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import torch

from trivla_min.bench import add_record_arg, record
from trivla_min.core.machine import machine_info
from trivla_min.core.utils import print_json_line, time_fn, torch_threads
from trivla_min.system2.vlm import VLM, VLMConfig
from trivla_min.system3 import video


def _video_candidates() -> dict[str, video.VideoConfig]:
    cpu = video.VideoConfig.preset("cpu")
    u, a = cpu.unet, cpu.autoencoder
    return {
        "cpu (16x16 latents, widths 32-48-64-64)": cpu,
        "widths 24-32-48-48": dataclasses.replace(cpu, unet=dataclasses.replace(u, widths=(24, 32, 48, 48))),
        "widths 16-32-48-48": dataclasses.replace(cpu, unet=dataclasses.replace(u, widths=(16, 32, 48, 48))),
        "T = 2 frames": dataclasses.replace(cpu, unet=dataclasses.replace(u, frames=2)),
        "8x8 latents x 4 channels": dataclasses.replace(
            cpu,
            autoencoder=dataclasses.replace(a, widths=(16, 32, 64, 64)),
            unet=dataclasses.replace(u, feature_size=4),
        ),
        "fast (8x8 latents x 8 channels)": video.VideoConfig.preset("fast"),
    }


def _vlm_candidates() -> dict[str, VLMConfig]:
    return {
        "cpu (ViT 128 x 4, layer 3)": VLMConfig.preset("cpu"),
        "cpu, layer 2": VLMConfig.preset("cpu", select_layer=2),
        "ViT 2 layers, layer 3": VLMConfig.preset("cpu", vit_layers=2),
        "fast (ViT 96 x 2, layer 2)": VLMConfig.preset("fast"),
    }


def _both(fn, n: int) -> dict:
    fp32 = time_fn(fn, n, clock=time.thread_time)  # CPU time of the one torch thread
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bf16 = time_fn(fn, n, clock=time.thread_time)
    return {"fp32": fp32, "bf16": bf16}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trivla_min.bench presets", description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=25, help="timed calls per candidate")
    p.add_argument("--threads", type=int, default=1)
    add_record_arg(p)
    a = p.parse_args(argv)

    img = torch.randint(0, 256, (1, 3, 64, 64), dtype=torch.uint8)
    text = ["open the drawer"]
    out = {"system3": {}, "system2": {}}
    with torch_threads(a.threads), torch.inference_mode():
        for name, cfg in _video_candidates().items():
            torch.manual_seed(0)
            m = video.VideoModel(cfg).eval()
            m.language(text)  # instruction tokens cached, as at inference
            f = m.features_views({"static": img, "wrist": img}, text)["static"]
            r = _both(lambda m=m: m.features_views({"static": img, "wrist": img}, text), a.n)
            r.update(params=sum(q.numel() for q in m.parameters()), F_p=list(f.shape[1:]))
            out["system3"][name] = r
            print(f"System 3 {name:<42} fp32 {r['fp32']['p50_ms']:6.1f} / {r['fp32']['p90_ms']:6.1f} ms  "
                  f"bf16 {r['bf16']['p50_ms']:6.1f} ms  F_p {tuple(f.shape[1:])}", flush=True)  # fmt: skip
        for name, cfg in _vlm_candidates().items():
            torch.manual_seed(0)
            m = VLM(cfg).eval()
            q = m(img, img, text)[0]
            r = _both(lambda m=m: m(img, img, text), a.n)
            r.update(Q_vl=list(q.shape[1:]))
            out["system2"][name] = r
            print(f"System 2 {name:<42} fp32 {r['fp32']['p50_ms']:6.1f} / {r['fp32']['p90_ms']:6.1f} ms  "
                  f"bf16 {r['bf16']['p50_ms']:6.1f} ms  Q_vl {tuple(q.shape[1:])}", flush=True)  # fmt: skip
    figures = {"bench": "presets", "threads": a.threads, "n": a.n, "clock": "thread_time",
               "machine": machine_info(), **out}  # fmt: skip
    print_json_line(figures)
    record(a.record, "presets", figures, argv, threads=a.threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
