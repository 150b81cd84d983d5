"""``trivla-min reproduce``: the README's main job, a small end-to-end reproduction.

    trivla-min reproduce --preset quick      # 3 MetaWorld tasks; aims at <= 10 min on a 2-core CPU
    trivla-min reproduce --preset cpu        # the MT10 protocol (30 demos/task, 20 episodes/task)

Stages, in order (each one train-or-load / resume, so an interrupted run continues where it
stopped, and a finished one only redraws the report):

    demos          scripted-expert demonstrations (data_tools.make_demos) -> RUN/data
    inspect        integrity check and summary (data_tools.inspect)
    contact_sheet  both views across tasks and time -> RUN/figures/contact_sheet.png
    vlm            System 2: pretrain the VLM's vision tower on simulator captions -> RUN/vlm
    video          System 3: train the video diffusion model -> RUN/video
    video_figure   the paper's Figure "vp" (one step vs full denoising) -> RUN/figures/video_one_step.png
    ablation       System 1 three times (policy only, + System 3, + Systems 2 and 3), same data,
                   seed and budget; closed-loop evaluation on held-out variations; latency on one
                   thread -> RUN/ablation/table4.md (``trivla-min ablation``); with --workers 2
                   the trainings and every evaluation episode share one pool of 2 processes
                   (the same numbers as --workers 1, one after another)
    report         RUN/RESULTS.md: every number above with its stage time, and the figures

``RUN/summary.json`` records each stage's result and wall time, and the machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from trivla_min.core import checkpoints as ck
from trivla_min.core.config import Presets
from trivla_min.core.machine import machine_info
from trivla_min.core.utils import atomic_write_bytes, atomic_write_json, default_out_dir, read_json
from trivla_min.experiments.ablation import eval_dir, run_dir, spec_seeds
from trivla_min.experiments.ablation import run as run_ablation
from trivla_min.sim.tasks import SUITES, resolve_tasks
from trivla_min.system2.train import train_or_load_vlm
from trivla_min.system3.train import (
    VideoData,
    VideoTrainConfig,
    load_video_model,
    log_figure_inputs,
    train_or_load_video,
    training_config,
)


@dataclass(frozen=True)
class ReproPreset(Presets):
    name: str
    tasks: str  # demonstrations and evaluation: a suite name or comma-separated tasks
    episodes_per_task: int  # scripted demonstrations per task
    action_noise: float = 0.1  # DART-style noise on the executed expert actions
    image_size: int = 64
    vlm_preset: str = "cpu"  # train-vlm preset
    video_preset: str = "cpu"  # train-video preset
    policy_preset: str = "cpu"  # train-policy preset
    vlm_steps: int | None = None  # None: the train-vlm preset's
    video_ae_steps: int | None = None  # None: the train-video "cpu" preset's
    video_unet_steps: int | None = None
    policy_steps: int = 2400
    policy_lr: float = 5e-4
    eval_episodes_per_task: int = 20
    eval_max_steps: int = 500  # MetaWorld's episode limit
    n_action_steps: int = 5
    variants: tuple[str, ...] = ("policy_only", "s3", "s2s3")  # rows of the ablation stage
    pretrained: bool = True  # System 2/3 from checkpoints/ (corpus-pretrained) when shipped; else trained here

    PRESETS: ClassVar[dict] = {
        # three MT10 tasks whose object position varies from scene to scene and that a small policy
        # solves only partly (drawer-open, window-open and the button at 10% of the data: 0.24-0.88
        # success, docs/EVALUATION.md), so the rows can differ; 10 held-out scenes per task. The
        # step counts of System 2/3 apply only when they are trained here (TRIVLA_RETRAIN_SYSTEMS=1)
        "quick": dict(name="quick", tasks="button-press-topdown,window-open,drawer-open", episodes_per_task=10,
                      vlm_steps=60, video_ae_steps=100, video_unet_steps=150, policy_steps=300,
                      eval_episodes_per_task=10),
        # the MT10 protocol of docs/RESULTS.md, the paper's full system only (`trivla-min ablation` adds the
        # other rows on the same data and runs: one more training and evaluation each)
        "cpu": dict(name="cpu", tasks="mt10", episodes_per_task=30, variants=("full",)),
        # seconds, meaningless numbers: checks the pipeline (tests, a first look at the outputs)
        "tiny": dict(name="tiny", tasks="reach,drawer-close", episodes_per_task=3, vlm_preset="tiny",
                     video_preset="tiny", policy_preset="tiny", vlm_steps=3, video_ae_steps=4, video_unet_steps=4,
                     policy_steps=4, eval_episodes_per_task=1, eval_max_steps=10, pretrained=False),
    }  # fmt: skip


def stage_demos(p: ReproPreset, run: Path, workers: int) -> dict:
    from data_tools.make_demos import dataset_spec, generate

    data = run / "data"
    tasks = resolve_tasks(suite=p.tasks) if p.tasks in SUITES else resolve_tasks(tasks=p.tasks)
    generate(data, dataset_spec(tasks, p.episodes_per_task, image_size=p.image_size, action_noise=p.action_noise),
             workers=workers)  # fmt: skip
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


def system_dir(p: ReproPreset, run: Path, kind: str) -> Path:
    """Where System 2 (``vlm``) / System 3 (``video``) come from: the shipped, corpus-pretrained
    ``checkpoints/system2|3`` when the preset uses them, they exist and
    ``TRIVLA_RETRAIN_SYSTEMS`` is not set; else RUN/vlm, RUN/video, trained on the demonstrations."""

    shipped = ck.default_dir() / {"vlm": "system2", "video": "system3"}[kind]
    if p.pretrained and os.environ.get("TRIVLA_RETRAIN_SYSTEMS") != "1" and (shipped / "model.json").is_file():
        return shipped
    return run / kind


def _shipped(path: Path) -> bool:
    return ck.verify_if_shipped(path) is not None


def stage_vlm(p: ReproPreset, run: Path, workers: int) -> dict:
    src = system_dir(p, run, "vlm")
    if _shipped(src):  # hashes checked; nothing to train, nothing to build here (the policies load it)
        m = read_json(src / "model.json", what="System 2 checkpoint").get("extra", {}).get("heldout") or {}
        print(f"System 2: the shipped corpus-pretrained {src} (TRIVLA_RETRAIN_SYSTEMS=1 trains one here)")
        return {"run": str(src), "pretrained": True, "retrieval_top1": m.get("top1"),
                "chance_top1": m.get("chance_top1"), "candidates": m.get("candidates")}  # fmt: skip

    overrides = {"steps": p.vlm_steps} if p.vlm_steps else {}
    _, extra = train_or_load_vlm(str(run / "data"), p.vlm_preset, run / "vlm", **overrides)
    m = extra.get("heldout") or {}
    return {"run": str(run / "vlm"), "retrieval_top1": m.get("top1"), "chance_top1": m.get("chance_top1"),
            "candidates": m.get("candidates")}  # fmt: skip


def _video_config(p: ReproPreset):
    steps = {k: v for k, v in (("ae_steps", p.video_ae_steps), ("unet_steps", p.video_unet_steps)) if v}
    return VideoTrainConfig.preset(p.video_preset, **steps)


def stage_video(p: ReproPreset, run: Path, workers: int) -> dict:
    src = system_dir(p, run, "video")
    if _shipped(src):  # its files checked against the manifest (the policies and the figure load it)
        t = training_config(src)
        print(f"System 3: the shipped corpus-pretrained {src} (TRIVLA_RETRAIN_SYSTEMS=1 trains one here)")
        return {"run": str(src), "pretrained": True, "ae_steps": t.ae_steps, "unet_steps": t.unet_steps}
    cfg = _video_config(p)
    train_or_load_video(run / "data", cfg, run / "video")
    return {"run": str(run / "video"), "ae_steps": cfg.ae_steps, "unet_steps": cfg.unet_steps}


def stage_video_figure(p: ReproPreset, run: Path, workers: int) -> dict:
    from figures.fig_video_one_step import figure_from_run

    src = system_dir(p, run, "video")
    vrun = run / "video_figure" if _shipped(src) else src  # a shipped folder stays as its manifest lists it
    if not (vrun / "fig_video_one_step.json").is_file():
        vrun.mkdir(parents=True, exist_ok=True)
        model = load_video_model(src)
        log_figure_inputs(model, VideoData(run / "data", training_config(src)), vrun, quick=p.name != "cpu")
    info = read_json(vrun / "fig_video_one_step.json", what="System 3 figure record")
    out = run / "figures" / "video_one_step.png"
    figure_from_run(vrun, out)
    ev, t = info["eval"], info["timing"]
    probe16 = {r["features"]: r["r2"] for r in info["probe"]["results"] if r["target"] == "displacement"
               and r["k"] == 16}  # fmt: skip
    return {"figure": str(out), "ae_psnr_db": ev.get("ae_psnr_db"),
            "mse_moving": {k: ev.get(f"mse_{k}_moving") for k in ("full", "one_step", "copy")},
            "features_2views_p50_ms": t["features_2views_p50_ms"], "full_2views_p50_ms": t["full_2views_p50_ms"],
            "ratio_2views": t["ratio_2views"], "probe_r2_k16": probe16}  # fmt: skip


def stage_ablation(p: ReproPreset, run: Path, workers: int) -> dict:
    tasks = None if p.tasks in SUITES else p.tasks
    run_ablation(run / "data", system_dir(p, run, "video"), system_dir(p, run, "vlm"), run / "ablation",
                 variants=p.variants, preset=p.policy_preset, steps=p.policy_steps, lr=p.policy_lr,
                 suite=p.tasks if tasks is None else "mt10", tasks=tasks, episodes_per_task=p.eval_episodes_per_task,
                 n_action_steps=p.n_action_steps, max_steps=p.eval_max_steps, workers=workers,
                 label=f"{p.name} preset")  # fmt: skip
    js = read_json(run / "ablation" / "table4.json", what="ablation table")
    rows = js["blocks"][0]["rows"]
    return {"table": str(run / "ablation" / "table4.md"),
            "success": {r["variant"]: r["success"] for r in rows},
            "ci95": {r["variant"]: r["ci95"] for r in rows},
            "latency_p50_ms": {r["variant"]: r["latency_p50_ms"] for r in rows}}  # fmt: skip


def stage_report(p: ReproPreset, run: Path, workers: int, summary: dict | None = None) -> dict:
    from figures.policy_eval import plot_results

    spec = read_json(run / "ablation" / "ablation.json", what="ablation record")
    seed0 = spec_seeds(spec)[0]
    results = [eval_dir(run_dir(run / "ablation", v, seed0), spec["suite"], spec["episodes_per_task"],
                        spec.get("eval_seed", 0), spec["n_action_steps"]) / "results.json"
               for v in spec["variants"]]  # fmt: skip
    fig = run / "figures" / "policy_eval.png"
    plot_results(results, fig, labels=list(spec["variants"]))
    st = (summary or {}).get("stages", {})
    machine = (summary or {}).get("machine", {})
    lines = [f"# trivla-min reproduce --preset {p.name}", "",
             f"Machine: {machine.get('cpu', '?')}, {machine.get('cpu_count', '?')} cores, torch "
             f"{machine.get('torch', '?')}; one torch thread per process. Written by `trivla-min reproduce "
             f"--preset {p.name}`; stage times are wall seconds of the run that made each stage's output "
             f"(0-ish when a finished stage was loaded).", "",
             "| stage | result | seconds |", "|---|---|---|"]  # fmt: skip

    def row(name: str, text: str) -> None:
        sec = st.get(name, {}).get("first_seconds")
        lines.append(f"| {name} | {text} | {sec if sec is not None else '-'} |")

    if "inspect" in st:
        i = st["inspect"]
        row("demos", f"{i['episodes']} episodes, {i['steps']} steps, tasks {p.tasks}")
        row("inspect", f"expert success {100 * i['expert_success']:.1f}% of attempts")
    if "vlm" in st and st["vlm"].get("retrieval_top1") is not None:
        v = st["vlm"]
        row("vlm", f"System 2 held-out caption retrieval top-1 {v['retrieval_top1']:.3f} among "
                   f"{v['candidates']} (chance {v['chance_top1']:.4f})")  # fmt: skip
    if "video" in st:
        how = "the shipped corpus-pretrained checkpoint," if st["video"].get("pretrained") else "trained here:"
        row("video", f"System 3 {how} {st['video']['ae_steps']} autoencoder + {st['video']['unet_steps']} UNet steps")
    if "video_figure" in st:
        v = st["video_figure"]
        mse = v["mse_moving"]
        r2 = ", ".join(f"{k} {x:.3f}" for k, x in v["probe_r2_k16"].items())
        row("video_figure", f"one step {v['features_2views_p50_ms']:.1f} ms vs full {v['full_2views_p50_ms']:.0f} ms "
                            f"(2 views, {v['ratio_2views']:.1f}x); moving-pixel MSE full {mse['full']:.0f}, "
                            f"one-step {mse['one_step']:.0f}, copy {mse['copy']:.0f}; R^2 k=16: {r2}")  # fmt: skip
    if "ablation" in st:
        row("ablation", "see the table below")
    lines += ["", "## System 1 closed loop (the rows of the paper's Table 4 this preset trains, on MetaWorld)", "",
              (run / "ablation" / "table4.md").read_text(), "",
              "## Figures", "", "- `figures/contact_sheet.png`: the demonstrations",
              "- `figures/video_one_step.png`: System 3, one step vs full denoising (the paper's Figure \"vp\")",
              "- `figures/policy_eval.png`: success per task of each variant trained", ""]  # fmt: skip
    if p.name == "quick":  # the settings of this run, not typed: the preset's numbers change
        shipped = st.get("video", {}).get("pretrained") and st.get("vlm", {}).get("pretrained")
        what = "System 1 (System 2 and 3 are the shipped ones)" if shipped else "every system"
        n_tasks = len(spec["tasks"])
        demos = st["inspect"]["episodes"] // n_tasks if "inspect" in st else p.episodes_per_task
        lines += [f"The quick preset trains {what} for a few minutes on {n_tasks} tasks: it shows the whole "
                  f"pipeline working and gives real but small-sample numbers ({spec['episodes_per_task']} held-out "
                  f"episodes and {demos} demonstrations per task: wide intervals).",
                  "docs/RESULTS.md holds the MT10 protocol's numbers.", ""]  # fmt: skip
    atomic_write_bytes(run / "RESULTS.md", "\n".join(lines).encode())
    print(f"wrote {run / 'RESULTS.md'}")
    return {"report": str(run / "RESULTS.md"), "figure": str(fig)}


STAGES = [("demos", stage_demos), ("inspect", stage_inspect), ("contact_sheet", stage_contact_sheet),
          ("vlm", stage_vlm), ("video", stage_video), ("video_figure", stage_video_figure),
          ("ablation", stage_ablation), ("report", stage_report)]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="trivla-min reproduce", description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", choices=sorted(ReproPreset.PRESETS), default="quick")
    ap.add_argument("--out", type=Path, default=None, help="run directory (default runs/reproduce_<preset>)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--until", choices=[n for n, _ in STAGES], help="stop after this stage")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    p = ReproPreset.preset(args.preset)
    run = args.out or default_out_dir() / f"reproduce_{p.name}"
    run.mkdir(parents=True, exist_ok=True)
    print(f"trivla-min reproduce: preset {p.name} -> {run}", flush=True)
    old = read_json(run / "summary.json", what="reproduce summary") if (run / "summary.json").is_file() else {}
    summary = {"preset": dataclasses.asdict(p), "machine": machine_info(), "stages": {}}
    t_all = time.perf_counter()
    for name, fn in STAGES:
        print(f"\n== stage {name}  ({time.perf_counter() - t_all:.0f} s so far)", flush=True)
        t0 = time.perf_counter()
        result = fn(p, run, args.workers, summary) if name == "report" else fn(p, run, args.workers)
        sec = round(time.perf_counter() - t0, 1)
        prev = old.get("stages", {}).get(name, {})
        first = prev.get("first_seconds", prev.get("seconds")) if prev else None
        # a stage that loaded its finished output keeps the time of the run that made it
        summary["stages"][name] = dict(result, seconds=sec, first_seconds=max(sec, first or 0))
        summary["order"] = list(summary["stages"])  # JSON objects are written with sorted keys
        atomic_write_json(run / "summary.json", summary)
        if name == args.until:
            break
    summary["seconds"] = round(time.perf_counter() - t_all, 1)
    atomic_write_json(run / "summary.json", summary)
    print(f"\n== done in {summary['seconds']:.0f} s; summary in {run / 'summary.json'}")
    print(json.dumps({k: v.get("seconds") for k, v in summary["stages"].items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
