# %% [markdown]
# # Chapter 2: System 3, a video diffusion model read out in one step
#
# **What this reproduces from the paper.** TriVLA's Episodic Dynamics Perception (System 3) is a
# video diffusion model (Stable Video Diffusion in the paper, after VPP). It is trained to predict
# the future clip from the current frame s_0 and the instruction (eq. 1), but the policy never
# samples a video: it takes ONE forward pass at the highest noise level and reads the outputs of
# up-sampling blocks as features F_p (eqs. 2-3). The paper's Figure "vp" claims that this one
# step already carries the coarse future (red: one step, blue: full denoising, green: truth).
#
# **Goals.** (1) Train (or load) a compact SVD-style model on MetaWorld demonstrations.
# (2) Look at one-step and full predictions next to the truth on held-out episodes.
# (3) Measure what one step costs against full sampling. (4) Test, with a linear probe, whether
# F_p of the current frame predicts where the hand will be k steps later better than the clean
# current frame does.
#
# **Prerequisites.** Chapter 1. The chapter makes its dataset (MT10, 10 episodes per task, about
# 4 minutes the first time; the same one chapter 1 uses), or uses `$TRIVLA_DATA`.
#
# **Runtime on the 2-core CPU.** Default (`cpu` preset): training about 20-55 min the first
# time (600 autoencoder + 1000 UNet steps; 54 min was measured on a heavily shared machine),
# then it loads from `runs/video_cpu` and the chapter takes about 5-6 minutes (probes and full
# sampling). Quick mode (`TRIVLA_QUICK=1`): the `tiny` preset with a few dozen steps on 2 tasks,
# under 2 minutes; **its numbers and pictures are not meaningful** (an untrained model), it
# only checks that everything runs.
#
# **What you should see.** Blurry predictions that put the arm where the truth has it, with a
# future-frame error well below copying the current frame; one-step predictions close to the
# full ones (here the full samples are barely sharper: a small model, a short run); F_p maps that change
# over the T frames; one step about N times cheaper than full sampling.

# %%
import dataclasses
import time

import matplotlib.pyplot as plt
import numpy as np
import torch

from data_tools.make_demos import chapter_dataset
from trivla_min.core.images import to_uint8
from trivla_min.core.utils import chapter_setup, read_jsonl, save_figure, show_image
from trivla_min.system3.train import VideoData, VideoTrainConfig, log_figure_inputs, train_or_load_video
from trivla_min.system3.video import count_parameters, psnr

QUICK, RUNS, FIG = chapter_setup()  # TRIVLA_QUICK, TRIVLA_OUT, seeds, 1 thread, MUJOCO_GL=egl, Agg outside IPython
DATA = chapter_dataset("reach,drawer-close", 3, RUNS) if QUICK else chapter_dataset("mt10", 10, RUNS)  # or $TRIVLA_DATA
# how System 3 is trained (VideoTrainConfig); cfg.video is the model's config (VideoConfig)
cfg = VideoTrainConfig.preset("cpu")
if QUICK:
    # two tasks x 3 episodes (1 held out per task), 60 + 60 steps: checks that everything runs
    cfg = VideoTrainConfig.preset("tiny", ae_steps=60, unet_steps=60, data_tasks=("reach", "drawer-close"),
                                  data_episodes_per_task=3)  # fmt: skip
RUN = RUNS / ("video_quick" if QUICK else "video_cpu")
print("quick mode" if QUICK else "cpu preset", "| data", DATA, "| run", RUN)

# %% [markdown]
# ## 1. Train or load
#
# `train_or_load_video` loads `RUN/model.safetensors` if it is a finished run of the same config,
# resumes a partial one, and trains otherwise (the same function as `trivla-min train-video`).
# Two stages: an autoencoder (64x64x3 frames to 16x16x4 latents, both views), then the
# spatiotemporal UNet with the paper's x0 objective, eq. 1:
# `L_D = E || V(x_t, l_emb, s_0) - x_0 ||^2`, `x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps`.

# %%
t0 = time.perf_counter()
model = train_or_load_video(DATA, cfg, RUN)
print(f"ready in {time.perf_counter() - t0:.0f} s; UNet {count_parameters(model.unet) / 1e6:.2f}M params, "
      f"autoencoder {count_parameters(model.autoencoder) / 1e6:.2f}M")  # fmt: skip
rows = read_jsonl(RUN / "metrics.jsonl")
train_s = max((r["elapsed_s"] for r in rows if r.get("stage") == "done"), default=float("nan"))
fig, axes = plt.subplots(1, 2, figsize=(8, 2.6))
for ax, stage in zip(axes, ["autoencoder", "unet"]):
    r = [x for x in rows if x["stage"] == stage]
    ax.plot([x["step"] for x in r], [x["loss"] for x in r])
    ax.set(title=f"{stage} loss", xlabel="step", yscale="log")
fig.tight_layout()
save_figure(fig, FIG / "video_training.png", dpi=100)
print(f"training time logged: {train_s:.0f} s (last call)")

# %% [markdown]
# ## 2. The autoencoder on held-out episodes
#
# The held-out episodes are the last `heldout_slots` (2) episodes of every task: new object and
# goal positions, never trained on. Everything below is measured on them.

# %%
data = VideoData(DATA, cfg)
ep = data.heldout[0]
x = data.frames[ep]["static"][::12][:6]
rec = to_uint8(model.autoencoder.decode(model.autoencoder.encode(x)))
fig, axes = plt.subplots(2, len(x), figsize=(1.3 * len(x), 2.8))
for i in range(len(x)):
    axes[0, i].imshow(x[i].permute(1, 2, 0))
    axes[1, i].imshow(rec[i].permute(1, 2, 0))
    for a in axes[:, i]:
        a.axis("off")
save_figure(fig, FIG / "video_autoencoder.png", dpi=100)
print(f"held-out episode {ep}: PSNR {psnr(rec, x):.1f} dB on these frames; {len(data.heldout)} held-out episodes")

# %% [markdown]
# ## 3. One forward pass: F_p
#
# `model.features(images, instructions)` encodes s_t, takes x_{t'} = the model's frozen noise at
# t' = 1 (abar = 0: pure noise, so features are deterministic), runs the UNet up to the last
# chosen up block, and interpolates each block's output to H_p x W_p.
#
# **Question:** why can the pass stop before the output head? **Answer:** F_p only needs the
# outputs of up blocks 0 and 1; the 16x16 blocks after them and the head do not change them.

# %%
views = {v: data.frames[ep][v][:1] for v in ("static", "wrist")}
fp = model.features_views(views, [data.instructions[ep]])
print({v: tuple(f.shape) for v, f in fp.items()}, "= (B, T, sum C_m, H_p, W_p); blocks", model.cfg.unet.feature_blocks)

# %% [markdown]
# ## 4. Figure "vp": one step, full denoising and the truth
#
# Three held-out windows (the ones with the most motion among 32 random ones), static view. The
# full prediction runs N DDIM steps from the same noise; the one-step prediction decodes the
# x0_hat of the very pass that gives F_p. Arrays and metrics are logged to the run directory, and
# `figures/fig_video_one_step.py` draws the figure from them.

# %%
info = log_figure_inputs(model, data, RUN, quick=QUICK, train_seconds=train_s)  # vp_examples, evaluate, timing, probes
ev, flat, probe = info["eval"], info["timing"], info["probe"]
ex = dict(np.load(RUN / "fig_video_one_step.npz"))  # current, truth, full, one_step (uint8), F_p
from figures.fig_video_one_step import figure_from_run  # noqa: E402

out_png = figure_from_run(RUN, FIG / ("video_one_step_quick.png" if QUICK else "video_one_step.png"))
print("wrote", show_image(out_png))

# %% [markdown]
# ## 5. Future-frame error against copying the current frame
#
# Copying s_t is the baseline every video predictor must beat; "copy AE(s_t)" copies its
# autoencoder reconstruction, so that the reconstruction error both share is not counted against
# the model. "moving" restricts the error to pixels that change between s_t and the truth.

# %%
for k in ("full", "one_step", "copy", "copy_ae"):
    print(f"{k:>9}: MSE {ev[f'mse_{k}']:7.1f}   on moving pixels {ev[f'mse_{k}_moving']:7.1f}")
print(f"autoencoder PSNR on all held-out frames: {ev['ae_psnr_db']:.1f} dB")

# %% [markdown]
# ## 6. Time: one step against full sampling (one thread)

# %%
for k in ("features_2views", "full_2views", "features_1view", "full_1view"):
    print(f"{k:>16}: p50 {flat[k + '_p50_ms']:8.1f} ms  p90 {flat[k + '_p90_ms']:8.1f} ms")
n_full = model.cfg.sample_steps
print(f"ratio full / one step: {flat['ratio_2views']:.1f}x (2 views), target >= 0.8 N = {0.8 * n_full:.0f}x")

# %% [markdown]
# ## 7. Do one-step features carry the future? A linear probe
#
# Ridge regression (closed form, lambda by cross-validation over training episodes) from features
# of the current frame to the hand displacement p_{t+k} - p_t, scored on held-out episodes. The
# same probe on the clean latent z(s_t) of both views is the baseline: it sees the current frame
# as well, but nothing that was trained to predict the future.

# %%
print(f"train windows {probe['n_train']}, held-out windows {probe['n_heldout']}, dims {probe['dims']}")
for r in probe["results"]:
    if r["target"] == "displacement":
        print(f"  k={r['k']:2d}  {r['features']:>12}: R^2 {r['r2']:6.3f}  RMSE {100 * r['rmse_m']:.2f} cm")

# %% [markdown]
# ## 8. A prior: System 3 pretrained on the 47-task corpus
#
# SVD knows how the world moves because it was trained on far more video than any robot
# dataset; the model above learned from a few MT10 demonstrations. `checkpoints/system3` is the
# simulator-scale analogue of the real thing (docs/PRETRAINING.md): the `fast` preset (8x8 latents,
# sized for the policy's latency budget) trained by `trivla-min pretrain` on a corpus of 47
# MetaWorld tasks with varied behaviour (noisy, perturbed and failed experts, undirected motion).
# It ships with the repository, so it loads in a second (every file checked against
# `checkpoints/MANIFEST.json` first). Same probe, same held-out episodes as section 7.
#
# **Question:** the pretrained model never saw these episodes and predicts at a coarser 8x8
# latent grid. Should its F_p predict the hand better or worse than the chapter's own model?

# %%
from trivla_min.core import checkpoints as ck
from trivla_min.system3.probes import run_probes
from trivla_min.system3.train import load_video_model

SHIPPED = ck.default_dir() / "system3"
if (SHIPPED / "model.json").is_file():
    pre = load_video_model(SHIPPED)
    same_split = {k: getattr(cfg, k) for k in ("heldout_slots", "data_tasks", "data_episodes_per_task")}
    pre_data = VideoData(DATA, VideoTrainConfig(video=dataclasses.asdict(pre.cfg), **same_split))
    pre_probe = run_probes(pre, pre_data, ks=(8, 16), every=6 if QUICK else 3)
    ours = {(r["features"], r["k"]): r["r2"] for r in probe["results"] if r["target"] == "displacement"}
    for r in pre_probe["results"]:
        if r["target"] == "displacement" and r["features"] != "both":
            print(f"  k={r['k']:2d}  {r['features']:>12}: pretrained R^2 {r['r2']:6.3f}   "
                  f"this chapter's model {ours.get((r['features'], r['k']), float('nan')):6.3f}")  # fmt: skip
else:
    print(f"no shipped checkpoint at {SHIPPED}: trivla-min pretrain --corpus DIR --ship makes one")

# %% [markdown]
# ## Summary
#
# - System 3 here is an SVD-shaped latent video diffusion model: image autoencoder, spatiotemporal
#   UNet (spatial residual blocks + temporal convolution at every level, cross-attention to MiniLM
#   tokens, three up-sampling blocks), x0 objective of eq. 1, N-step DDIM sampler.
# - One forward pass at pure noise gives F_p (B, T, 128, 8, 8) per view; it costs about 1/N of
#   full sampling or less, since it also stops before the last up blocks and the head.
# - The figure and the numbers above say how much of the future that one pass carries here; see
#   docs/SYSTEM3.md for the measured values and their limits (small data, minutes of training).
#
# ## Exercises
#
# 1. Change `feature_blocks` to `(1, 2)` (a finer block) and rerun the probe. Does R^2 change?
# 2. Extract features with random noise (`noise=torch.Generator().manual_seed(s)`) for several s:
#    how much does F_p vary with the noise, compared with its variation over time?
# 3. Run the full sampler with `steps=1, 2, 5, 20` and plot the future-frame error against steps.

# %%
# Exercise 3, a start: YOUR CODE HERE replaces the list of steps.
steps_to_try = [1, 2] if QUICK else [1, 2, 5, 20]
cur = torch.stack([data.frames[e][v][t] for e, v, t in info["windows"]])
truth = torch.from_numpy(ex["truth"]).movedim(-1, -3)
errs = [(to_uint8(model.predict(cur, [data.instructions[e] for e, _, _ in info["windows"]], steps=s)).float()
         - truth.float()).pow(2).mean().item() for s in steps_to_try]  # fmt: skip
assert len(errs) == len(steps_to_try)
print(dict(zip(steps_to_try, [round(e, 1) for e in errs])))
