"""System 3's cost per control step: one-step features against full N-step sampling.

:func:`measure` times, on the model's device and in its compute precision (p50/p90 over ``n``
calls after warm-up), the calls listed in trivla_min.bench.system3's docstring; ``train-video``
stores them with the model and ``python -m trivla_min.bench system3`` prints them.
"""

from __future__ import annotations

import time

import torch

from trivla_min.core.distributed import autocast
from trivla_min.core.utils import time_fn
from trivla_min.system3.video import VideoModel


def _timed(fn, device: torch.device, dtype: str):
    """``fn`` under the compute precision, waiting for the device to finish (CUDA is asynchronous)."""

    def call():
        with autocast(device, dtype):
            out = fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return out

    return call


def measure(
    model: VideoModel, n: int = 30, steps: int | None = None, text: str = "open the drawer", dtype: str = "float32"
) -> dict:
    """p50/p90 of the four timings of the module docstring (plus the language cache), on the
    model's device, in ``dtype`` (bfloat16 = autocast)."""
    steps = steps or model.cfg.sample_steps
    dev = model.feature_noise.device
    t0 = time.perf_counter()
    model.language([text])
    first_text_ms = (time.perf_counter() - t0) * 1e3
    cached_text = time_fn(lambda: model.language([text]), n=n)
    g = torch.Generator().manual_seed(0)
    s = model.cfg.autoencoder.image_size
    img = {v: torch.randint(0, 256, (1, 3, s, s), generator=g, dtype=torch.uint8).to(dev) for v in ("static", "wrist")}
    both = torch.cat([img["static"], img["wrist"]])
    nf = max(5, n // 4)
    return {
        "features_2views": time_fn(_timed(lambda: model.features_views(img, [text]), dev, dtype), n=n),
        "features_1view": time_fn(_timed(lambda: model.features(img["static"], [text]), dev, dtype), n=n),
        "full_1view": time_fn(_timed(lambda: model.predict(img["static"], [text], steps=steps), dev, dtype), n=nf,
                              warmup=1),
        "full_2views": time_fn(_timed(lambda: model.predict(both, [text], steps=steps), dev, dtype), n=nf, warmup=1),
        "text_first_ms": first_text_ms, "text_cached": cached_text, "_text": text, "_images": img,
    }  # fmt: skip
