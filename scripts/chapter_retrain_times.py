"""What each chapter's ``TRIVLA_RETRAIN=1`` switch costs, from a short run of the same training.

    python scripts/chapter_retrain_times.py --fraction 0.1 --out results/chapter_runtimes_amd.json

For chapters 03 and 04 it trains exactly what the switch trains, on the chapter's own
demonstrations, for ``fraction`` of the steps, and scales the CPU time of the training
(user + system of this process) by the number of steps: the estimate of the whole run on one torch
thread (an upper estimate: a run's fixed costs, its final evaluation included, are scaled too).
The demonstrations (made once, as the chapter makes them, in the chapter's default mode anyway)
are timed apart. Chapter 05's
switch (MT10 x 30 demonstrations, 2,400 steps) is the shipped policy's own recipe, whose
training time is in ``checkpoints/policy_only_mt10/metrics.jsonl``. Entries go under "retrain".
"""

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def cpu_s() -> float:
    u = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return u.ru_utime + u.ru_stime + c.ru_utime + c.ru_stime


def timed(fn) -> tuple[float, float]:
    c0, t0 = cpu_s(), time.time()
    fn()
    return cpu_s() - c0, time.time() - t0


def main(argv=None):
    import torch

    from data_tools.make_demos import chapter_dataset
    from trivla_min.system1.train import TrainConfig, train
    from trivla_min.system2.train import train_or_load_vlm
    from trivla_min.system3.train import VideoTrainConfig, train_or_load_video

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fraction", type=float, default=0.1)
    p.add_argument("--out", type=Path, default=ROOT / "results" / "chapter_runtimes_amd.json")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    f = a.fraction
    rows = {}
    with tempfile.TemporaryDirectory(prefix="retrain_") as tmp:
        out = Path(tmp)
        data3 = {}
        dc3, _ = timed(lambda: data3.setdefault("d", chapter_dataset("reach,drawer-open", 2, out)))
        steps = round(400 * f)
        tc, tw = timed(lambda: train(data3["d"], out / "p03", TrainConfig.preset("cpu", steps=steps), quiet=True))
        rows["03_flow_matching_head"] = {
            "switch": "TRIVLA_RETRAIN=1: System 1, cpu preset, 400 steps on 2 x 2 demonstrations",
            "measured": f"{steps} steps: cpu {tc:.1f} s, wall {tw:.1f} s",
            "estimate_cpu_s": round(tc / f, 1),
            "demonstrations_cpu_s": round(dc3, 1),
        }
        data4 = {}
        tasks = ["reach", "drawer-close", "button-press-topdown"]
        dc4, _ = timed(lambda: data4.setdefault("d", chapter_dataset(tasks, 3, out)))
        ae, unet, vlm = round(300 * f), round(400 * f), round(150 * f)
        vc, vw = timed(lambda: train_or_load_video(
            data4["d"], VideoTrainConfig.preset("cpu", ae_steps=ae, unet_steps=unet), out / "v04"))  # fmt: skip
        lc, lw = timed(lambda: train_or_load_vlm(data4["d"], "cpu", out / "l04", steps=vlm))
        rows["04_train_trivla"] = {
            "switch": "TRIVLA_RETRAIN=1: System 3 (cpu preset, 300 autoencoder + 400 UNet steps) and System 2 "
            "(cpu preset, 150 steps) on the chapter's 3 x 3 demonstrations",
            "measured": f"System 3 {ae} + {unet} steps: cpu {vc:.1f} s, wall {vw:.1f} s; System 2 {vlm} steps: "
            f"cpu {lc:.1f} s, wall {lw:.1f} s",
            "estimate_cpu_s": round((vc + lc) / f, 1),
            "demonstrations_cpu_s": round(dc4, 1),
        }
    last = json.loads((ROOT / "checkpoints/policy_only_mt10/metrics.jsonl").read_text().splitlines()[-1])
    rows["05_closed_loop_episodes"] = {
        "switch": "TRIVLA_RETRAIN=1: System 1, cpu preset, 2,400 steps on MT10 x 30 demonstrations",
        "measured": f"checkpoints/policy_only_mt10/metrics.jsonl: {last['step']} steps in {last['seconds']:.0f} s "
        "(its training run, Intel Xeon); making the 300 demonstrations about 6.5 min (docs/EVALUATION.md)",
        "estimate_cpu_s": round(last["seconds"], 1),
    }
    record = json.loads(a.out.read_text()) if a.out.exists() else {}
    record["retrain"] = {"fraction_of_steps_run": f, **rows}
    a.out.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    for k, v in rows.items():
        print(f"{k:<26} ~{v['estimate_cpu_s'] / 60:.1f} min CPU ({v['measured']})")


if __name__ == "__main__":
    main()
