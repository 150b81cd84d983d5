"""Benchmark System 2: Q_vl latency for both views plus the instruction, by select_layer.

    python -m trivla_min.bench system2 [--threads 1] [--presets cpu,cpu64] [--layers 1,2,3,4,5,6]
                                       [--device auto|cpu|cuda|mps] [--dtype float32|bfloat16]

One call = ViT + pixel shuffle + connector on both views, the sequence build (instruction word
pieces cached by string, as a policy would per episode) and the LM cut at select_layer, batch 1.
Weights do not change the cost, so a randomly initialised vision tower is timed with the real
frozen MiniLM. Wall time and the calling thread's CPU time are both reported: on this shared
machine wall time includes waiting for a core. Rows: fp32, and the whole model cast to bf16
(``vlm.to(torch.bfloat16)``; bf16 autocast was slower here, casting the weights on every call),
as a frozen System 2 is loaded with ``--dtype bfloat16`` (trivla_min.system1.sources). ``--dtype`` keeps
one of the two rows (default: both); on CUDA every timed call ends with a synchronisation, so
the times are kernel times (the CPU-time columns then mean little).
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from trivla_min.bench import add_record_arg, record
from trivla_min.core.distributed import DTYPES, module_device, resolve_device
from trivla_min.core.machine import machine_info
from trivla_min.core.utils import percentiles_ms, print_json_line, torch_threads
from trivla_min.system2.vlm import VLM, VLMConfig

INSTRUCTION = "open the drawer by sliding it toward the robot"  # 12 word pieces, a long-ish instruction


def time_wall_and_cpu(fn, n: int, warmup: int) -> dict:
    """Wall-clock p50/p90 (``p50_ms``, ...) and CPU time of the calling thread (``cpu_p50_ms``, ...).

    On a shared machine wall time includes waiting for a core; with one torch thread all compute
    runs on the calling thread, so its CPU time is the cost the model itself has.
    """
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    c = percentiles_ms(cpu)
    return {**percentiles_ms(wall), "cpu_p50_ms": c["p50_ms"], "cpu_p90_ms": c["p90_ms"]}


def _synced(fn, device: torch.device):
    """``fn``, then wait for the device to finish (CUDA kernels run asynchronously)."""
    if device.type != "cuda":
        return fn

    def call():
        out = fn()
        torch.cuda.synchronize(device)
        return out

    return call


def measure(vlm: VLM, layers, n: int = 30, warmup: int = 5, dtype=torch.float32, device=None) -> list[dict]:
    """p50/p90 of one forward (batch 1) per select_layer, plus the vision side alone (layer None),
    on ``device`` (default: where the VLM is) with the weights cast to ``dtype``."""

    device = module_device(vlm) if device is None else torch.device(device)
    vlm = vlm.to(device=device, dtype=dtype).eval()
    g = torch.Generator().manual_seed(0)
    s = torch.randint(0, 256, (1, 3, vlm.cfg.image_size, vlm.cfg.image_size), generator=g, dtype=torch.uint8)
    w = torch.randint(0, 256, s.shape, generator=g, dtype=torch.uint8)
    s, w = s.to(device), w.to(device)
    ins = [INSTRUCTION]
    rows = []
    with torch.inference_mode():
        n_tokens = vlm(s, w, ins, select_layer=0)[0].shape[1]
        r = time_wall_and_cpu(_synced(lambda: vlm.encode_images(s, w), device), n=n, warmup=warmup)
        rows.append({"part": "vision+connector", "select_layer": None, "tokens": n_tokens, **r})
        for k in layers:
            r = time_wall_and_cpu(_synced(lambda k=k: vlm(s, w, ins, select_layer=k), device), n=n, warmup=warmup)
            rows.append({"part": "system2", "select_layer": k, "tokens": n_tokens, **r})
    for row in rows:
        row["dtype"] = str(dtype).removeprefix("torch.")
        row["device"] = str(device)
    vlm.to(torch.float32)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trivla_min.bench system2", description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (the policy budget is for 1)")
    ap.add_argument("--presets", default="cpu,cpu64", help="VLM presets (cpu: 16 tokens/view, cpu64: 64)")
    ap.add_argument("--layers", default="1,2,3,4,5,6", help="select_layer values to time")
    ap.add_argument("--n", type=int, default=30, help="timed calls per setting (after warm-up)")
    ap.add_argument("--no-bf16", action="store_true", help="skip the bf16 rows")
    ap.add_argument("--device", default="auto", help="auto (cuda, else mps, else cpu), cpu, cuda, cuda:N, mps")
    ap.add_argument("--dtype", default=None, choices=["float32", "bfloat16"],
                    help="time only this format (weights cast to it); default: float32 and bfloat16")  # fmt: skip
    add_record_arg(ap)
    a = ap.parse_args(argv)

    try:
        device = resolve_device(a.device)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    dtypes = [DTYPES[a.dtype]] if a.dtype else [torch.float32] + ([] if a.no_bf16 else [torch.bfloat16])
    layers = [int(x) for x in a.layers.split(",")]
    results = []
    with torch_threads(a.threads) as threads:
        for preset in a.presets.split(","):
            vlm = VLM(VLMConfig.preset(preset, select_layer=max(layers)))
            cfg = vlm.cfg
            print(f"\n{preset}: {cfg.image_size} px, patch {cfg.patch_size}, {cfg.tokens_per_view} tokens per view, "
                  f"ViT {cfg.vit_layers}x{cfg.vit_width}, LM {cfg.lm}; threads={threads}; {device}")  # fmt: skip
            for dtype in dtypes:
                for row in measure(vlm, layers, n=a.n, dtype=dtype, device=device):
                    row["preset"] = preset
                    results.append(row)
                    k = "vision" if row["select_layer"] is None else f"layer {row['select_layer']}"
                    print(f"  {row['dtype']:>8} {k:>8}  N={row['tokens']:3d}  wall p50 {row['p50_ms']:6.1f} "
                          f"p90 {row['p90_ms']:6.1f} ms   cpu p50 {row['cpu_p50_ms']:6.1f} "
                          f"p90 {row['cpu_p90_ms']:6.1f} ms")  # fmt: skip
    load = os.getloadavg()[0]  # the machine is shared: a high load inflates every number above
    print(f"\n1-minute load average during the run: {load:.1f} on {os.cpu_count()} cores")
    figures = {"bench": "system2", "threads": threads, "machine": machine_info(), "load_average": load,
               "device": str(device), "presets": a.presets.split(","), "rows": results}  # fmt: skip
    print_json_line(figures)
    record(a.record, "system2", figures, argv, threads=threads)
    return 0
