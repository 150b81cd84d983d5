# %% [markdown]
# # Chapter 04: training TriVLA-min, two systems frozen and one learning
#
# **What this reproduces from the paper.** TriVLA trains only System 1. The VLM (System 2) and
# the video model (System 3) are pretrained and frozen; the policy learns to read their tokens
# (Q_vl, and Q_p through the Video Former) and to turn them into 10-step action chunks with the
# flow-matching head. The paper's sub-system ablation (its Table 4) trains the same policy three
# times: alone, with System 3, with Systems 2 and 3, and asks what each system is worth.
#
# **Goals.**
# 1. Attach the frozen System 3 and System 2 runs and let them size the Video Former.
# 2. Cache their outputs once per training window, and check the cache against running them live.
# 3. Train the three ablation rows on the same data, seed and budget; compare their losses.
# 4. Check the training contract: frozen weights do not move; a killed run resumes to the same
#    weights as an uninterrupted one; a finished run is loaded, not retrained.
# 5. Time one chunk of each variant, and read the full MetaWorld table if it has been made.
#
# **Prerequisites.** Chapters 01 (System 2), 02 (System 3) and 03 (the flow head). By default the
# frozen systems are the corpus-pretrained ones that ship in `checkpoints/system2` and
# `checkpoints/system3` (hashes checked on load); `TRIVLA_VLM` / `TRIVLA_VIDEO` name other runs,
# and `TRIVLA_RETRAIN=1` uses chapter 01/02's runs (`$TRIVLA_OUT/vlm_cpu`, `$TRIVLA_OUT/video_cpu`)
# or trains small ones here.
#
# **Runtime on a 2-core CPU.** Quick mode (`TRIVLA_QUICK=1`): about 1 minute, untrained models, checks
# that everything runs. Otherwise about 10 minutes when chapters 01 and 02 left their runs: 3 tasks x
# 10 demonstrations, 3 x 300 policy steps; without them add about 20 minutes to train small ones.
#
# **What you should see.** Cache errors at float16 precision, three loss curves (figures/out/04_losses.png),
# equal weights after a resume, and a latency line per variant.

# %%
import os
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from trivla_min.core.utils import chapter_setup, read_jsonl, save_figure

QUICK, OUT, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 torch thread, MUJOCO_GL=egl, Agg outside IPython

# %% [markdown]
# ## 1. Demonstrations and the two frozen systems
#
# A small dataset of three tasks. System 3 and System 2 come from their own training runs (the
# same functions as `trivla-min train-video` and `trivla-min train-vlm`); each is train-or-load.

# %%
from data_tools.make_demos import chapter_dataset  # noqa: E402
from trivla_min.system2.train import train_or_load_vlm  # noqa: E402
from trivla_min.system3.train import VideoTrainConfig, train_or_load_video  # noqa: E402

TASKS = ["reach", "drawer-close"] if QUICK else ["reach", "drawer-close", "button-press-topdown"]
DATA = chapter_dataset(TASKS, 3 if QUICK else 10, OUT)  # or $TRIVLA_DATA


def frozen_run(kind: str) -> Path:
    """The System 2/3 run to use: $TRIVLA_VLM / $TRIVLA_VIDEO, the shipped checkpoint, or (with
    TRIVLA_RETRAIN=1) a chapter 01/02 run or a new small one."""
    from trivla_min.core import checkpoints as ck

    env = os.environ.get({"video": "TRIVLA_VIDEO", "vlm": "TRIVLA_VLM"}[kind])
    if env:
        return Path(env)
    shipped = ck.default_dir() / {"video": "system3", "vlm": "system2"}[kind]
    if os.environ.get("TRIVLA_RETRAIN") != "1" and (shipped / "model.json").is_file():
        return shipped
    made = OUT / {"video": "video_quick", "vlm": "vlm_cpu_quick"}[kind] if QUICK else OUT / f"{kind}_cpu"
    if (made / "model.json").is_file():  # made by chapter 01 / 02
        return made
    if kind == "video":
        cfg = VideoTrainConfig.preset("tiny" if QUICK else "cpu", ae_steps=40 if QUICK else 300,
                                      unet_steps=40 if QUICK else 400)  # fmt: skip
        run = OUT / ("ch04_video_quick" if QUICK else "ch04_video")
        train_or_load_video(DATA, cfg, run)
    else:
        run = OUT / ("ch04_vlm_quick" if QUICK else "ch04_vlm")
        train_or_load_vlm(DATA, "tiny" if QUICK else "cpu", run, **({} if QUICK else {"steps": 150}))
    return run


VIDEO, VLM_RUN = frozen_run("video"), frozen_run("vlm")
print("System 3 run:", VIDEO, "| System 2 run:", VLM_RUN)

# %% [markdown]
# ## 2. What the policy reads, and why it is cached
#
# `load_source` gives the frozen module of a run; `source_overrides` reads the shapes the policy
# must match from it: System 3's F_p is (T frames, C channels, H_p x W_p) per view, System 2's
# Q_vl has the LM's width. Both are frozen, so their output for a training frame never changes:
# `train_with_sources` runs them once over every window and stores float16 arrays
# (`RUN/condition_cache`), and training then never runs them. Let us check the cache against a
# live pass before trusting it.

# %%
from trivla_min.system1.policy import load_source, source_overrides  # noqa: E402

video = load_source("video", VIDEO)
vlm = load_source("vlm", VLM_RUN)
print("Video Former sized from the sources:", source_overrides(video=video, vlm=vlm))
frozen_before = {k: {n: p.detach().clone() for n, p in m.state_dict().items()}
                 for k, m in (("video", video), ("vlm", vlm))}  # fmt: skip

# %%
from trivla_min.system1.train import CachedWindows, TrainConfig, _collate, train, train_with_sources  # noqa: E402

PRESET = "tiny" if QUICK else "cpu"
STEPS = 20 if QUICK else 300
BUDGET = dict(steps=STEPS, seed=0) if QUICK else dict(steps=STEPS, seed=0, lr=5e-4, warmup=50)
runs = {}
t0 = time.perf_counter()
for variant in ("policy_only", "s3", "s2s3"):
    cfg = TrainConfig.preset(PRESET, variant=variant, **BUDGET)
    run = OUT / f"ch04_{variant}{'_quick' if QUICK else ''}"
    if variant == "policy_only":
        train(DATA, run, cfg, quiet=True)
    else:
        train_with_sources(DATA, run, cfg, video=VIDEO, vlm=VLM_RUN if variant == "s2s3" else None, quiet=True)
    runs[variant] = run
    print(f"{variant:<12} trained (or loaded) in {run}  ({time.perf_counter() - t0:.0f} s so far)")

# %% [markdown]
# The cache of the s2s3 run against a live pass of System 3 and System 2 on the same windows.
# Differences are float16 rounding (about 1e-3 of the features' scale), nothing more.

# %%
from trivla_min.data.dataset import DemoDataset, DemoWindows, WindowConfig  # noqa: E402

windows = DemoWindows(DemoDataset(DATA), WindowConfig(chunk=10, with_video=False))
cached = CachedWindows(windows, runs["s2s3"] / "condition_cache")
idx = np.random.default_rng(0).choice(len(cached), 8, replace=False)
batch = _collate([cached[int(i)] for i in idx])
with torch.no_grad():
    live_f = video.features_views({"static": batch["static"], "wrist": batch["wrist"]}, batch["instruction"])
    live_q, live_m = vlm(batch["static"], batch["wrist"], batch["instruction"])
for name, live, cache in (("F_p static", live_f["static"], batch["F_p_static"]),
                          ("F_p wrist", live_f["wrist"], batch["F_p_wrist"])):  # fmt: skip
    rel = float((live - cache).abs().max() / live.abs().max())
    print(f"{name:<10} shape {tuple(cache.shape[1:])}  max |live - cache| / max |live| = {rel:.1e}")
    assert rel < 1e-2
n = live_q.shape[1]
rel = float(((live_q - batch["Q_vl"][:, :n]).abs() * live_m[..., None]).max() / live_q.abs().max())
assert bool((batch["Q_vl_mask"][:, :n] == live_m).all()) and not batch["Q_vl_mask"][:, n:].any()
print(f"Q_vl       shape {tuple(batch['Q_vl'].shape[1:])} (padded, masked)  relative error {rel:.1e}")
assert rel < 1e-2

# %% [markdown]
# ## 3. Three rows, one budget
#
# Same demonstrations, same seed (so the same batches and the same flow noise at every step), same
# optimiser, schedule and number of steps; only what the head can attend to differs. The loss is
# the flow-matching loss (velocity regression on normalised actions), logged every few steps.

# %%
fig, ax = plt.subplots(figsize=(6, 3.2))
for variant, run in runs.items():
    rows = read_jsonl(run / "metrics.jsonl")
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], label=variant)
    print(f"{variant:<12} final loss {rows[-1]['loss']:.4f} after {rows[-1]['step']} steps, "
          f"{rows[-1]['seconds']:.0f} s of training")  # fmt: skip
ax.set_xlabel("step"), ax.set_ylabel("flow-matching loss"), ax.set_yscale("log"), ax.legend()
ax.set_title(f"{len(TASKS)} tasks, same data / seed / budget", fontsize=9)
fig.tight_layout()
save_figure(fig, FIG / "04_losses.png", dpi=110)
print("wrote", FIG / "04_losses.png")

# %% [markdown]
# **Question:** the s2s3 loss is lower than policy_only's. Does that mean it will succeed more often?
# **Answer:** not necessarily. A lower training loss says the head fits the demonstrations'
# velocities better; closed-loop success also depends on states the demonstrations never visited.
# Only rollouts answer it (chapter 05, `trivla-min eval`, `trivla-min ablation`).

# %% [markdown]
# ## 4. The training contract
#
# Frozen means bit-identical: training read System 2 and 3 (through the cache and in the check
# above) but changed nothing in them.

# %%
for k, m in (("video", video), ("vlm", vlm)):
    same = all(torch.equal(frozen_before[k][n], p) for n, p in m.state_dict().items())
    print(f"{k:<6} weights unchanged: {same}")
    assert same

# %% [markdown]
# A run killed half-way resumes where its last partial checkpoint left it, and because batch
# indices and flow noise of step i are functions of (seed, i), it ends with the same weights as a
# run that was never interrupted. `stop_at` plays the kill; the second call resumes.

# %%
from trivla_min.system1.policy import policy_from_checkpoint  # noqa: E402

small = TrainConfig.preset("tiny", variant="policy_only", steps=12, save_every=4, seed=3)
whole, split = OUT / "ch04_resume_whole", OUT / "ch04_resume_split"
for d in (whole, split):
    for f in sorted(d.glob("*")) if d.is_dir() else []:
        f.unlink()
train(DATA, whole, small, quiet=True)
assert train(DATA, split, small, quiet=True, stop_at=6) is None  # "killed" after step 6 (last save: step 4)
train(DATA, split, small, quiet=True)  # resumes at step 4
a, b = policy_from_checkpoint(whole).state_dict(), policy_from_checkpoint(split).state_dict()
print("resumed run equals the uninterrupted one:", all(torch.equal(a[k], b[k]) for k in a))
assert all(torch.equal(a[k], b[k]) for k in a)
t0 = time.perf_counter()
train(DATA, whole, small)  # finished, same config: loaded, not retrained
print(f"train-or-load took {time.perf_counter() - t0:.1f} s")

# %% [markdown]
# ## 5. What each system costs per chunk
#
# The same timer as `python -m trivla_min.bench policy`: one torch thread, one
# `predict_action_chunk` (every encoder, the Video Former, K = 4 Euler steps of the head), with
# the modules run eagerly and traced (`policy.set_tracing()`: the same actions from frozen
# TorchScript graphs, without PyTorch's per-operator overhead; docs/POLICY.md, "Traced inference").

# %%
from trivla_min.system1.latency import time_policy  # noqa: E402
from trivla_min.system1.policy import load_policy_with_sources  # noqa: E402

for variant, run in runs.items():
    policy = load_policy_with_sources(run)
    for traced in (False, True):
        r = time_policy(policy.set_tracing(traced), threads=1, n=10 if QUICK else 30)
        parts = "  ".join(f"{k} {v:.1f}" for k, v in r["parts_p50_ms"].items())
        mode = "traced" if traced else "eager"
        chunk = f"chunk p50 {r['chunk_p50_ms']:5.1f} ms  p90 {r['chunk_p90_ms']:5.1f} ms"
        print(f"{variant:<12} {mode:<6} {chunk} | {parts}")

# %% [markdown]
# The full MetaWorld ablation (MT10, 30 demonstrations per task, 2400 steps, 25 distinct held-out
# scenes per task, three training seeds per row; docs/EVALUATION.md) is one command; one seed of
# one row takes about an hour of this 2-core machine (training and evaluation), so it is not run
# by this chapter. If it has been run, its table is shown (docs/POLICY.md discusses it):
#
#     trivla-min ablation --data data/mt10_30n --video checkpoints/system3 --vlm checkpoints/system2 \
#         --out runs/ablation_mt10_30n --steps 2400 --lr 5e-4 --seeds 0,1,2 --episodes-per-task 25

# %%
table = Path(os.environ.get("TRIVLA_ABLATION", "runs/ablation_mt10_30n")) / "table4.md"
print(table.read_text() if table.is_file() else f"({table} not made yet: run the command above)")

# %% [markdown]
# ## Summary
#
# - System 2 and 3 are frozen; their outputs are cached once per training window, so training
#   System 1 costs about the same with or without them. At inference they are paid every chunk.
# - The three rows of the ablation differ only in what the head attends to.
# - Training is resumable and repeatable, and a finished run is loaded, not retrained.
#
# ## Exercises
#
# 1. Train `s2s3` with `--fraction 0.1`-style data (`TrainConfig.preset(..., fraction=0.34)` here keeps
#    1 of 3 episodes per task). How much does the loss rise? Does the gap to `policy_only` grow?
# 2. The cache stores float16. Estimate its size for MT10 x 30 demonstrations (24,628 windows)
#    from the shapes printed in section 2, and check it against `du -sh RUN/condition_cache`.
