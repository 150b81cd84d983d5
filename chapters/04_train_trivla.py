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
# 1. Attach the frozen System 3 and System 2 and let them size the Video Former.
# 2. Cache their outputs once per training window, and check the cache against running them live.
# 3. Train the three ablation rows on the same data, seed and budget; set their losses beside
#    those of the rows that ship trained.
# 4. Check the training contract: frozen weights do not move; a killed run resumes to the same
#    weights as an uninterrupted one; a finished run is loaded, not retrained.
# 5. Time one chunk of each row, and read what the rows are worth in closed loop (Table 4).
#
# **Prerequisites.** Chapters 01 (System 2), 02 (System 3) and 03 (the flow head). The frozen
# systems are the corpus-pretrained ones that ship in `checkpoints/system2` and
# `checkpoints/system3`; the trained rows beside ours are `checkpoints/policy_only_mt10` and
# `checkpoints/policy_full_mt10` (2,400 steps on MT10 with 30 demonstrations per task; hashes
# checked on load).
#
# **Runtime on a 2-core CPU.** Default: about 2.5 minutes (nine fresh demonstrations, the three rows
# 100 steps each on them, the latency of four policies): 142 s of CPU, 201 s of wall time at a load
# average of 6 (measured from an empty `TRIVLA_OUT`, one torch thread, AMD EPYC, 2026-12-20,
# `results/chapter_runtimes_amd.json`). `TRIVLA_RETRAIN=1` trains System 2 and 3 here on those
# demonstrations instead of loading the shipped ones: about 12 minutes more (the per-step times of
# docs/SYSTEM3.md and docs/SYSTEM2.md: 300 x 0.4 s + 400 x 1.1 s, 150 x 0.7 s). Quick mode
# (`TRIVLA_QUICK=1`, what CI runs, 53 s of CPU) is only a smoke test: fewer demonstrations and 20
# steps a row.
#
# **What you should see.** Cache errors at float16 precision; loss curves of the rows trained
# here and of the shipped ones (figures/out/04_losses.png); equal weights after a resume; a
# latency line per row; the shipped Table 4 numbers, where System 2 and 3 do not help.

# %%
import os
import shutil

import matplotlib.pyplot as plt
import numpy as np
import torch

from data_tools.make_demos import chapter_dataset
from trivla_min.core import checkpoints as ck
from trivla_min.core.utils import chapter_setup, read_json, read_jsonl, save_figure
from trivla_min.data.dataset import DemoDataset, DemoWindows, WindowConfig
from trivla_min.system1.checkpoint import load_policy_with_sources, policy_from_checkpoint
from trivla_min.system1.latency import time_policy
from trivla_min.system1.sources import load_source, source_overrides
from trivla_min.system1.train import CachedWindows, TrainConfig, _collate, train, train_with_sources
from trivla_min.system2.train import train_or_load_vlm
from trivla_min.system3.train import VideoTrainConfig, train_or_load_video

QUICK, OUT, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 torch thread, MUJOCO_GL=egl, Agg outside IPython

# %% [markdown]
# ## 1. Demonstrations and the two frozen systems
#
# A small dataset of three tasks, and the two pretrained systems the policy will read. Neither
# is trained here: TriVLA keeps both frozen.

# %%
TASKS = ["reach", "drawer-close", "button-press-topdown"]
DATA = chapter_dataset(TASKS, 1 if QUICK else 3, OUT)  # fresh demonstrations per task (quick: a smoke test)
VIDEO, VLM_RUN = ck.default_dir() / "system3", ck.default_dir() / "system2"
if os.environ.get("TRIVLA_RETRAIN") == "1":  # train both here instead (see the header)
    VIDEO, VLM_RUN = OUT / "ch04_video", OUT / "ch04_vlm"
    train_or_load_video(DATA, VideoTrainConfig.preset("cpu", ae_steps=300, unet_steps=400), VIDEO)
    train_or_load_vlm(DATA, "cpu", VLM_RUN, steps=150)
print("System 3:", VIDEO, "| System 2:", VLM_RUN)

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
video = load_source("video", VIDEO)
vlm = load_source("vlm", VLM_RUN)
print("Video Former sized from the sources:", source_overrides(video=video, vlm=vlm))
frozen_before = {k: {n: p.detach().clone() for n, p in m.state_dict().items()}
                 for k, m in (("video", video), ("vlm", vlm))}  # fmt: skip

# %% [markdown]
# Now the three rows of the ablation: same demonstrations, same seed (so the same batches and
# the same flow noise at every step), same optimiser, schedule and number of steps; only what
# the head can attend to differs. `train_with_sources` builds the cache first, then trains on it.

# %%
STEPS = 20 if QUICK else 100  # Table 4's rows train 2,400
runs = {}
for variant in ("policy_only", "s3", "s2s3"):
    cfg = TrainConfig.preset("cpu", variant=variant, steps=STEPS, lr=5e-4, warmup=STEPS // 5, log_every=5)
    runs[variant] = OUT / f"ch04_{variant}_{STEPS}"
    if variant == "policy_only":
        train(DATA, runs[variant], cfg, quiet=True)
    else:
        train_with_sources(
            DATA, runs[variant], cfg, video=VIDEO, vlm=VLM_RUN if variant == "s2s3" else None, quiet=True
        )
    print(f"{variant:<12} trained (or loaded) in {runs[variant]}")

# %% [markdown]
# The cache of the s2s3 run against a live pass of System 3 and System 2 on the same windows.
# Differences are float16 rounding (about 1e-3 of the features' scale), nothing more.

# %%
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
# The loss is the flow-matching loss (velocity regression on normalised actions), logged every
# few steps. Beside our short runs, the shipped rows: the same recipe at Table 4's size.

# %%
shipped = {"policy_only (shipped)": ck.default_dir() / "policy_only_mt10",
           "full (shipped)": ck.default_dir() / "policy_full_mt10"}  # fmt: skip
fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
for ax, group, title in ((axes[0], runs, f"here: {len(TASKS)} tasks, {STEPS} steps"),
                         (axes[1], shipped, "shipped: MT10 x 30 demonstrations, 2,400 steps")):  # fmt: skip
    for name, run in group.items():
        rows = read_jsonl(run / "metrics.jsonl")
        ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], label=name)
        print(f"{name:<22} final loss {rows[-1]['loss']:.4f} after {rows[-1]['step']} steps")
    ax.set_xlabel("step"), ax.set_ylabel("flow-matching loss"), ax.set_yscale("log"), ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
fig.tight_layout()
save_figure(fig, FIG / "04_losses.png", dpi=110)

# %% [markdown]
# **Question:** will the row with the lowest loss succeed most often? **Answer:** not
# necessarily. A lower training loss says the head fits the demonstrations' velocities better;
# closed-loop success also depends on states the demonstrations never visited. Only rollouts
# answer it (section 6, chapter 05, `trivla-min eval`, `trivla-min ablation`).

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
small = TrainConfig.preset("tiny", variant="policy_only", steps=12, save_every=4, seed=3)
whole, split = OUT / "ch04_resume_whole", OUT / "ch04_resume_split"
for d in (whole, split):
    shutil.rmtree(d, ignore_errors=True)  # start both from nothing
train(DATA, whole, small, quiet=True)
assert train(DATA, split, small, quiet=True, stop_at=6) is None  # "killed" after step 6 (last save: step 4)
train(DATA, split, small, quiet=True)  # resumes at step 4
a, b = policy_from_checkpoint(whole).state_dict(), policy_from_checkpoint(split).state_dict()
print("resumed run equals the uninterrupted one:", all(torch.equal(a[k], b[k]) for k in a))
assert all(torch.equal(a[k], b[k]) for k in a)
train(DATA, whole, small)  # finished, same config: it says so and loads, nothing trained

# %% [markdown]
# ## 5. What each system costs per chunk
#
# The same timer as `python -m trivla_min.bench policy`: one torch thread, one
# `predict_action_chunk` (every encoder, the Video Former, K = 4 Euler steps of the head), with
# the modules run eagerly and traced (`policy.set_tracing()`: the same actions from frozen
# TorchScript graphs, without PyTorch's per-operator overhead; docs/POLICY.md, "Traced inference").
# Latency does not depend on training, so our short rows stand in for theirs, and the shipped
# full system (System 2, System 3 and the state) comes last.

# %%
for name, run in {**runs, "full (shipped)": shipped["full (shipped)"]}.items():
    policy = load_policy_with_sources(run)
    for traced in (False, True):
        r = time_policy(policy.set_tracing(traced), threads=1, n=30)
        parts = "  ".join(f"{k} {v:.1f}" for k, v in r["parts_p50_ms"].items())
        chunk = f"chunk p50 {r['chunk_p50_ms']:5.1f} ms  p90 {r['chunk_p90_ms']:5.1f} ms"
        print(f"{name:<15} {'traced' if traced else 'eager':<6} {chunk} | {parts}")

# %% [markdown]
# ## 6. What the rows are worth in closed loop
#
# The full ablation (MT10, 30 demonstrations per task, 2,400 steps, 25 held-out scenes per
# task, two training seeds per row; docs/EVALUATION.md) takes about an hour of this 2-core
# machine per row and seed, so it is not run here; its records ship in `results/`:
#
#     trivla-min ablation --data data/mt10_30n --video checkpoints/system3 --vlm checkpoints/system2 \
#         --out runs/ablation_mt10_30n --steps 2400 --lr 5e-4 --seeds 0,1 --episodes-per-task 25
#
# Each record pairs two rows on the same scenes: success of each, and the difference with its
# 95% interval.

# %%
for a, b, record in (("+ System 3", "policy only", "compare25_s3_vs_policy_only_seeds"),
                     ("+ System 2 and 3", "+ System 3", "compare25_s2s3_vs_s3_seeds"),
                     ("full system", "policy only", "compare25_full_vs_policy_only_seeds")):  # fmt: skip
    f = read_json(f"results/{record}.json")["figures"]
    d, lo, hi = f["paired"]["difference"], *f["paired"]["ci95"]
    print(f"{a:<17} {f['success_a']['success']:.3f} vs {b:<12} {f['success_b']['success']:.3f}: "
          f"difference {d:+.3f} ({lo:+.2f} to {hi:+.2f})")  # fmt: skip

# %% [markdown]
# On MT10 at this size neither system adds success: the paper's Table 4 is not reproduced here
# (docs/RESULTS.md says what the probes suggest as the reason).
#
# ## Summary
#
# - System 2 and 3 are frozen; their outputs are cached once per training window, so training
#   System 1 costs about the same with or without them. At inference they are paid every chunk.
# - The three rows of the ablation differ only in what the head attends to; a lower training
#   loss is not a higher success rate.
# - Training is resumable and repeatable, and a finished run is loaded, not retrained.
#
# ## Exercises
#
# 1. Train `s2s3` with `TrainConfig.preset(..., fraction=0.34)` (1 of 3 episodes per task). How
#    much does the loss rise? Does the gap to `policy_only` grow?
# 2. The cache stores float16. Estimate its size for MT10 x 30 demonstrations (24,628 windows)
#    from the shapes printed in section 2, and check it against `du -sh RUN/condition_cache`.
