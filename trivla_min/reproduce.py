"""``trivla-min reproduce``: the README's main job, a small end-to-end reproduction.

    trivla-min reproduce --preset quick      # minutes on a 2-core laptop CPU
    trivla-min reproduce --preset cpu        # the fuller CPU protocol

Stages run in order and each is skipped when its output is already complete, so an interrupted
run resumes where it stopped. Today the stages are: demonstrations on MT10 -> integrity check ->
contact sheet. The systems (VLM pretraining, video model, policy) and the closed-loop evaluation
join this list as they land; the summary lists the stages that ran.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from trivla_min.utils import atomic_write_json, default_out_dir


@dataclass(frozen=True)
class ReproPreset:
    name: str
    suite: str  # demonstrations and evaluation suite
    episodes_per_task: int  # scripted demonstrations per task
    image_size: int = 64


PRESETS = {
    "quick": ReproPreset("quick", suite="mt10", episodes_per_task=2),
    "cpu": ReproPreset("cpu", suite="mt10", episodes_per_task=30),
}


def stage_demos(p: ReproPreset, run: Path, workers: int) -> dict:
    from data_tools.make_demos import main as make_demos

    data = run / "data"
    argv = ["--suite", p.suite, "--episodes-per-task", str(p.episodes_per_task), "--out", str(data),
            "--image-size", str(p.image_size), "--workers", str(workers)]  # fmt: skip
    if make_demos(argv) != 0:
        raise RuntimeError("demonstration generation failed")
    return {"data": str(data)}


def stage_inspect(p: ReproPreset, run: Path, workers: int) -> dict:
    from data_tools.inspect import print_summary, summarize

    s = summarize(run / "data", checksums=True)
    print_summary(s)
    return {"episodes": s["num_episodes"], "steps": s["num_steps"], "expert_success": s["expert_success"]}


def stage_contact_sheet(p: ReproPreset, run: Path, workers: int) -> dict:
    from data_tools.contact_sheet import draw

    out = draw(run / "data", run / "figures" / "contact_sheet.png")
    print(f"wrote {out}")
    return {"figure": str(out)}


STAGES = [("demos", stage_demos), ("inspect", stage_inspect), ("contact_sheet", stage_contact_sheet)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="trivla-min reproduce", description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    ap.add_argument("--out", type=Path, default=None, help="run directory (default runs/reproduce_<preset>)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    p = PRESETS[args.preset]
    run = args.out or default_out_dir() / f"reproduce_{p.name}"
    run.mkdir(parents=True, exist_ok=True)
    print(f"trivla-min reproduce: preset {p.name} -> {run}")
    summary = {"preset": p.__dict__, "stages": {}}
    t_all = time.perf_counter()
    for name, fn in STAGES:
        print(f"\n== stage {name}")
        t0 = time.perf_counter()
        result = fn(p, run, args.workers)
        summary["stages"][name] = dict(result, seconds=round(time.perf_counter() - t0, 1))
    summary["seconds"] = round(time.perf_counter() - t_all, 1)
    atomic_write_json(run / "summary.json", summary)
    print(f"\n== done in {summary['seconds']:.0f} s; summary in {run / 'summary.json'}")
    print(json.dumps({k: v.get("seconds") for k, v in summary["stages"].items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
